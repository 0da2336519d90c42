use dsup_wgpu::kernels::scoring::{Score, ScoreIo};
use dsup_wgpu::model::{Head, ScoreWeights};

#[derive(Copy, Clone, PartialEq)]
enum LogMode {
    Official,
    Stable,
}

use dsup_wgpu::Engine;

use crate::common::{assert_close, both_engines, Rng};

fn idx(h: Head) -> usize {
    Head::ALL.iter().position(|&x| x == h).unwrap()
}

/// The official arithmetic in f32: probabilities first, then `ln`, 0 giving -inf.
fn official(n: usize, l: &[f32], w: &ScoreWeights) -> Vec<f32> {
    let head = |h: Head, i: usize| l[idx(h) * n + i];
    let mx = (0..n)
        .map(|i| head(Head::Imitation, i))
        .fold(f32::MIN, f32::max);
    let e: Vec<f32> = (0..n)
        .map(|i| (head(Head::Imitation, i) - mx).exp())
        .collect();
    let inv = 1.0 / e.iter().map(|&v| f64::from(v)).sum::<f64>() as f32;
    let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
    let ln = |x: f32| if x <= 0.0 { f32::NEG_INFINITY } else { x.ln() };
    (0..n)
        .map(|i| {
            let g = w.ttc * sig(head(Head::TimeToCollision, i))
                + w.ep * sig(head(Head::EgoProgress, i))
                + w.lk * sig(head(Head::LaneKeeping, i))
                + w.hc * sig(head(Head::HistoryComfort, i));
            w.imi * ln(e[i] * inv)
                + w.tl * ln(sig(head(Head::TrafficLightCompliance, i)))
                + w.nc * ln(sig(head(Head::NoAtFaultCollisions, i)))
                + w.dac * ln(sig(head(Head::DrivableAreaCompliance, i)))
                + w.ddc * ln(sig(head(Head::DrivingDirectionCompliance, i)))
                + w.group * ln(g)
        })
        .collect()
}

/// log-softmax and log-sigmoid in f64, finite for finite logits.
fn stable(n: usize, l: &[f32], w: &ScoreWeights) -> Vec<f32> {
    let head = |h: Head, i: usize| f64::from(l[idx(h) * n + i]);
    let mx = (0..n)
        .map(|i| head(Head::Imitation, i))
        .fold(f64::MIN, f64::max);
    let lse = (0..n)
        .map(|i| (head(Head::Imitation, i) - mx).exp())
        .sum::<f64>()
        .ln()
        + mx;
    let ls = |x: f64| x.min(0.0) - (1.0 + (-x.abs()).exp()).ln();
    (0..n)
        .map(|i| {
            // Terms of the group in log space; summing the exponentials after subtracting the
            // largest keeps it finite when each sigmoid underflows.
            let t = [
                (w.ttc, Head::TimeToCollision),
                (w.ep, Head::EgoProgress),
                (w.lk, Head::LaneKeeping),
                (w.hc, Head::HistoryComfort),
            ]
            .map(|(c, h)| f64::from(c).ln() + ls(head(h, i)));
            let tm = t.iter().cloned().fold(f64::MIN, f64::max);
            let log_g = tm + t.iter().map(|v| (v - tm).exp()).sum::<f64>().ln();
            (f64::from(w.imi) * (head(Head::Imitation, i) - lse)
                + f64::from(w.tl) * ls(head(Head::TrafficLightCompliance, i))
                + f64::from(w.nc) * ls(head(Head::NoAtFaultCollisions, i))
                + f64::from(w.dac) * ls(head(Head::DrivableAreaCompliance, i))
                + f64::from(w.ddc) * ls(head(Head::DrivingDirectionCompliance, i))
                + f64::from(w.group) * log_g) as f32
        })
        .collect()
}

