//! A Linear layer's backward kernels against f64 CPU references on awkward shapes, and a whole
//! metric head (Linear, ReLU, Linear to one logit, BCE) differentiated by the kernels against
//! its gradients written out by hand.

use dsup_wgpu::kernels::loss::{BceIo, BceLoss, LogitsView};
use dsup_wgpu::kernels::matmul::{BLayout, BiasGrad, Matmul, MatmulIo, ReluBackward, WeightGrad};

use crate::common::{assert_close, engine, Rng};

#[test]
fn weight_gradients_sum_dy_transposed_times_x() {
    let e = engine();
    let mut rng = Rng::new(21);
    // (m, n, k, lda, ldb, c_offset, accumulate): one logit's layer (n = 1), ragged row blocks,
    // strided operands, an offset inside a gradient page, accumulation.
    for &(m, n, k, lda, ldb, c_offset, accumulate) in &[
        (1, 1, 4, 1, 4, 0, false),
        (7, 5, 8, 5, 8, 0, false),
        (300, 1, 1024, 1, 1024, 64, true),
        (513, 37, 120, 40, 124, 128, true),
        (64, 256, 256, 256, 256, 0, false),
        (70_000, 2, 4, 2, 4, 0, false),
    ] {
        let dy = rng.vec((m - 1) * lda + n, -1.0, 1.0);
        let x = rng.vec((m - 1) * ldb + k, -1.0, 1.0);
        let c0 = rng.vec(c_offset + n * k + 8, -1.0, 1.0);
        let tdy = e.upload_f32("dy", &dy, &[dy.len()]).unwrap();
        let tx = e.upload_f32("x", &x, &[x.len()]).unwrap();
        let tc = e.upload_f32("c", &c0, &[c0.len()]).unwrap();
        let grad = WeightGrad {
            lda,
            ldb,
            c_offset,
            accumulate,
            ..WeightGrad::new(m, n, k)
        };
        let passes = grad.build(e, &tdy, &tx, &tc).unwrap();
        e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
        let got = e.read_f32(&tc).unwrap();
        let mut want = c0.clone();
        for row in 0..n {
            for col in 0..k {
                let s: f64 = (0..m)
                    .map(|i| dy[i * lda + row] as f64 * x[i * ldb + col] as f64)
                    .sum();
                let base = if accumulate {
                    c0[c_offset + row * k + col] as f64
                } else {
                    0.0
                };
                want[c_offset + row * k + col] = (base + s) as f32;
            }
        }
        let what = format!("weight grad {m}x{n}x{k}");
        assert_close(&what, &got, &want, 1e-5 * (m as f32).sqrt(), 1e-5);
    }
    let t = e.tensor("t", &[64]).unwrap();
    assert!(
        WeightGrad::new(4, 4, 6).build(e, &t, &t, &t).is_err(),
        "k not a multiple of 4"
    );
    let small = e.tensor("small", &[16]).unwrap();
    let err = WeightGrad::new(4, 4, 8)
        .build(e, &t, &t, &small)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("weight gradient C"), "{err}");
}

#[test]
fn bias_gradients_are_column_sums() {
    let e = engine();
    let mut rng = Rng::new(22);
    // 200 000 rows: past the 65535 iterations llvmpipe allows any one loop.
    for &(m, n, lda, c_offset, accumulate) in &[
        (1, 1, 1, 0, false),
        (65537, 3, 3, 5, true),
        (200_000, 1, 1, 0, false),
        (100, 1024, 1030, 64, false),
        // Many rows of whole vec4 columns: summed in blocks of rows first, the last ragged.
        (8197, 256, 260, 8, true),
        (300, 8, 8, 0, false),
        // A wide dY: 70 001 columns.
        (3, 70_001, 70_003, 2, true),
    ] {
        let dy = rng.vec((m - 1) * lda + n, -1.0, 1.0);
        let c0 = rng.vec(c_offset + n, -1.0, 1.0);
        let tdy = e.upload_f32("dy", &dy, &[dy.len()]).unwrap();
        let tc = e.upload_f32("c", &c0, &[c0.len()]).unwrap();
        let grad = BiasGrad {
            lda,
            c_offset,
            accumulate,
            ..BiasGrad::new(m, n)
        };
        let passes = grad.build(e, &tdy, &tc).unwrap();
        e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
        let mut want = c0.clone();
        for col in 0..n {
            let s: f64 = (0..m).map(|i| dy[i * lda + col] as f64).sum();
            let base = if accumulate {
                c0[c_offset + col] as f64
            } else {
                0.0
            };
            want[c_offset + col] = (base + s) as f32;
        }
        let what = format!("bias grad {m}x{n}");
        assert_close(
            &what,
            &e.read_f32(&tc).unwrap(),
            &want,
            2e-6 * (m as f32).sqrt(),
            1e-5,
        );
    }
}

