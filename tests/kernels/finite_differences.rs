//! Every training gradient the kernels compute, against central differences of its forward in
//! f64: a reference that shares no algebra with the backward formulas (the other tests check
//! the kernels against those formulas written out; a slip in the derivation would pass both).
//! Each loss is a scalar of the inputs, `L = sum(d_out * f(x))` where the op has an output
//! gradient, so dL/dx is what the backward kernel returns for that `d_out`.

use dsup_wgpu::kernels::attention::{AttentionBackward, AttentionBackwardIo};
use dsup_wgpu::kernels::layernorm::{LayerNormBackward, LayerNormBackwardIo};
use dsup_wgpu::kernels::loss::{BceIo, BceLoss, LogitsView, SoftCrossEntropy, SoftCrossEntropyIo};
use dsup_wgpu::kernels::pool::{MaxPoolBackwardIo, Pool, PoolOp};
use dsup_wgpu::Size;

use crate::common::{engine, Rng};

/// dL/dx_i by central differences for every i, in f64.
fn central_differences(x: &[f32], loss: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let mut at: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    (0..x.len())
        .map(|i| {
            let h = 1e-6 * at[i].abs().max(1.0);
            let v = at[i];
            at[i] = v + h;
            let up = loss(&at);
            at[i] = v - h;
            let down = loss(&at);
            at[i] = v;
            (up - down) / (2.0 * h)
        })
        .collect()
}

/// The kernel's f32 gradient agrees with the difference quotient to f32's precision.
fn assert_matches(what: &str, got: &[f32], want: &[f64], atol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(scale > 0.0, "{what}: a gradient of zeros checks nothing");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g as f64 - w).abs() <= atol + 1e-3 * w.abs(),
            "{what}[{i}]: kernel {g}, finite differences {w} (largest {scale})"
        );
    }
}

fn upload(name: &str, data: &[f32]) -> dsup_wgpu::GpuTensor {
    engine().upload_f32(name, data, &[data.len()]).unwrap()
}

