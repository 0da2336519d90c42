//! A convolution's backward kernels against f64 CPU references on awkward shapes (the stem's
//! 7x7/s2 over three colours stored as four, 3x3 at strides 1 and 2, the 1x1/s2 shortcut, odd
//! sizes, a walk of more than one dispatch; the weight gradient on its direct kernel and as
//! GEMMs over im2col chunks), and the weight repack against the CPU's layout.

use dsup_wgpu::kernels::conv2d::{
    to_channels_last, Conv2d, ConvDataGrad, ConvIo, ConvRepack, ConvWeightGrad,
    ConvWeightGradScratch,
};
use dsup_wgpu::kernels::matmul::Staging;
use dsup_wgpu::Size;

use crate::common::{assert_close, engine, Rng};

/// `batch` images of `h` x `w`, `in_c` -> `out_c` channels, kernel `k`, stride `s`, pad `p`.
fn conv([batch, h, w]: [usize; 3], [in_c, out_c]: [usize; 2], [k, s, p]: [usize; 3]) -> Conv2d {
    Conv2d {
        batch,
        input: Size::new(w, h),
        in_c,
        out_c,
        kernel: k,
        stride: s,
        pad: p,
        relu: false,
        tiles: None,
        staging: Staging::Auto,
    }
}

/// The input tap of output pixel (oy, ox) at (ky, kx), if inside the image.
fn tap(c: &Conv2d, oy: usize, ox: usize, ky: usize, kx: usize) -> Option<(usize, usize)> {
    let iy = (oy * c.stride + ky) as isize - c.pad as isize;
    let ix = (ox * c.stride + kx) as isize - c.pad as isize;
    let inside = iy >= 0 && ix >= 0 && iy < c.input.height as isize && ix < c.input.width as isize;
    inside.then_some((iy as usize, ix as usize))
}

/// dx of a conv by scattering every output pixel's gradient through the taps, in f64; `w` in
/// PyTorch's `[co, ci, k, k]` with `ci` the weight's channels (`wc`), dx with `c.in_c`.
fn data_grad_reference(c: &Conv2d, wc: usize, dy: &[f32], w: &[f32]) -> Vec<f64> {
    let o = c.out_size();
    let k = c.kernel;
    let mut dx = vec![0.0f64; c.batch * c.input.pixels() * c.in_c];
    for b in 0..c.batch {
        for oy in 0..o.height {
            for ox in 0..o.width {
                for co in 0..c.out_c {
                    let g = dy[((b * o.height + oy) * o.width + ox) * c.out_c + co] as f64;
                    for ky in 0..k {
                        for kx in 0..k {
                            let Some((iy, ix)) = tap(c, oy, ox, ky, kx) else {
                                continue;
                            };
                            for ci in 0..wc {
                                let wv = w[((co * wc + ci) * k + ky) * k + kx] as f64;
                                dx[((b * c.input.height + iy) * c.input.width + ix) * c.in_c
                                    + ci] += g * wv;
                            }
                        }
                    }
                }
            }
        }
    }
    dx
}