#[test]
fn relu_backward_passes_only_where_the_output_is_positive() {
    let e = engine();
    let mut rng = Rng::new(23);
    let len = 4 * 1001;
    let mut y = rng.vec(len, -1.0, 1.0);
    for v in y.iter_mut().step_by(7) {
        *v = 0.0; // the ReLU's kink: PyTorch's derivative there is 0
    }
    let g = rng.vec(len, -5.0, 5.0);
    let ty = e.upload_f32("y", &y, &[len]).unwrap();
    let tg = e.upload_f32("g", &g, &[len]).unwrap();
    e.run(&[&ReluBackward { len }.build(e, &ty, &tg).unwrap()])
        .unwrap();
    let want: Vec<f32> = y
        .iter()
        .zip(&g)
        .map(|(&y, &g)| if y > 0.0 { g } else { 0.0 })
        .collect();
    assert_eq!(e.read_f32(&tg).unwrap(), want);
    assert!(ReluBackward { len: 6 }.build(e, &ty, &tg).is_err());
}

/// One of DriveSuprim's metric heads on `m` queries: logit = W2 relu(W1 x + b1) + b2, scored by
/// a weighted BCE; every gradient from the kernels against the chain rule in f64.
#[test]
fn a_metric_heads_gradients_match_the_chain_rule() {
    let e = engine();
    let mut rng = Rng::new(24);
    let (m, d, hidden) = (333, 32, 64);
    let x = rng.vec(m * d, -1.0, 1.0);
    let w1 = rng.vec(hidden * d, -0.3, 0.3);
    let b1 = rng.vec(hidden, -0.1, 0.1);
    let w2 = rng.vec(hidden, -0.3, 0.3);
    let b2 = rng.vec(1, -0.1, 0.1);
    let targets: Vec<f32> = (0..m).map(|i| [0.0, 1.0, 0.5][i % 3]).collect();
    let weight = 3.0f32;
    // The forward in f64, keeping what the backward needs.
    let mut h = vec![0.0f64; m * hidden];
    let mut logits = vec![0.0f32; m];
    for i in 0..m {
        let mut z = b2[0] as f64;
        for j in 0..hidden {
            let pre: f64 = b1[j] as f64
                + (0..d)
                    .map(|c| w1[j * d + c] as f64 * x[i * d + c] as f64)
                    .sum::<f64>();
            h[i * hidden + j] = pre.max(0.0);
            z += w2[j] as f64 * h[i * hidden + j];
        }
        logits[i] = z as f32;
    }
    let h32: Vec<f32> = h.iter().map(|&v| v as f32).collect();
    // The backward by hand: dz = (sigmoid(z) - y) * weight / m (collision head: 0.5 -> 0).
    let dz: Vec<f64> = (0..m)
        .map(|i| {
            let y = if targets[i] == 0.5 {
                0.0
            } else {
                targets[i] as f64
            };
            (1.0 / (1.0 + (-(logits[i] as f64)).exp()) - y) * weight as f64 / m as f64
        })
        .collect();
    let mut want_w2 = vec![0.0f64; hidden];
    let mut want_b2 = 0.0f64;
    let mut dh = vec![0.0f64; m * hidden];
    for i in 0..m {
        want_b2 += dz[i];
        for j in 0..hidden {
            want_w2[j] += dz[i] * h[i * hidden + j];
            dh[i * hidden + j] = if h[i * hidden + j] > 0.0 {
                dz[i] * w2[j] as f64
            } else {
                0.0
            };
        }
    }
    let mut want_w1 = vec![0.0f64; hidden * d];
    let mut want_b1 = vec![0.0f64; hidden];
    let mut want_dx = vec![0.0f64; m * d];
    for i in 0..m {
        for j in 0..hidden {
            let g = dh[i * hidden + j];
            want_b1[j] += g;
            for c in 0..d {
                want_w1[j * d + c] += g * x[i * d + c] as f64;
                want_dx[i * d + c] += g * w1[j * d + c] as f64;
            }
        }
    }
    // The kernels, the head's parameters in one gradient page: W1, b1, W2, b2 at 64-float
    // offsets, as the training layout places them.
    let (o_w1, o_b1, o_w2, o_b2) = (0, hidden * d, hidden * d + 64, hidden * d + 128);
    let page = e.tensor("grad page", &[o_b2 + 64]).unwrap();
    let t_logits = e.upload_f32("logits", &logits, &[m]).unwrap();
    let t_targets = e.upload_f32("targets", &targets, &[m]).unwrap();
    let t_dz = e.tensor("dz", &[m]).unwrap();
    let head = BceLoss {
        count: m,
        weight,
        shift: 0.0,
        three_to_two: true,
        partial_offset: 0,
        logits: LogitsView::packed(m),
        targets_offset: 0,
        accumulate: false,
    };
    let partials = e.tensor("partials", &[head.partials()]).unwrap();
    let t_h = e.upload_f32("h", &h32, &[m * hidden]).unwrap();
    let t_x = e.upload_f32("x", &x, &[m * d]).unwrap();
    let t_w1 = e.upload_f32("w1", &w1, &[hidden * d]).unwrap();
    let t_w2 = e.upload_f32("w2", &w2, &[hidden]).unwrap();
    let t_dh = e.tensor("dh", &[m * hidden]).unwrap();
    let t_dx = e.tensor("dx", &[m * d]).unwrap();
    let bce = BceIo {
        logits: &t_logits,
        targets: &t_targets,
        teacher: None,
        grad: &t_dz,
        partials: &partials,
    };
    let at = |offset| WeightGrad {
        c_offset: offset,
        ..WeightGrad::new(m, 1, hidden)
    };
    let mut steps = vec![head.build(e, bce).unwrap()];
    steps.extend(at(o_w2).build(e, &t_dz, &t_h, &page).unwrap());
    steps.extend(
        BiasGrad {
            c_offset: o_b2,
            ..BiasGrad::new(m, 1)
        }
        .build(e, &t_dz, &page)
        .unwrap(),
    );
    // dH = dz · W2 (K = 1), then through the ReLU.
    steps.push(
        Matmul::new(m, hidden, 1)
            .b_layout(BLayout::RowMajor)
            .build(e, MatmulIo::new(&t_dz, &t_w2, &t_dh))
            .unwrap(),
    );
    steps.push(
        ReluBackward { len: m * hidden }
            .build(e, &t_h, &t_dh)
            .unwrap(),
    );
    steps.extend(
        WeightGrad {
            c_offset: o_w1,
            ..WeightGrad::new(m, hidden, d)
        }
        .build(e, &t_dh, &t_x, &page)
        .unwrap(),
    );
    steps.extend(
        BiasGrad {
            c_offset: o_b1,
            ..BiasGrad::new(m, hidden)
        }
        .build(e, &t_dh, &page)
        .unwrap(),
    );
    // dX = dH · W1, W1 being [hidden, d] row-major.
    steps.push(
        Matmul::new(m, d, hidden)
            .b_layout(BLayout::RowMajor)
            .build(e, MatmulIo::new(&t_dh, &t_w1, &t_dx))
            .unwrap(),
    );
    e.run(&steps.iter().collect::<Vec<_>>()).unwrap();
    let got = e.read_f32(&page).unwrap();
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let tol = 1e-6;
    assert_close(
        "dW1",
        &got[o_w1..o_w1 + hidden * d],
        &f32s(&want_w1),
        tol,
        1e-4,
    );
    assert_close("db1", &got[o_b1..o_b1 + hidden], &f32s(&want_b1), tol, 1e-4);
    assert_close("dW2", &got[o_w2..o_w2 + hidden], &f32s(&want_w2), tol, 1e-4);
    assert_close("db2", &got[o_b2..o_b2 + 1], &f32s(&[want_b2]), tol, 1e-4);
    assert_close(
        "dX",
        &e.read_f32(&t_dx).unwrap(),
        &f32s(&want_dx),
        tol,
        1e-4,
    );
}