#[test]
fn attention_gradients_are_the_forwards_derivatives() {
    let e = engine();
    let mut rng = Rng::new(51);
    let (nq, nk, heads, hd, batch) = (5, 7, 2, 8, 2);
    let w = heads * hd;
    let a = AttentionBackward::packed(nq, nk, heads, hd, batch);
    let q = rng.vec(batch * nq * w, -1.5, 1.5);
    let k = rng.vec(batch * nk * w, -1.5, 1.5);
    let v = rng.vec(batch * nk * w, -1.0, 1.0);
    let d_o = rng.vec(batch * nq * w, -1.0, 1.0);
    // O = softmax(Q Kᵀ / sqrt(hd)) V per batch and head, packed; L = sum(dO * O).
    let forward = |q: &[f64], k: &[f64], v: &[f64]| -> Vec<f64> {
        let mut o = vec![0.0; batch * nq * w];
        for b in 0..batch {
            for h in 0..heads {
                for i in 0..nq {
                    let qi = |c| q[(b * nq + i) * w + h * hd + c];
                    let s: Vec<f64> = (0..nk)
                        .map(|j| {
                            (0..hd)
                                .map(|c| qi(c) * k[(b * nk + j) * w + h * hd + c])
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
                    for (j, sj) in s.iter().enumerate() {
                        let p = (sj - m).exp() / z;
                        for c in 0..hd {
                            o[(b * nq + i) * w + h * hd + c] +=
                                p * v[(b * nk + j) * w + h * hd + c];
                        }
                    }
                }
            }
        }
        o
    };
    let f64s = |x: &[f32]| x.iter().map(|&v| v as f64).collect::<Vec<f64>>();
    let (q64, k64, v64) = (f64s(&q), f64s(&k), f64s(&v));
    let loss = |o: Vec<f64>| o.iter().zip(&d_o).map(|(o, g)| o * *g as f64).sum::<f64>();
    let want_q = central_differences(&q, |x| loss(forward(x, &k64, &v64)));
    let want_k = central_differences(&k, |x| loss(forward(&q64, x, &v64)));
    let want_v = central_differences(&v, |x| loss(forward(&q64, &k64, x)));
    let o: Vec<f32> = forward(&q64, &k64, &v64)
        .iter()
        .map(|&x| x as f32)
        .collect();
    let (tq, tk, tv, to, tdo) = (
        upload("q", &q),
        upload("k", &k),
        upload("v", &v),
        upload("o", &o),
        upload("dO", &d_o),
    );
    let stats = e.tensor("stats", &[2 * batch * heads * nq]).unwrap();
    let (dq, dk, dv) = (
        e.tensor("dQ", &[q.len()]).unwrap(),
        e.tensor("dK", &[k.len()]).unwrap(),
        e.tensor("dV", &[v.len()]).unwrap(),
    );
    let io = AttentionBackwardIo {
        q: &tq,
        k: &tk,
        v: &tv,
        o: &to,
        d_o: &tdo,
        stats: &stats,
        d_q: &dq,
        d_k: &dk,
        d_v: &dv,
    };
    let passes = a.build(e, io).unwrap();
    e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
    assert_matches("attention dQ", &e.read_f32(&dq).unwrap(), &want_q, 1e-5);
    assert_matches("attention dK", &e.read_f32(&dk).unwrap(), &want_k, 1e-5);
    assert_matches("attention dV", &e.read_f32(&dv).unwrap(), &want_v, 1e-5);
}

#[test]
fn layernorm_gradients_are_the_forwards_derivatives() {
    let e = engine();
    let mut rng = Rng::new(52);
    let (rows, width, eps) = (6, 12, 1e-5);
    let x = rng.vec(rows * width, -2.0, 2.0);
    let y = rng.vec(rows * width, -2.0, 2.0);
    let gamma = rng.vec(width, 0.5, 1.5);
    let beta = rng.vec(width, -0.5, 0.5);
    let d_out = rng.vec(rows * width, -1.0, 1.0);
    // L = sum(d_out * (LN(x + y) * gamma + beta)).
    let loss = |x: &[f64], gamma: &[f64], beta: &[f64]| -> f64 {
        let mut total = 0.0;
        for r in 0..rows {
            let z: Vec<f64> = (0..width)
                .map(|c| x[r * width + c] + y[r * width + c] as f64)
                .collect();
            let mean = z.iter().sum::<f64>() / width as f64;
            let var = z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / width as f64;
            for c in 0..width {
                let out = (z[c] - mean) / (var + eps).sqrt() * gamma[c] + beta[c];
                total += d_out[r * width + c] as f64 * out;
            }
        }
        total
    };
    let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    let (x64, g64, b64) = (f64s(&x), f64s(&gamma), f64s(&beta));
    let want_x = central_differences(&x, |v| loss(v, &g64, &b64));
    let want_gamma = central_differences(&gamma, |v| loss(&x64, v, &b64));
    let want_beta = central_differences(&beta, |v| loss(&x64, &g64, v));
    let (tx, ty, tg, td) = (
        upload("x", &x),
        upload("y", &y),
        upload("gamma", &gamma),
        upload("d_out", &d_out),
    );
    let stats = e.tensor("stats", &[2 * rows]).unwrap();
    let d_in = e.tensor("d_in", &[rows * width]).unwrap();
    let grads = e.tensor("grads", &[128]).unwrap();
    let backward = LayerNormBackward {
        rows,
        width,
        eps: eps as f32,
        gamma_offset: 0,
        beta_offset: 64,
        accumulate: false,
    };
    let io = LayerNormBackwardIo {
        x: &tx,
        y: Some(&ty),
        gamma: &tg,
        d_out: &td,
        stats: &stats,
        d_in: &d_in,
        grads: &grads,
    };
    let passes = backward.build(e, io).unwrap();
    e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
    let got = e.read_f32(&grads).unwrap();
    assert_matches("layernorm dx", &e.read_f32(&d_in).unwrap(), &want_x, 1e-5);
    assert_matches("layernorm dgamma", &got[..width], &want_gamma, 1e-5);
    assert_matches("layernorm dbeta", &got[64..64 + width], &want_beta, 1e-5);
}

#[test]
fn loss_gradients_are_the_losses_derivatives() {
    let e = engine();
    let mut rng = Rng::new(53);
    // BCE with logits over one head, soft labels toward a teacher and 0.5 -> 0.
    let count = 40;
    let logits = rng.vec(count, -6.0, 6.0);
    let targets: Vec<f32> = (0..count).map(|i| [0.0, 0.5, 1.0, 0.3][i % 4]).collect();
    let teacher = rng.vec(count, -4.0, 4.0);
    let (weight, shift) = (2.0f32, 0.15f32);
    let soft: Vec<f64> = (0..count)
        .map(|i| {
            let t = 1.0 / (1.0 + (-teacher[i]).exp());
            let y = targets[i] + (t - targets[i]).clamp(-shift, shift);
            if y == 0.5 {
                0.0
            } else {
                y as f64
            }
        })
        .collect();
    let bce = |x: &[f64]| -> f64 {
        let sum: f64 = x
            .iter()
            .zip(&soft)
            .map(|(&x, &y)| x.max(0.0) - x * y + (-x.abs()).exp().ln_1p())
            .sum();
        sum * weight as f64 / count as f64
    };
    let want = central_differences(&logits, bce);
    let head = BceLoss {
        count,
        weight,
        shift,
        three_to_two: true,
        partial_offset: 0,
        logits: LogitsView::packed(count),
        targets_offset: 0,
        accumulate: false,
    };
    let (tl, ty, tt) = (
        upload("logits", &logits),
        upload("targets", &targets),
        upload("teacher", &teacher),
    );
    let grad = e.tensor("grad", &[count]).unwrap();
    let partials = e.tensor("partials", &[head.partials()]).unwrap();
    let io = BceIo {
        logits: &tl,
        targets: &ty,
        teacher: Some(&tt),
        grad: &grad,
        partials: &partials,
    };
    e.run(&[&head.build(e, io).unwrap()]).unwrap();
    assert_matches("bce", &e.read_f32(&grad).unwrap(), &want, 1e-7);

    // The imitation cross-entropy over an indexed subset of target logits.
    let (rows, n, target_n) = (2, 9, 30);
    let z = rng.vec(rows * n, -3.0, 3.0);
    let targets: Vec<f32> = rng.vec(rows * target_n, -6.0, 0.0);
    let indices: Vec<u32> = (0..rows * n).map(|_| rng.below(target_n) as u32).collect();
    let ce = |z: &[f64]| -> f64 {
        let mut total = 0.0;
        for r in 0..rows {
            let l: Vec<f64> = (0..n)
                .map(|j| targets[r * target_n + indices[r * n + j] as usize] as f64)
                .collect();
            let lz = |v: &[f64]| v.iter().map(|x| x.exp()).sum::<f64>().ln();
            let (zl, ll) = (lz(&z[r * n..(r + 1) * n]), lz(&l));
            for j in 0..n {
                total -= (l[j] - ll).exp() * (z[r * n + j] - zl);
            }
        }
        total / rows as f64
    };
    let want = central_differences(&z, ce);
    let loss = SoftCrossEntropy {
        rows,
        n,
        target_n,
        weight: 1.0,
        partial_offset: 0,
        logits_offset: 0,
        logits_stride: n,
        accumulate: false,
    };
    let (tz, tt, ti) = (
        upload("z", &z),
        upload("targets", &targets),
        e.upload_u32("indices", &indices, &[indices.len()]).unwrap(),
    );
    let grad = e.tensor("grad", &[rows * n]).unwrap();
    let partials = e.tensor("partials", &[rows]).unwrap();
    let io = SoftCrossEntropyIo {
        logits: &tz,
        target_logits: &tt,
        indices: Some(&ti),
        grad: &grad,
        partials: &partials,
    };
    e.run(&[&loss.build(e, io).unwrap()]).unwrap();
    assert_matches(
        "soft cross-entropy",
        &e.read_f32(&grad).unwrap(),
        &want,
        1e-6,
    );
}

#[test]
fn max_pool_gradient_is_the_forwards_derivative() {
    let e = engine();
    let mut rng = Rng::new(54);
    let (batch, h, w, c) = (1, 7, 9, 4);
    let op = PoolOp::STEM;
    let pool = Pool::new(op, batch, Size::new(w, h), c);
    let out = pool.out_size();
    // Continuous values: no ties, so the maximum is differentiable at the point.
    let x = rng.vec(batch * h * w * c, -1.0, 1.0);
    let d_out = rng.vec(out.pixels() * c, -1.0, 1.0);
    let loss = |x: &[f64]| -> f64 {
        let mut total = 0.0;
        for oy in 0..out.height {
            for ox in 0..out.width {
                for ch in 0..c {
                    let mut best = f64::NEG_INFINITY;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (y, xx) = ((oy * 2 + ky) as isize - 1, (ox * 2 + kx) as isize - 1);
                            if y >= 0 && xx >= 0 && y < h as isize && xx < w as isize {
                                best = best.max(x[((y as usize) * w + xx as usize) * c + ch]);
                            }
                        }
                    }
                    total += best * d_out[(oy * out.width + ox) * c + ch] as f64;
                }
            }
        }
        total
    };
    let want = central_differences(&x, loss);
    let (tx, td) = (upload("x", &x), upload("d_out", &d_out));
    let d_in = e.tensor("d_in", &[x.len()]).unwrap();
    let io = MaxPoolBackwardIo {
        input: &tx,
        d_out: &td,
        d_in: &d_in,
    };
    e.run(&[&pool.build_max_backward(e, io).unwrap()]).unwrap();
    assert_matches("max pool", &e.read_f32(&d_in).unwrap(), &want, 1e-6);
}