/// dw in PyTorch's order, in f64.
fn weight_grad_reference(c: &Conv2d, wc: usize, dy: &[f32], x: &[f32]) -> Vec<f64> {
    let o = c.out_size();
    let k = c.kernel;
    let mut dw = vec![0.0f64; c.out_c * wc * k * k];
    for b in 0..c.batch {
        for oy in 0..o.height {
            for ox in 0..o.width {
                for ky in 0..k {
                    for kx in 0..k {
                        let Some((iy, ix)) = tap(c, oy, ox, ky, kx) else {
                            continue;
                        };
                        let xrow = ((b * c.input.height + iy) * c.input.width + ix) * c.in_c;
                        for co in 0..c.out_c {
                            let g = dy[((b * o.height + oy) * o.width + ox) * c.out_c + co] as f64;
                            for ci in 0..wc {
                                dw[((co * wc + ci) * k + ky) * k + kx] += g * x[xrow + ci] as f64;
                            }
                        }
                    }
                }
            }
        }
    }
    dw
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// (conv, the weight's input channels): the stem, 3x3 at strides 1 and 2, the 1x1/s2 shortcut,
/// a 1x1/s1 and a 5x5 with a pad that drops taps on one side only.
fn shapes() -> Vec<(Conv2d, usize)> {
    vec![
        (conv([2, 13, 10], [4, 8], [7, 2, 3]), 3),
        (conv([2, 7, 9], [12, 20], [3, 1, 1]), 12),
        (conv([1, 9, 8], [8, 16], [3, 2, 1]), 8),
        (conv([3, 7, 5], [8, 12], [1, 2, 0]), 8),
        (conv([1, 6, 11], [4, 4], [1, 1, 0]), 4),
        (conv([1, 8, 7], [4, 8], [5, 2, 1]), 4),
    ]
}

#[test]
fn repacked_weights_are_the_cpu_layout_and_its_flip() {
    let e = engine();
    let mut rng = Rng::new(61);
    for (out_c, in_c, k) in [(8, 3, 7), (20, 12, 3), (6, 5, 1), (4, 4, 5)] {
        let offset = 64;
        let w = rng.vec(out_c * in_c * k * k, -1.0, 1.0);
        let mut page = rng.vec(offset, -1.0, 1.0);
        page.extend_from_slice(&w);
        let tpage = e.upload_f32("page", &page, &[page.len()]).unwrap();
        for flip in [false, true] {
            let r = ConvRepack {
                out_c,
                in_c,
                kernel: k,
                offset,
                flip,
            };
            let out = e.tensor("packed", &[r.len()]).unwrap();
            e.run(&[&r.build(e, &tpage, &out).unwrap()]).unwrap();
            let got = e.read_f32(&out).unwrap();
            let want = if flip {
                // The flipped weight is that of a conv from out_c channels to in_c ones with the
                // taps mirrored: [ci, co, k-1-ky, k-1-kx] in PyTorch's order, packed.
                let mut t = vec![0.0f32; w.len()];
                for co in 0..out_c {
                    for ci in 0..in_c {
                        for ky in 0..k {
                            for kx in 0..k {
                                t[((ci * out_c + co) * k + (k - 1 - ky)) * k + (k - 1 - kx)] =
                                    w[((co * in_c + ci) * k + ky) * k + kx];
                            }
                        }
                    }
                }
                to_channels_last(&t, in_c, out_c, k).0
            } else {
                to_channels_last(&w, out_c, in_c, k).0
            };
            assert_eq!(got, want, "repack {out_c}x{in_c}x{k} flip {flip}");
        }
    }
    let small = e.tensor("small", &[10]).unwrap();
    let err = ConvRepack {
        out_c: 4,
        in_c: 4,
        kernel: 3,
        offset: 0,
        flip: false,
    }
    .build(e, &small, &small)
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("conv weight in its page"), "{err}");
}

