use dsup_wgpu::kernels::conv2d::{fold_batch_norm, to_channels_last, Conv2d, ConvIo};
use dsup_wgpu::kernels::matmul::{Staging, Tiles};
use dsup_wgpu::{Engine, Size};

use crate::common::{assert_close, engine, on_both_mirror_reads, Rng};

/// Direct NHWC convolution in f64, weight in PyTorch's `[co, ci, ky, kx]`.
pub fn reference(c: &Conv2d, x: &[f32], w: &[f32], bias: &[f32], res: Option<&[f32]>) -> Vec<f32> {
    let (oh, ow) = (c.out_size().height, c.out_size().width);
    let (in_h, in_w) = (c.input.height, c.input.width);
    let mut out = vec![0.0f32; c.batch * oh * ow * c.out_c];
    for b in 0..c.batch {
        for oy in 0..oh {
            for ox in 0..ow {
                for co in 0..c.out_c {
                    let mut acc = f64::from(bias[co]);
                    for ky in 0..c.kernel {
                        for kx in 0..c.kernel {
                            let iy = (oy * c.stride + ky) as isize - c.pad as isize;
                            let ix = (ox * c.stride + kx) as isize - c.pad as isize;
                            if iy < 0 || ix < 0 || iy >= in_h as isize || ix >= in_w as isize {
                                continue;
                            }
                            for ci in 0..c.in_c {
                                let xv = x
                                    [((b * in_h + iy as usize) * in_w + ix as usize) * c.in_c + ci];
                                let wv = w[((co * c.in_c + ci) * c.kernel + ky) * c.kernel + kx];
                                acc += f64::from(xv) * f64::from(wv);
                            }
                        }
                    }
                    let at = ((b * oh + oy) * ow + ox) * c.out_c + co;
                    let mut v = acc as f32 + res.map_or(0.0, |r| r[at]);
                    if c.relu {
                        v = v.max(0.0);
                    }
                    out[at] = v;
                }
            }
        }
    }
    out
}

/// Checks one conv against the f64 reference; returns the kernel variant that ran.
fn check(c: Conv2d, with_residual: bool, seed: u64) -> String {
    check_on(engine(), c, with_residual, seed).0
}

/// [`check`] on `e`: the variant and what it computed.
fn check_on(e: &Engine, c: Conv2d, with_residual: bool, seed: u64) -> (String, Vec<f32>) {
    let mut rng = Rng::new(seed);
    let x = rng.vec(c.batch * c.input.pixels() * c.in_c, -1.0, 1.0);
    let w = rng.vec(c.out_c * c.in_c * c.kernel * c.kernel, -0.5, 0.5);
    let (w_gemm, _) = to_channels_last(&w, c.out_c, c.in_c, c.kernel);
    assert_eq!(w_gemm.len(), c.weight_len());
    let bias = rng.vec(c.out_c, -1.0, 1.0);
    let out_len: usize = c.output_shape().iter().product();
    let res = rng.vec(out_len, -1.0, 1.0);
    let tx = e.upload_f32("x", &x, &[x.len()]).unwrap();
    let tw = e.upload_f32("w", &w_gemm, &[w_gemm.len()]).unwrap();
    let tb = e.upload_f32("b", &bias, &[bias.len()]).unwrap();
    let tr = e.upload_f32("r", &res, &[out_len]).unwrap();
    let to = e.tensor("o", &c.output_shape()).unwrap();
    let io = ConvIo {
        input: &tx,
        weight: &tw,
        bias: &tb,
        residual: with_residual.then_some(&tr),
        output: &to,
    };
    let d = c.build(e, io).unwrap();
    e.run(&[&d]).unwrap();
    let got = e.read_f32(&to).unwrap();
    let want = reference(&c, &x, &w, &bias, with_residual.then_some(&res[..]));
    let taps = (c.kernel * c.kernel * c.in_c) as f32;
    assert_close(&format!("{c:?}"), &got, &want, 2e-6 * taps.sqrt(), 1e-5);
    (d.variant().to_string(), got)
}

/// Batch 1, no ReLU: `Conv2d { batch, relu, ..conv(..) }` for others.
fn conv(h: usize, w: usize, cin: usize, cout: usize, k: usize, s: usize, p: usize) -> Conv2d {
    Conv2d {
        batch: 1,
        input: Size::new(w, h),
        in_c: cin,
        out_c: cout,
        kernel: k,
        stride: s,
        pad: p,
        relu: false,
        tiles: None,
        staging: Default::default(),
    }
}

fn relu(c: Conv2d) -> Conv2d {
    Conv2d { relu: true, ..c }
}