/// A metric head (Linear, ReLU, Linear to one logit, BCE) differentiated by the Linear
/// backward kernels, against differences of the head's whole forward.
#[test]
fn a_metric_heads_gradients_are_its_forwards_derivatives() {
    use dsup_wgpu::kernels::matmul::{
        BLayout, BiasGrad, Matmul, MatmulIo, ReluBackward, WeightGrad,
    };
    let e = engine();
    let mut rng = Rng::new(55);
    let (m, d, hidden) = (9, 8, 12);
    let x = rng.vec(m * d, -1.0, 1.0);
    let w1 = rng.vec(hidden * d, -0.5, 0.5);
    let b1 = rng.vec(hidden, -0.2, 0.2);
    let w2 = rng.vec(hidden, -0.5, 0.5);
    let b2 = rng.vec(1, -0.2, 0.2);
    let y: Vec<f64> = (0..m).map(|i| [0.0, 1.0, 0.25][i % 3]).collect();
    // Parameters and input as one vector: [x | w1 | b1 | w2 | b2].
    let all: Vec<f32> = [&x[..], &w1, &b1, &w2, &b2].concat();
    let (ox, ow1, ob1, ow2, ob2) = (
        0,
        m * d,
        m * d + hidden * d,
        m * d + hidden * d + hidden,
        all.len() - 1,
    );
    let head = |v: &[f64]| -> (Vec<f64>, Vec<f64>) {
        let (mut h, mut z) = (vec![0.0; m * hidden], vec![0.0; m]);
        for i in 0..m {
            z[i] = v[ob2];
            for j in 0..hidden {
                let pre = v[ob1 + j]
                    + (0..d)
                        .map(|c| v[ow1 + j * d + c] * v[ox + i * d + c])
                        .sum::<f64>();
                h[i * hidden + j] = pre.max(0.0);
                z[i] += v[ow2 + j] * h[i * hidden + j];
            }
        }
        (h, z)
    };
    let loss = |v: &[f64]| -> f64 {
        let (_, z) = head(v);
        z.iter()
            .zip(&y)
            .map(|(&z, &y)| z.max(0.0) - z * y + (-z.abs()).exp().ln_1p())
            .sum::<f64>()
            / m as f64
    };
    let want = central_differences(&all, loss);
    let all64: Vec<f64> = all.iter().map(|&v| v as f64).collect();
    let (h, z) = head(&all64);
    let to32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (th, tz) = (upload("h", &to32(&h)), upload("z", &to32(&z)));
    let ty = upload("y", &to32(&y));
    let (tx, tw1, tw2) = (upload("x", &x), upload("w1", &w1), upload("w2", &w2));
    let (dz, dh, dx) = (
        e.tensor("dz", &[m]).unwrap(),
        e.tensor("dh", &[m * hidden]).unwrap(),
        e.tensor("dx", &[m * d]).unwrap(),
    );
    let page = e.tensor("page", &[256]).unwrap();
    let (pw1, pb1, pw2, pb2) = (0, 128, 192, 240);
    let bce = BceLoss {
        count: m,
        weight: 1.0,
        shift: 0.0,
        three_to_two: false,
        partial_offset: 0,
        logits: LogitsView::packed(m),
        targets_offset: 0,
        accumulate: false,
    };
    let partials = e.tensor("partials", &[bce.partials()]).unwrap();
    let bce_io = BceIo {
        logits: &tz,
        targets: &ty,
        teacher: None,
        grad: &dz,
        partials: &partials,
    };
    let mut steps = vec![bce.build(e, bce_io).unwrap()];
    steps.extend(
        WeightGrad {
            c_offset: pw2,
            ..WeightGrad::new(m, 1, hidden)
        }
        .build(e, &dz, &th, &page)
        .unwrap(),
    );
    steps.extend(
        BiasGrad {
            c_offset: pb2,
            ..BiasGrad::new(m, 1)
        }
        .build(e, &dz, &page)
        .unwrap(),
    );
    steps.push(
        Matmul::new(m, hidden, 1)
            .b_layout(BLayout::RowMajor)
            .build(e, MatmulIo::new(&dz, &tw2, &dh))
            .unwrap(),
    );
    steps.push(ReluBackward { len: m * hidden }.build(e, &th, &dh).unwrap());
    steps.extend(
        WeightGrad {
            c_offset: pw1,
            ..WeightGrad::new(m, hidden, d)
        }
        .build(e, &dh, &tx, &page)
        .unwrap(),
    );
    steps.extend(
        BiasGrad {
            c_offset: pb1,
            ..BiasGrad::new(m, hidden)
        }
        .build(e, &dh, &page)
        .unwrap(),
    );
    steps.push(
        Matmul::new(m, d, hidden)
            .b_layout(BLayout::RowMajor)
            .build(e, MatmulIo::new(&dh, &tw1, &dx))
            .unwrap(),
    );
    e.run(&steps.iter().collect::<Vec<_>>()).unwrap();
    let got = e.read_f32(&page).unwrap();
    assert_matches("head dX", &e.read_f32(&dx).unwrap(), &want[ox..ow1], 1e-6);
    assert_matches(
        "head dW1",
        &got[pw1..pw1 + hidden * d],
        &want[ow1..ob1],
        1e-6,
    );
    assert_matches("head db1", &got[pb1..pb1 + hidden], &want[ob1..ow2], 1e-6);
    assert_matches("head dW2", &got[pw2..pw2 + hidden], &want[ow2..ob2], 1e-6);
    assert_matches("head db2", &got[pb2..pb2 + 1], &want[ob2..], 1e-6);
}

