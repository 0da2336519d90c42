//! Training-mode BatchNorm against an f64 CPU transcription of PyTorch's: batch mean and biased
//! variance per channel, the running statistics moved with the unbiased variance, the fused
//! residual and ReLU, and the backward through the statistics, on views from two rows to more
//! than the reductions' block limit, at offsets inside parameter pages.

use dsup_wgpu::kernels::batch_norm::{
    BatchNormBackwardIo, BatchNormForwardIo, BatchNormGrads, BatchNormTrain,
};
use dsup_wgpu::GpuTensor;

use crate::common::{assert_close, engine, Rng};

/// Per channel: (mean, biased variance, invstd), in f64.
pub fn statistics(x: &[f32], rows: usize, channels: usize, eps: f64) -> Vec<(f64, f64, f64)> {
    (0..channels)
        .map(|c| {
            let mean = (0..rows).map(|r| x[r * channels + c] as f64).sum::<f64>() / rows as f64;
            let var = (0..rows)
                .map(|r| (x[r * channels + c] as f64 - mean).powi(2))
                .sum::<f64>()
                / rows as f64;
            (mean, var, 1.0 / (var + eps).sqrt())
        })
        .collect()
}

struct View {
    bn: BatchNormTrain,
    x: Vec<f32>,
    page: Vec<f32>,
    running: Vec<f32>,
}

fn view(rng: &mut Rng, rows: usize, channels: usize) -> View {
    let bn = BatchNormTrain {
        gamma_offset: 64,
        beta_offset: 64 + channels + 3,
        mean_offset: 128,
        var_offset: 5,
        ..BatchNormTrain::new(rows, channels)
    };
    // A large common offset per channel, as conv outputs have: a one-pass sum of squares
    // would lose the variance's digits.
    let x: Vec<f32> = (0..rows * channels)
        .map(|i| rng.uniform(-1.0, 1.0) * (1.0 + (i % channels) as f32) + 30.0)
        .collect();
    let page = rng.vec(bn.beta_offset + channels + 7, -1.5, 1.5);
    let running = rng.vec(bn.mean_offset + channels, 0.1, 2.0);
    View {
        bn,
        x,
        page,
        running,
    }
}

fn upload(name: &str, v: &[f32]) -> GpuTensor {
    engine().upload_f32(name, v, &[v.len()]).unwrap()
}

#[test]
fn training_forward_normalises_by_the_batch_and_moves_the_running_statistics() {
    let e = engine();
    let mut rng = Rng::new(71);
    // (rows, channels, residual, relu, momentum)
    for &(rows, channels, residual, relu, momentum) in &[
        (2, 4, false, false, Some(0.1)),
        (37, 12, true, true, Some(0.1)),
        (1000, 8, false, true, None),
        (70_001, 4, true, false, Some(0.25)),
    ] {
        let mut v = view(&mut rng, rows, channels);
        v.bn.momentum = momentum;
        let bn = v.bn;
        let res = rng.vec(rows * channels, -1.0, 1.0);
        let (tx, tpage, trun, tres) = (
            upload("x", &v.x),
            upload("page", &v.page),
            upload("running", &v.running),
            upload("res", &res),
        );
        let stats = e.tensor("stats", &[bn.stats_len()]).unwrap();
        let partials = e.tensor("partials", &[bn.partials_len()]).unwrap();
        let y = e.tensor("y", &[rows * channels]).unwrap();
        let io = BatchNormForwardIo {
            x: &tx,
            residual: residual.then_some(&tres),
            params: &tpage,
            running: &trun,
            stats: &stats,
            partials: &partials,
            y: &y,
        };
        let passes = if relu {
            bn.build_forward_relu(e, io).unwrap()
        } else {
            bn.build_forward(e, io).unwrap()
        };
        e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
        let s = statistics(&v.x, rows, channels, bn.eps as f64);
        let mut want = vec![0.0f32; rows * channels];
        for r in 0..rows {
            for (c, &(mean, _, invstd)) in s.iter().enumerate() {
                let i = r * channels + c;
                let gamma = v.page[bn.gamma_offset + c] as f64;
                let beta = v.page[bn.beta_offset + c] as f64;
                let mut o = (v.x[i] as f64 - mean) * invstd * gamma + beta;
                if residual {
                    o += res[i] as f64;
                }
                if relu {
                    o = o.max(0.0);
                }
                want[i] = o as f32;
            }
        }
        let what = format!("batch norm {rows}x{channels}");
        assert_close(&what, &e.read_f32(&y).unwrap(), &want, 2e-5, 1e-5);
        let mut running = v.running.clone();
        if let Some(m) = momentum {
            let m = m as f64;
            for (c, &(mean, var, _)) in s.iter().enumerate() {
                let unbiased = var * rows as f64 / (rows - 1) as f64;
                let (a, b) = (bn.mean_offset + c, bn.var_offset + c);
                running[a] = ((1.0 - m) * v.running[a] as f64 + m * mean) as f32;
                running[b] = ((1.0 - m) * v.running[b] as f64 + m * unbiased) as f32;
            }
        }
        assert_close(
            &format!("{what} running"),
            &e.read_f32(&trun).unwrap(),
            &running,
            1e-5,
            1e-5,
        );
    }
    let t = e.tensor("t", &[64]).unwrap();
    let one_row = BatchNormTrain::new(1, 4);
    let io = BatchNormForwardIo {
        x: &t,
        residual: None,
        params: &t,
        running: &t,
        stats: &t,
        partials: &t,
        y: &t,
    };
    let err = one_row.build_forward(e, io).err().unwrap().to_string();
    assert!(err.contains("at least 2 rows"), "{err}");
}