#[test]
fn input_gradients_match_the_scattered_reference_at_every_stride() {
    let e = engine();
    let mut rng = Rng::new(62);
    for (c, wc) in shapes() {
        let out_len: usize = c.output_shape().iter().product();
        let dy = rng.vec(out_len, -1.0, 1.0);
        let w = rng.vec(c.out_c * wc * c.kernel * c.kernel, -0.5, 0.5);
        let (packed, _) = to_channels_last(&w, c.out_c, wc, c.kernel);
        assert_eq!(packed.len(), c.weight_len());
        let want = data_grad_reference(&c, wc, &dy, &w);
        let tdy = e.upload_f32("dy", &dy, &[out_len]).unwrap();
        let tw = e.upload_f32("w", &packed, &[packed.len()]).unwrap();
        let prior = rng.vec(want.len(), -1.0, 1.0);
        let tdx = e.upload_f32("dx", &prior, &[want.len()]).unwrap();
        let taps = (c.kernel * c.kernel * c.out_c) as f32;
        for accumulate in [false, true] {
            let d = ConvDataGrad {
                conv: c,
                accumulate,
            }
            .build(e, &tdy, &tw, &tdx)
            .unwrap();
            e.run(&[&d]).unwrap();
            let got = e.read_f32(&tdx).unwrap();
            // Replacing first, then adding the same gradient again: twice the reference.
            let times = if accumulate { 2.0 } else { 1.0 };
            let want: Vec<f32> = want.iter().map(|&v| (times * v) as f32).collect();
            assert_close(
                &format!("dx {c:?} accumulate {accumulate}"),
                &got,
                &want,
                2e-6 * taps.sqrt(),
                1e-5,
            );
        }
        // Through the GEMM path (the strided gradients' in training): dY times each tap of the
        // mirrored weight, then the gather, a chunk of one or two images at a time.
        let mirrored = ConvRepack {
            out_c: c.out_c,
            in_c: wc,
            kernel: c.kernel,
            offset: 0,
            flip: true,
        };
        let tpt = e.upload_f32("w pt", &w, &[w.len()]).unwrap();
        let tflip = e.tensor("flipped", &[mirrored.len()]).unwrap();
        e.run(&[&mirrored.build(e, &tpt, &tflip).unwrap()]).unwrap();
        for images in (1..=c.batch.min(2)).rev() {
            for accumulate in [false, true] {
                let d = ConvDataGrad {
                    conv: c,
                    accumulate,
                };
                let cols = e.tensor("cols", &[d.scratch_floats()]).unwrap();
                let prior = rng.vec(want.len(), -1.0, 1.0);
                let tdx = e.upload_f32("dx", &prior, &[want.len()]).unwrap();
                let work = d
                    .build_as_gemm_chunked(e, images, &cols, &tdy, &tflip, &tdx)
                    .unwrap();
                e.run(&work.iter().collect::<Vec<_>>()).unwrap();
                let want: Vec<f32> = want
                    .iter()
                    .zip(&prior)
                    .map(|(&v, &p)| (v + if accumulate { p as f64 } else { 0.0 }) as f32)
                    .collect();
                assert_close(
                    &format!("dx through the GEMM {c:?}, {images} images a chunk, accumulate {accumulate}"),
                    &e.read_f32(&tdx).unwrap(),
                    &want,
                    2e-6 * taps.sqrt(),
                    1e-5,
                );
            }
        }
        // Stride 1 also runs as the forward conv of the flipped weight (pad k - 1 - pad).
        if c.stride == 1 {
            let r = ConvRepack {
                out_c: c.out_c,
                in_c: wc,
                kernel: c.kernel,
                offset: 0,
                flip: true,
            };
            let tpt = e.upload_f32("w pt", &w, &[w.len()]).unwrap();
            let flipped = e.tensor("flipped", &[r.len()]).unwrap();
            let transposed = Conv2d {
                input: c.out_size(),
                in_c: c.out_c,
                out_c: c.in_c,
                pad: c.kernel - 1 - c.pad,
                ..c
            };
            let zero = e.upload_f32("zero", &vec![0.0; c.in_c], &[c.in_c]).unwrap();
            let out = e.tensor("dx fwd", &transposed.output_shape()).unwrap();
            let repack = r.build(e, &tpt, &flipped).unwrap();
            let fwd = transposed
                .build(
                    e,
                    ConvIo {
                        input: &tdy,
                        weight: &flipped,
                        bias: &zero,
                        residual: None,
                        output: &out,
                    },
                )
                .unwrap();
            e.run(&[&repack, &fwd]).unwrap();
            assert_close(
                &format!("dx as a forward conv {c:?}"),
                &e.read_f32(&out).unwrap(),
                &to_f32(&data_grad_reference(&c, wc, &dy, &w)),
                2e-6 * taps.sqrt(),
                1e-5,
            );
        }
    }
    let t = e.tensor("t", &[4096]).unwrap();
    let odd = conv([1, 4, 4], [4, 6], [3, 1, 1]);
    assert!(
        ConvDataGrad {
            conv: odd,
            accumulate: false
        }
        .build(e, &t, &t, &t)
        .is_err(),
        "output channels not a multiple of 4"
    );
}