/// A stride-2 convolution with a pad that drops taps (the shape of ResNet's stage openings):
/// its input and weight gradients against differences of the convolution itself.
#[test]
fn conv_gradients_are_the_forwards_derivatives() {
    use dsup_wgpu::kernels::conv2d::{to_channels_last, Conv2d, ConvDataGrad, ConvWeightGrad};
    use dsup_wgpu::kernels::matmul::Staging;
    let e = engine();
    let mut rng = Rng::new(55);
    let c = Conv2d {
        batch: 2,
        input: Size::new(6, 5),
        in_c: 4,
        out_c: 4,
        kernel: 3,
        stride: 2,
        pad: 1,
        relu: false,
        tiles: None,
        staging: Staging::Auto,
    };
    let (o, k) = (c.out_size(), c.kernel);
    let x = rng.vec(c.batch * c.input.pixels() * c.in_c, -1.0, 1.0);
    let w = rng.vec(c.out_c * c.in_c * k * k, -1.0, 1.0);
    let d_out = rng.vec(c.batch * o.pixels() * c.out_c, -1.0, 1.0);
    // L = sum(d_out * conv(x, w)), w in PyTorch's [co, ci, ky, kx].
    let loss = |x: &[f64], w: &[f64]| -> f64 {
        let mut total = 0.0;
        for b in 0..c.batch {
            for oy in 0..o.height {
                for ox in 0..o.width {
                    for co in 0..c.out_c {
                        let mut acc = 0.0;
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * 2 + ky) as isize - 1;
                                let ix = (ox * 2 + kx) as isize - 1;
                                if iy < 0 || ix < 0 || iy >= 5 || ix >= 6 {
                                    continue;
                                }
                                let at = ((b * 5 + iy as usize) * 6 + ix as usize) * c.in_c;
                                for ci in 0..c.in_c {
                                    acc += x[at + ci] * w[((co * c.in_c + ci) * k + ky) * k + kx];
                                }
                            }
                        }
                        let g = d_out[((b * o.height + oy) * o.width + ox) * c.out_c + co];
                        total += acc * g as f64;
                    }
                }
            }
        }
        total
    };
    let w64: Vec<f64> = w.iter().map(|&v| v as f64).collect();
    let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    let want_dx = central_differences(&x, |x| loss(x, &w64));
    let want_dw = central_differences(&w, |w| loss(&x64, w));
    let (packed, _) = to_channels_last(&w, c.out_c, c.in_c, k);
    let (tx, tw, td) = (
        upload("x", &x),
        upload("w", &packed),
        upload("d_out", &d_out),
    );
    let dx = e.tensor("dx", &[x.len()]).unwrap();
    let dw = e.tensor("dw", &[w.len()]).unwrap();
    let mut passes = vec![ConvDataGrad {
        conv: c,
        accumulate: false,
    }
    .build(e, &td, &tw, &dx)
    .unwrap()];
    passes.extend(
        ConvWeightGrad {
            conv: c,
            in_c: c.in_c,
            offset: 0,
            accumulate: false,
        }
        .build(e, &td, &tx, &dw)
        .unwrap(),
    );
    e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
    assert_matches("conv dx", &e.read_f32(&dx).unwrap(), &want_dx, 1e-5);
    assert_matches("conv dw", &e.read_f32(&dw).unwrap(), &want_dw, 1e-5);
}