#[test]
fn resnet_shapes() {
    // 7x7/s2/p3 stem on an RGB input padded to 4 channels.
    check(relu(conv(37, 53, 4, 16, 7, 2, 3)), false, 1);
    // 3x3/s1 with the residual of a BasicBlock.
    let block = relu(conv(17, 23, 8, 12, 3, 1, 1));
    check(Conv2d { batch: 2, ..block }, true, 2);
    // 3x3/s2 first conv of a stage.
    check(relu(conv(15, 16, 16, 8, 3, 2, 1)), false, 3);
    // 1x1/s2 downsample, no ReLU.
    check(
        Conv2d {
            batch: 2,
            ..conv(9, 13, 8, 20, 1, 2, 0)
        },
        false,
        4,
    );
    // Degenerate: a single pixel and a single output channel.
    check(relu(conv(1, 1, 4, 1, 3, 1, 1)), true, 5);
    check(conv(3, 5, 4, 7, 3, 1, 0), true, 6);
}

/// The V2-99's and the ViT's convs, with the tiles their full-size graphs pick on a software
/// adapter (`Conv2d::default_tiles`): 32x8 for the stride-1 3x3s and the 16x16 / stride-16
/// patch embedding, 16x16 for the wide stride-2 stem conv.
#[test]
fn v299_and_vit_shapes() {
    let tiles = |tm, tn| Tiles {
        tm,
        tn,
        wg_x: 8,
        wg_y: 4,
    };
    // The ViT's patch embedding over RGB padded to 4 channels: 2x3 patches, no ReLU.
    check(
        conv(32, 48, 4, 20, 16, 16, 0).with_tiles(tiles(32, 8)),
        false,
        20,
    );
    check(conv(16, 16, 4, 8, 16, 16, 0), false, 21);
    // An OSA layer (3x3 / stride 1, direct) on an odd map, and the stem's stride-2 conv.
    check(
        relu(conv(13, 45, 16, 20, 3, 1, 1)).with_tiles(tiles(32, 8)),
        false,
        22,
    );
    check(
        relu(conv(26, 90, 16, 128, 3, 2, 1)).with_tiles(tiles(16, 16)),
        false,
        23,
    );
}

/// The kernel that fetches input pixels once per subgroup (llvmpipe's; lavapipe has SUBGROUP
/// with 8 lanes) at the tiles its policy gives and a workgroup of two subgroups: every conv
/// kind of the three backbones, batches, residuals, pixel counts that leave idle lanes and
/// channel counts that leave idle columns.
#[test]
fn subgroup_shared_pixels_equal_the_reference() {
    let lanes = engine().tuning().subgroup_operands;
    assert!(lanes > 0, "{}", engine().adapter_description());
    let tiles = |tm, tn, wg_x| Tiles {
        tm,
        tn,
        wg_x,
        wg_y: 1,
    };
    let mut seed = 40;
    for t in [
        tiles(4 * lanes, 8, lanes),
        tiles(2 * lanes, 8, lanes),
        tiles(lanes, 8, 2 * lanes),
        tiles(2 * lanes, 16, lanes),
    ] {
        for (c, residual) in [
            (
                Conv2d {
                    batch: 2,
                    ..relu(conv(17, 23, 8, 12, 3, 1, 1))
                },
                true,
            ),
            (relu(conv(15, 16, 16, 8, 3, 2, 1)), false),
            (
                Conv2d {
                    batch: 2,
                    ..conv(9, 13, 8, 20, 1, 2, 0)
                },
                false,
            ),
            (relu(conv(37, 53, 4, 16, 7, 2, 3)), false),
            (conv(32, 48, 4, 20, 16, 16, 0), false),
            (relu(conv(1, 1, 4, 1, 3, 1, 1)), true),
        ] {
            let variant = on_both_mirror_reads(|e| check_on(e, c.with_tiles(t), residual, seed)).0;
            assert!(variant.starts_with("conv2d_sg::"), "{variant}");
            seed += 1;
        }
    }
}

#[test]
fn tile_variants() {
    for (i, t) in [
        Tiles {
            tm: 1,
            tn: 4,
            wg_x: 8,
            wg_y: 8,
        },
        Tiles {
            tm: 16,
            tn: 8,
            wg_x: 8,
            wg_y: 4,
        },
        Tiles {
            tm: 4,
            tn: 4,
            wg_x: 16,
            wg_y: 8,
        },
        Tiles {
            tm: 8,
            tn: 8,
            wg_x: 8,
            wg_y: 4,
        },
    ]
    .into_iter()
    .enumerate()
    {
        check(
            relu(conv(11, 19, 12, 13, 3, 1, 1)).with_tiles(t),
            true,
            10 + i as u64,
        );
    }
}