fn logits(rng: &mut Rng, n: usize, extreme: bool) -> Vec<f32> {
    let mut l = rng.vec(9 * n, -6.0, 6.0);
    if extreme {
        // Far below the maximum imitation logit, and metric logits whose sigmoid underflows:
        // the official arithmetic must give -inf there, the stable one must not.
        for i in (0..n).step_by(3) {
            l[idx(Head::Imitation) * n + i] = -250.0;
        }
        for i in (1..n).step_by(5) {
            l[idx(Head::NoAtFaultCollisions) * n + i] = -150.0;
        }
        for i in (2..n).step_by(7) {
            for h in [
                Head::TimeToCollision,
                Head::EgoProgress,
                Head::LaneKeeping,
                Head::HistoryComfort,
            ] {
                l[idx(h) * n + i] = -200.0;
            }
        }
    }
    l
}

fn run(n: usize, batch: usize, l: &[f32], w: &ScoreWeights, mode: LogMode) -> Vec<f32> {
    let [e, gpu] = both_engines();
    let got = run_on(e, n, batch, l, w, mode);
    // The GPU tuning's subgroup reductions add in another order: within f32 rounding.
    let on_gpu = run_on(gpu, n, batch, l, w, mode);
    assert_close("scores with subgroup reductions", &on_gpu, &got, 2e-5, 2e-6);
    got
}

fn run_on(
    e: &Engine,
    n: usize,
    batch: usize,
    l: &[f32],
    w: &ScoreWeights,
    mode: LogMode,
) -> Vec<f32> {
    let tl = e.upload_f32("logits", l, &[l.len()]).unwrap();
    let out_batch = n + 3;
    let ts = e.tensor("scores", &[batch * out_batch]).unwrap();
    let score = Score {
        n,
        batch,
        in_batch: 9 * n,
        out_batch,
        coefficients: w.coefficients(),
        stable: mode == LogMode::Stable,
    };
    let io = ScoreIo {
        logits: &tl,
        scores: &ts,
    };
    assert_eq!(score.parts(), (n / 1024).clamp(1, Score::MAX_PARTS));
    let d = score.build(e, io).unwrap();
    e.run(&[&d]).unwrap();
    let all = e.read_f32(&ts).unwrap();
    (0..batch)
        .flat_map(|b| all[b * out_batch..b * out_batch + n].to_vec())
        .collect()
}

#[test]
fn official_arithmetic_including_underflow() {
    let w = ScoreWeights::default();
    // 8192 and 5000 spread over 8 and 4 workgroups per row (5000 unevenly), 300 over one.
    for (seed, &n) in [1usize, 7, 300, 5000, 8192].iter().enumerate() {
        let mut rng = Rng::new(seed as u64);
        for extreme in [false, true] {
            let batch = 2;
            let l: Vec<f32> = (0..batch)
                .flat_map(|_| logits(&mut rng, n, extreme))
                .collect();
            let got = run(n, batch, &l, &w, LogMode::Official);
            let want: Vec<f32> = (0..batch)
                .flat_map(|b| official(n, &l[b * 9 * n..(b + 1) * 9 * n], &w))
                .collect();
            if extreme && n > 2 {
                assert!(
                    want.iter().any(|v| v.is_infinite()),
                    "the case must exercise -inf"
                );
            }
            assert_close(
                &format!("official n={n} extreme={extreme}"),
                &got,
                &want,
                2e-4,
                1e-5,
            );
        }
    }
}

#[test]
fn stable_mode_stays_finite() {
    let w = ScoreWeights {
        imi: 0.5,
        ..ScoreWeights::default()
    };
    for (seed, &n) in [1usize, 5, 256, 4097].iter().enumerate() {
        let mut rng = Rng::new(50 + seed as u64);
        let l = logits(&mut rng, n, true);
        let got = run(n, 1, &l, &w, LogMode::Stable);
        assert!(got.iter().all(|v| v.is_finite()));
        assert_close(
            &format!("stable n={n}"),
            &got,
            &stable(n, &l, &w),
            2e-3,
            1e-5,
        );
    }
}