/// Training-mode BatchNorm: dx through the batch mean and variance, dgamma and dbeta, against
/// differences of the normalisation.
#[test]
fn batch_norm_gradients_are_the_forwards_derivatives() {
    use dsup_wgpu::kernels::batch_norm::{
        BatchNormBackwardIo, BatchNormForwardIo, BatchNormGrads, BatchNormTrain,
    };
    let e = engine();
    let mut rng = Rng::new(56);
    let (rows, channels) = (9, 4);
    let bn = BatchNormTrain {
        beta_offset: channels,
        ..BatchNormTrain::new(rows, channels)
    };
    let x = rng.vec(rows * channels, -2.0, 2.0);
    let params = rng.vec(2 * channels, -1.5, 1.5);
    let d_out = rng.vec(rows * channels, -1.0, 1.0);
    // L = sum(d_out * bn(x; gamma, beta)), params = [gamma, beta].
    let loss = |x: &[f64], params: &[f64]| -> f64 {
        let mut total = 0.0;
        for ch in 0..channels {
            let col: Vec<f64> = (0..rows).map(|r| x[r * channels + ch]).collect();
            let mean = col.iter().sum::<f64>() / rows as f64;
            let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / rows as f64;
            for (r, v) in col.iter().enumerate() {
                let y = (v - mean) / (var + 1e-5).sqrt() * params[ch] + params[channels + ch];
                total += y * d_out[r * channels + ch] as f64;
            }
        }
        total
    };
    let p64: Vec<f64> = params.iter().map(|&v| v as f64).collect();
    let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    let want_dx = central_differences(&x, |x| loss(x, &p64));
    let want_dp = central_differences(&params, |p| loss(&x64, p));
    let (tx, tp, td) = (
        upload("x", &x),
        upload("params", &params),
        upload("d_out", &d_out),
    );
    let running = upload("running", &[1.0; 8]);
    let stats = e.tensor("stats", &[bn.stats_len()]).unwrap();
    let partials = e.tensor("partials", &[bn.partials_len()]).unwrap();
    let (y, dx) = (
        e.tensor("y", &[x.len()]).unwrap(),
        e.tensor("dx", &[x.len()]).unwrap(),
    );
    let dp = e.tensor("dparams", &[params.len()]).unwrap();
    let mut passes = bn
        .build_forward(
            e,
            BatchNormForwardIo {
                x: &tx,
                residual: None,
                params: &tp,
                running: &running,
                stats: &stats,
                partials: &partials,
                y: &y,
            },
        )
        .unwrap();
    let grads = BatchNormGrads {
        gamma_offset: 0,
        beta_offset: channels,
        accumulate: false,
    };
    let io = BatchNormBackwardIo {
        x: &tx,
        dy: &td,
        params: &tp,
        stats: &stats,
        partials: &partials,
        grads: &dp,
        dx: &dx,
    };
    passes.extend(bn.build_backward(e, grads, io).unwrap());
    e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
    assert_matches("batch norm dx", &e.read_f32(&dx).unwrap(), &want_dx, 1e-5);
    assert_matches(
        "batch norm dgamma, dbeta",
        &e.read_f32(&dp).unwrap(),
        &want_dp,
        1e-5,
    );
}