/// The GPU class's implicit GEMM through workgroup memory, at the GPU policy's tiles and an
/// awkward one, every staging depth (more channels than one step and fewer), the ResNet's and
/// the stems' shapes with residuals, batches, ragged pixel and channel counts.
#[test]
fn staged_tiles_equal_the_reference() {
    let gpu = |tm, tn| Tiles {
        tm,
        tn,
        wg_x: 16,
        wg_y: 16,
    };
    let awkward = Tiles {
        tm: 3,
        tn: 8,
        wg_x: 4,
        wg_y: 2,
    };
    let mut seed = 60;
    for t in [gpu(4, 4), gpu(8, 8), awkward] {
        for bk4 in [1, 2, 4] {
            let staged = Staging::Workgroup { bk4, f16: false };
            for (c, residual) in [
                (relu(conv(17, 23, 8, 12, 3, 1, 1)), true),
                (
                    Conv2d {
                        batch: 2,
                        ..relu(conv(15, 16, 20, 36, 3, 2, 1))
                    },
                    false,
                ),
                (conv(9, 13, 8, 20, 1, 2, 0), true),
                (relu(conv(37, 53, 4, 16, 7, 2, 3)), false),
            ] {
                check(c.with_tiles(t).with_staging(staged), residual, seed);
                seed += 1;
            }
        }
    }
}

#[test]
fn staged_conv_on_texture_only_input_is_an_error() {
    let e = engine();
    let c = conv(4, 4, 4, 4, 3, 1, 1).with_staging(Staging::Workgroup { bk4: 1, f16: false });
    let w = e
        .upload_weights("w", &[0.5; 256], &[256], dsup_wgpu::Precision::F32)
        .unwrap();
    let t = e.tensor("t", &[256]).unwrap();
    let io = ConvIo {
        input: &w,
        weight: &w,
        bias: &t,
        residual: None,
        output: &t,
    };
    let err = c.build(e, io).unwrap_err().to_string();
    assert!(err.contains("workgroup staging"), "{err}");
}

#[test]
fn batch_norm_folding_matches_conv_then_bn() {
    // PyTorch layout [co, ci, k, k] with ci = 3, folded and converted, against conv followed by
    // an explicit eval-mode BatchNorm.
    let mut rng = Rng::new(20);
    let (cout, cin, k) = (6, 3, 3);
    let w_pt = rng.vec(cout * cin * k * k, -0.5, 0.5);
    let gamma = rng.vec(cout, 0.5, 1.5);
    let beta = rng.vec(cout, -0.5, 0.5);
    let mean = rng.vec(cout, -0.5, 0.5);
    let var = rng.vec(cout, 0.2, 2.0);
    let (folded, bias) = fold_batch_norm(&w_pt, cout, &gamma, &beta, &mean, &var, 1e-5);
    let (w_cl, cin4) = to_channels_last(&folded, cout, cin, k);
    assert_eq!(cin4, 4);
    let c = conv(6, 7, 4, cout, k, 1, 1);
    let mut x = rng.vec(6 * 7 * 4, -1.0, 1.0);
    for px in x.chunks_mut(4) {
        px[3] = 0.0;
    }
    let e = engine();
    let tx = e.upload_f32("x", &x, &[x.len()]).unwrap();
    let tw = e.upload_f32("w", &w_cl, &[w_cl.len()]).unwrap();
    let tb = e.upload_f32("b", &bias, &[cout]).unwrap();
    let to = e.tensor("o", &c.output_shape()).unwrap();
    let io = ConvIo {
        input: &tx,
        weight: &tw,
        bias: &tb,
        residual: None,
        output: &to,
    };
    e.run(&[&c.build(e, io).unwrap()]).unwrap();
    let got = e.read_f32(&to).unwrap();
    let mut want = Vec::new();
    for y in 0..6isize {
        for xx in 0..7isize {
            for co in 0..cout {
                let mut acc = 0.0f64;
                for ci in 0..cin {
                    for ky in 0..3isize {
                        for kx in 0..3isize {
                            let (iy, ix) = (y + ky - 1, xx + kx - 1);
                            if iy < 0 || ix < 0 || iy >= 6 || ix >= 7 {
                                continue;
                            }
                            let xv = x[((iy * 7 + ix) * 4) as usize + ci];
                            let wv = w_pt[((co * cin + ci) * 3 + ky as usize) * 3 + kx as usize];
                            acc += f64::from(xv) * f64::from(wv);
                        }
                    }
                }
                let bn = (acc - f64::from(mean[co])) / (f64::from(var[co]) + 1e-5).sqrt()
                    * f64::from(gamma[co])
                    + f64::from(beta[co]);
                want.push(bn as f32);
            }
        }
    }
    assert_close("folded conv", &got, &want, 1e-5, 1e-5);
}

#[test]
fn channels_not_multiple_of_four_is_an_error() {
    let e = engine();
    let t = e.tensor("t", &[1024]).unwrap();
    let io = ConvIo {
        input: &t,
        weight: &t,
        bias: &t,
        residual: None,
        output: &t,
    };
    let err = conv(4, 4, 3, 4, 3, 1, 1).build(e, io).unwrap_err();
    assert!(err.to_string().contains("multiple of 4"), "{err}");
}
