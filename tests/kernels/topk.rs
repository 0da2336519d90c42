use dsup_wgpu::kernels::topk::{SplitScratch, TopK, TopKIo};

use dsup_wgpu::Engine;

use crate::common::{both_engines, engine, reference, Rng};

fn values(rng: &mut Rng, n: usize, kind: usize) -> Vec<f32> {
    (0..n)
        .map(|_| match kind {
            // Continuous values.
            0 => rng.uniform(-100.0, 100.0),
            // Heavy ties.
            1 => (rng.below(7) as f32) - 3.0,
            // Scores as the official arithmetic produces them: many -inf, a few NaN, signed zeros.
            _ => match rng.below(10) {
                0..=2 => f32::NEG_INFINITY,
                3 => f32::NAN,
                4 => -0.0,
                5 => 0.0,
                6 => f32::INFINITY,
                _ => rng.uniform(-3.0, 3.0),
            },
        })
        .collect()
}

/// On the software tuning (serial scans) and the GPU one (parallel prefix sums).
fn check(n: usize, k: usize, batch: usize, kind: usize, seed: u64, split: bool) {
    for e in both_engines() {
        check_on(e, n, k, batch, kind, seed, split);
    }
}

fn check_on(e: &Engine, n: usize, k: usize, batch: usize, kind: usize, seed: u64, split: bool) {
    let mut rng = Rng::new(seed);
    let stride = n + 5;
    let v: Vec<f32> = (0..batch * stride).map(|_| 0.0).collect::<Vec<_>>();
    let mut v = v;
    for b in 0..batch {
        let row = values(&mut rng, n, kind);
        v[b * stride..b * stride + n].copy_from_slice(&row);
        // Garbage past the row must be ignored.
        for x in &mut v[b * stride + n..(b + 1) * stride] {
            *x = 1e30;
        }
    }
    let tv = e.upload_f32("v", &v, &[v.len()]).unwrap();
    let ti = e.tensor("i", &[batch * k]).unwrap();
    let to = e.tensor("o", &[batch * k]).unwrap();
    let top = TopK {
        n,
        k,
        batch,
        in_batch: stride,
    };
    let io = TopKIo {
        values: &tv,
        indices: &ti,
        top_values: &to,
    };
    if split {
        let parts = top.parts();
        let si = e.tensor("split i", &[batch * parts * k]).unwrap();
        let sv = e.tensor("split v", &[batch * parts * k]).unwrap();
        let scratch = SplitScratch {
            indices: &si,
            values: &sv,
        };
        let [a, b] = top.build_split(e, io, scratch).unwrap();
        e.run(&[&a, &b]).unwrap();
    } else {
        e.run(&[&top.build(e, io).unwrap()]).unwrap();
    }
    let got_i = e.read_u32(&ti).unwrap();
    let got_v = e.read_f32(&to).unwrap();
    for b in 0..batch {
        let row = &v[b * stride..b * stride + n];
        let want = reference::top_k(row, k);
        let got = &got_i[b * k..(b + 1) * k];
        if let Some(pos) = (0..k).find(|&i| got[i] != want[i]) {
            panic!(
                "n={n} k={k} kind={kind} split={split} row {b}: first difference at rank {pos}: got index {} ({}), want {} ({})",
                got[pos], row[got[pos] as usize], want[pos], row[want[pos] as usize]
            );
        }
        for i in 0..k {
            assert_eq!(got_v[b * k + i].to_bits(), row[want[i] as usize].to_bits());
        }
    }
}

#[test]
fn exact_order_against_stable_sort() {
    let mut seed = 0;
    for &(n, k) in &[
        (1, 1),
        (5, 3),
        (300, 256),
        (8192, 256),
        (8192, 1024),
        (16384, 1024),
        (1000, 1000),
        (257, 1),
    ] {
        for kind in 0..3 {
            seed += 1;
            check(n, k, 2, kind, seed, false);
        }
    }
}

/// The split selection (parts of each row, then their winners) against the same stable sort:
/// the full-size and demo shapes, remainders in the last part, the most parts, batch 1 and 3.
#[test]
fn split_selection_equals_the_stable_sort() {
    let mut seed = 100;
    for &(n, k, parts) in &[
        (8192, 256, 8),
        (1024, 64, 4),
        (8191, 256, 7),
        (4100, 3, 16),
        (3000, 700, 1),
        (2048, 1, 16),
    ] {
        let top = TopK {
            n,
            k,
            batch: 1,
            in_batch: n,
        };
        assert_eq!(top.parts(), parts, "n={n} k={k}");
        for kind in 0..3 {
            for batch in [1, 3] {
                seed += 1;
                check(n, k, batch, kind, seed, true);
            }
        }
    }
}

#[test]
fn k_out_of_range_is_an_error() {
    let e = engine();
    let t = e.tensor("t", &[4096]).unwrap();
    let io = TopKIo {
        values: &t,
        indices: &t,
        top_values: &t,
    };
    let top = |n, k| TopK {
        n,
        k,
        batch: 1,
        in_batch: n,
    };
    assert!(top(10, 11).build(e, io).is_err());
    assert!(top(4000, 1025).build(e, io).is_err());
}