#[test]
fn training_backward_goes_through_the_batch_statistics() {
    let e = engine();
    let mut rng = Rng::new(72);
    for &(rows, channels, accumulate) in &[(2, 4, false), (53, 12, true), (70_001, 8, false)] {
        let v = view(&mut rng, rows, channels);
        let bn = v.bn;
        let dy = rng.vec(rows * channels, -1.0, 1.0);
        let (tx, tpage, trun, tdy) = (
            upload("x", &v.x),
            upload("page", &v.page),
            upload("running", &v.running),
            upload("dy", &dy),
        );
        let stats = e.tensor("stats", &[bn.stats_len()]).unwrap();
        let partials = e.tensor("partials", &[bn.partials_len()]).unwrap();
        let y = e.tensor("y", &[rows * channels]).unwrap();
        let dx = e.tensor("dx", &[rows * channels]).unwrap();
        let grads0 = rng.vec(200, -1.0, 1.0);
        let tgrads = upload("grads", &grads0);
        let grads = BatchNormGrads {
            gamma_offset: 4,
            beta_offset: 100,
            accumulate,
        };
        let mut passes = bn
            .build_forward(
                e,
                BatchNormForwardIo {
                    x: &tx,
                    residual: None,
                    params: &tpage,
                    running: &trun,
                    stats: &stats,
                    partials: &partials,
                    y: &y,
                },
            )
            .unwrap();
        passes.extend(
            bn.build_backward(
                e,
                grads,
                BatchNormBackwardIo {
                    x: &tx,
                    dy: &tdy,
                    params: &tpage,
                    stats: &stats,
                    partials: &partials,
                    grads: &tgrads,
                    dx: &dx,
                },
            )
            .unwrap(),
        );
        e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
        let s = statistics(&v.x, rows, channels, bn.eps as f64);
        let n = rows as f64;
        let mut want_dx = vec![0.0f32; rows * channels];
        let mut want_grads = grads0.clone();
        for (c, &(mean, _, invstd)) in s.iter().enumerate() {
            let xhat = |r: usize| (v.x[r * channels + c] as f64 - mean) * invstd;
            let sum_dy: f64 = (0..rows).map(|r| dy[r * channels + c] as f64).sum();
            let dgamma: f64 = (0..rows)
                .map(|r| dy[r * channels + c] as f64 * xhat(r))
                .sum();
            let gamma = v.page[bn.gamma_offset + c] as f64;
            for r in 0..rows {
                let g = dy[r * channels + c] as f64;
                want_dx[r * channels + c] =
                    (gamma * invstd * (g - sum_dy / n - xhat(r) * dgamma / n)) as f32;
            }
            let base = |at: usize| if accumulate { grads0[at] as f64 } else { 0.0 };
            let (ga, gb) = (grads.gamma_offset + c, grads.beta_offset + c);
            want_grads[ga] = (base(ga) + dgamma) as f32;
            want_grads[gb] = (base(gb) + sum_dy) as f32;
        }
        let what = format!("batch norm backward {rows}x{channels}");
        // dx is a difference of terms of size gamma * invstd * dy, which cancel (to zero with
        // two rows, where the normalised values are +-1 whatever x is): rounding is relative
        // to that size, not to dx.
        let scale = s
            .iter()
            .enumerate()
            .map(|(c, &(_, _, invstd))| (v.page[bn.gamma_offset + c] as f64).abs() * invstd)
            .fold(1.0f64, f64::max) as f32;
        let atol = 2e-6 * (rows as f32).sqrt();
        assert_close(
            &format!("{what} dx"),
            &e.read_f32(&dx).unwrap(),
            &want_dx,
            atol * scale,
            1e-4,
        );
        assert_close(
            &format!("{what} dgamma, dbeta"),
            &e.read_f32(&tgrads).unwrap(),
            &want_grads,
            atol,
            1e-4,
        );
    }
}

#[test]
fn evaluation_mode_normalises_by_the_running_statistics_and_leaves_them() {
    let e = engine();
    let mut rng = Rng::new(73);
    let (rows, channels) = (301, 12);
    let v = view(&mut rng, rows, channels);
    let bn = v.bn;
    let res = rng.vec(rows * channels, -1.0, 1.0);
    let (tx, tpage, trun, tres) = (
        upload("x", &v.x),
        upload("page", &v.page),
        upload("running", &v.running),
        upload("res", &res),
    );
    let stats = e.tensor("stats", &[bn.stats_len()]).unwrap();
    let partials = e.tensor("partials", &[bn.partials_len()]).unwrap();
    let y = e.tensor("y", &[rows * channels]).unwrap();
    let io = BatchNormForwardIo {
        x: &tx,
        residual: Some(&tres),
        params: &tpage,
        running: &trun,
        stats: &stats,
        partials: &partials,
        y: &y,
    };
    let passes = bn.build_evaluation(e, io, true).unwrap();
    e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
    let mut want = vec![0.0f32; rows * channels];
    for (i, w) in want.iter_mut().enumerate() {
        let c = i % channels;
        let mean = v.running[bn.mean_offset + c] as f64;
        let var = v.running[bn.var_offset + c] as f64;
        let o = (v.x[i] as f64 - mean) / (var + 1e-5).sqrt() * v.page[bn.gamma_offset + c] as f64
            + v.page[bn.beta_offset + c] as f64
            + res[i] as f64;
        *w = o.max(0.0) as f32;
    }
    assert_close(
        "batch norm evaluation",
        &e.read_f32(&y).unwrap(),
        &want,
        1e-4,
        1e-5,
    );
    assert_eq!(
        e.read_f32(&trun).unwrap(),
        v.running,
        "running statistics moved"
    );
}