#[test]
fn weight_gradients_match_the_reference_in_pytorch_order() {
    let e = engine();
    let mut rng = Rng::new(63);
    // The last but one walks 34 000 output pixels: two dispatches, the second adding to the
    // first. The last is two chunks of the GEMM path (7280 pixels of a 576-wide im2col, then
    // 400, whose last rows are padding).
    let mut cases = shapes();
    cases.push((conv([1, 200, 170], [4, 4], [1, 1, 0]), 4));
    cases.push((conv([2, 64, 60], [64, 64], [3, 1, 1]), 64));
    // Shapes large enough for the GEMM path: the stem over three colours stored as four,
    // 3x3/s2 and the 1x1/s2 shortcut at odd sizes.
    cases.push((conv([2, 64, 50], [4, 16], [7, 2, 3]), 3));
    cases.push((conv([1, 45, 37], [16, 24], [3, 2, 1]), 16));
    cases.push((conv([3, 41, 30], [32, 48], [1, 2, 0]), 32));
    let mut gemm_cases = 0;
    for (c, wc) in cases {
        let out_len: usize = c.output_shape().iter().product();
        let dy = rng.vec(out_len, -1.0, 1.0);
        let mut x = rng.vec(c.batch * c.input.pixels() * c.in_c, -1.0, 1.0);
        // The stem's fourth, padding channel holds garbage here: it must not reach dw.
        let want = weight_grad_reference(&c, wc, &dy, &x);
        if wc < c.in_c {
            for (i, v) in x.iter_mut().enumerate() {
                if i % c.in_c >= wc {
                    *v = 1e3;
                }
            }
        }
        let offset = 128;
        let prior = rng.vec(offset + want.len() + 5, -1.0, 1.0);
        let tdy = e.upload_f32("dy", &dy, &[out_len]).unwrap();
        let tx = e.upload_f32("x", &x, &[x.len()]).unwrap();
        let tg = e.upload_f32("grads", &prior, &[prior.len()]).unwrap();
        let pixels = c.batch * c.out_size().pixels();
        // The direct kernel, then the GEMM path where it takes the shape.
        for (gemm, accumulate) in [(false, false), (false, true), (true, false), (true, true)] {
            let g = ConvWeightGrad {
                conv: c,
                in_c: wc,
                offset,
                accumulate,
            };
            if gemm && !g.gemm_suits() {
                continue;
            }
            if !accumulate {
                e.write(&tg, 0, bytemuck::cast_slice(&prior)).unwrap();
            }
            let passes = if gemm {
                gemm_cases += 1;
                let (cols, transposed, product) = g.scratch_floats();
                let scratch = |name, n| e.tensor(name, &[n]).unwrap();
                let (cols, transposed, product) = (
                    scratch("cols", cols),
                    scratch("transposed", transposed),
                    scratch("product", product),
                );
                let scratch = ConvWeightGradScratch {
                    cols: &cols,
                    transposed: &transposed,
                    product: &product,
                };
                g.build_as_gemm(e, scratch, &tdy, &tx, &tg).unwrap()
            } else {
                g.build(e, &tdy, &tx, &tg).unwrap()
            };
            e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
            let got = e.read_f32(&tg).unwrap();
            let times = if accumulate { 2.0 } else { 1.0 };
            let mut expect = prior.clone();
            for (i, &v) in want.iter().enumerate() {
                expect[offset + i] = (times * v) as f32;
            }
            assert_close(
                &format!("dw {c:?} accumulate {accumulate} gemm {gemm}"),
                &got,
                &expect,
                // A sum over many pixels in f32 drifts with their count beyond the
                // random walk's square root (7680 pixels: 3.0e-4 seen on the direct kernel).
                (2e-6 * (pixels as f32).sqrt()).max(6e-8 * pixels as f32),
                1e-5,
            );
        }
    }
    assert!(gemm_cases >= 8, "{gemm_cases} runs took the GEMM path");
    let t = e.tensor("t", &[4096]).unwrap();
    let err = ConvWeightGrad {
        conv: conv([1, 4, 4], [4, 4], [3, 1, 1]),
        in_c: 5,
        offset: 0,
        accumulate: false,
    }
    .build(e, &t, &t, &t)
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("weight channels"), "{err}");
}
