//! Copies, repeats and row broadcasts, and the scalar take, against CPU index arithmetic.

use dsup_wgpu::kernels::broadcast::Broadcast;
use dsup_wgpu::kernels::gather::Take;

use crate::common::{engine, Rng};

#[test]
fn broadcasts_read_the_source_where_their_formula_says() {
    let e = engine();
    let mut rng = Rng::new(81);
    let src = rng.vec(4096, -1.0, 1.0);
    let tsrc = e.upload_f32("src", &src, &[src.len()]).unwrap();
    for b in [
        Broadcast::copy(36, 64),
        Broadcast::repeat(20, 3),
        Broadcast::repeat_rows(3, 8, 5),
        Broadcast {
            len: 96,
            outer: 24,
            outer_stride: 12,
            inner: 8,
            src_offset: 4,
        },
    ] {
        let out = e.tensor("out", &[b.len]).unwrap();
        e.run(&[&b.build(e, &tsrc, &out).unwrap()]).unwrap();
        let want: Vec<f32> = (0..b.len)
            .map(|i| src[b.src_offset + (i / b.outer) * b.outer_stride + i % b.inner])
            .collect();
        assert_eq!(e.read_f32(&out).unwrap(), want, "{b:?}");
    }
    let small = e.tensor("small", &[8]).unwrap();
    let err = Broadcast::copy(16, 0)
        .build(e, &small, &small)
        .unwrap_err()
        .to_string();
    assert!(err.contains("broadcast source"), "{err}");
    assert!(
        Broadcast::copy(6, 0).build(e, &tsrc, &tsrc).is_err(),
        "not whole vec4s"
    );
}

#[test]
fn take_picks_each_rows_values_by_its_items_indices() {
    let e = engine();
    let mut rng = Rng::new(82);
    let (n, k, batch, heads) = (37, 5, 3, 8);
    let src = rng.vec(heads * batch * n, -1.0, 1.0);
    let mut indices: Vec<u32> = (0..batch * k).map(|_| rng.below(n) as u32).collect();
    indices[7] = n as u32 + 2; // past the row: reads 0
    let tsrc = e.upload_f32("src", &src, &[src.len()]).unwrap();
    let tidx = e.upload_u32("idx", &indices, &[indices.len()]).unwrap();
    let out = e.tensor("out", &[heads * batch * k]).unwrap();
    let t = Take { n, k, batch, heads };
    e.run(&[&t.build(e, &tsrc, &tidx, &out).unwrap()]).unwrap();
    let mut want = vec![0.0f32; heads * batch * k];
    for h in 0..heads {
        for b in 0..batch {
            for i in 0..k {
                let j = indices[b * k + i] as usize;
                if j < n {
                    want[(h * batch + b) * k + i] = src[(h * batch + b) * n + j];
                }
            }
        }
    }
    assert_eq!(e.read_f32(&out).unwrap(), want);
}