/// The weight gradient through the forward's GEMM (dY turned into columns, the product apart,
/// added into the page) gives what the direct kernel gives, replacing and adding.
#[test]
fn weight_gradients_through_the_gemm_match_the_reference() {
    use dsup_wgpu::kernels::matmul::WeightGradScratch;
    let e = engine();
    let mut rng = Rng::new(24);
    for &(m, n, k, c_offset, accumulate) in &[
        (1024, 37, 128, 64, true),
        (65536, 4, 4, 0, false),
        (2048, 256, 1024, 128, true),
    ] {
        let grad = WeightGrad {
            c_offset,
            accumulate,
            ..WeightGrad::new(m, n, k)
        };
        assert!(grad.gemm_suits(), "{grad:?}");
        let dy = rng.vec(m * n, -1.0, 1.0);
        let x = rng.vec(m * k, -1.0, 1.0);
        let c0 = rng.vec(c_offset + n * k + 8, -1.0, 1.0);
        let tdy = e.upload_f32("dy", &dy, &[dy.len()]).unwrap();
        let tx = e.upload_f32("x", &x, &[x.len()]).unwrap();
        let tc = e.upload_f32("c", &c0, &[c0.len()]).unwrap();
        let transposed = e.tensor("dy columns", &[n * m]).unwrap();
        let product = e.tensor("product", &[n * k]).unwrap();
        let scratch = WeightGradScratch {
            transposed: &transposed,
            product: &product,
        };
        let passes = grad.build_as_gemm(e, scratch, &tdy, &tx, &tc).unwrap();
        e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
        let got = e.read_f32(&tc).unwrap();
        let mut want = c0.clone();
        for row in 0..n {
            for col in 0..k {
                let s: f64 = (0..m)
                    .map(|i| dy[i * n + row] as f64 * x[i * k + col] as f64)
                    .sum();
                let base = if accumulate {
                    c0[c_offset + row * k + col] as f64
                } else {
                    0.0
                };
                want[c_offset + row * k + col] = (base + s) as f32;
            }
        }
        let what = format!("weight grad as a GEMM {m}x{n}x{k}");
        assert_close(&what, &got, &want, 1e-5 * (m as f32).sqrt(), 1e-5);
    }
    let unaligned = WeightGrad::new(1023, 64, 64);
    assert!(
        !unaligned.gemm_suits(),
        "rows not whole vec4s take the direct kernel"
    );
}
