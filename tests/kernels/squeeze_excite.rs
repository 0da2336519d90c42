use dsup_wgpu::kernels::squeeze_excite::{ChannelMeanIo, ExciteIo, SqueezeExcite};

use crate::common::{assert_close, engine, every_engine, Rng};

/// The global average pool against an f64 sum, on pixel counts below, at and far above the
/// workgroup width (the V2-99 stage-2 map at 2048x512 is 512x128 pixels).
#[test]
fn channel_means() {
    for e in every_engine() {
        for (seed, &(batch, pixels, channels)) in [
            (1, 1, 4),
            (2, 63, 8),
            (1, 64, 12),
            (3, 65, 4),
            (1, 90 * 26, 16),
            (1, 512 * 128, 8),
        ]
        .iter()
        .enumerate()
        {
            let mut rng = Rng::new(500 + seed as u64);
            // An offset mean, as after a ReLU.
            let x: Vec<f32> = rng
                .vec(batch * pixels * channels, -1.0, 3.0)
                .iter()
                .map(|v| v.max(0.0))
                .collect();
            let tx = e.upload_f32("x", &x, &[x.len()]).unwrap();
            let tm = e.tensor("mean", &[batch, channels]).unwrap();
            let se = SqueezeExcite {
                batch,
                pixels,
                channels,
            };
            let d = se
                .mean(
                    e,
                    ChannelMeanIo {
                        input: &tx,
                        mean: &tm,
                    },
                )
                .unwrap();
            e.run(&[&d]).unwrap();
            let want: Vec<f32> = (0..batch * channels)
                .map(|bc| {
                    let (b, c) = (bc / channels, bc % channels);
                    let s: f64 = (0..pixels)
                        .map(|p| f64::from(x[(b * pixels + p) * channels + c]))
                        .sum();
                    (s / pixels as f64) as f32
                })
                .collect();
            assert_close(
                &format!(
                    "mean of {batch}x{pixels}x{channels} ({:?})",
                    e.tuning().class
                ),
                &e.read_f32(&tm).unwrap(),
                &want,
                1e-6,
                1e-5,
            );
        }
    }
}

/// `y * relu6(s + 3) / 6 (+ residual)`, with gate inputs on both sides of the clamp.
#[test]
fn hard_sigmoid_gating_with_and_without_residual() {
    for e in every_engine() {
        for (seed, &(batch, pixels, channels, residual)) in
            [(1, 5, 4, false), (2, 33, 12, true), (3, 7, 40, true)]
                .iter()
                .enumerate()
        {
            let mut rng = Rng::new(600 + seed as u64);
            let len = batch * pixels * channels;
            let y = rng.vec(len, -2.0, 2.0);
            let s = rng.vec(batch * channels, -5.0, 5.0);
            let r = rng.vec(len, -1.0, 1.0);
            let t = |name: &str, v: &[f32]| e.upload_f32(name, v, &[v.len()]).unwrap();
            let (ty, ts, tr) = (t("y", &y), t("s", &s), t("r", &r));
            let to = e.tensor("out", &[len]).unwrap();
            let se = SqueezeExcite {
                batch,
                pixels,
                channels,
            };
            let io = ExciteIo {
                input: &ty,
                scale: &ts,
                residual: residual.then_some(&tr),
                output: &to,
            };
            e.run(&[&se.excite(e, io).unwrap()]).unwrap();
            let want: Vec<f32> = (0..len)
                .map(|i| {
                    let (b, c) = (i / (pixels * channels), i % channels);
                    let gate = (s[b * channels + c] + 3.0).clamp(0.0, 6.0) / 6.0;
                    y[i] * gate + if residual { r[i] } else { 0.0 }
                })
                .collect();
            assert_close("excite", &e.read_f32(&to).unwrap(), &want, 0.0, 0.0);
        }
    }
    let e = engine();
    let t = e.tensor("t", &[16]).unwrap();
    let odd = SqueezeExcite {
        batch: 1,
        pixels: 4,
        channels: 6,
    };
    assert!(odd
        .mean(
            e,
            ChannelMeanIo {
                input: &t,
                mean: &t
            }
        )
        .is_err());
}
