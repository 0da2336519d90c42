use dsup_wgpu::kernels::pool::{Pool, PoolIo, PoolOp};
use dsup_wgpu::Size;

use crate::common::{assert_close, engine, Rng};

fn run(op: PoolOp, batch: usize, h: usize, w: usize, c: usize, x: &[f32]) -> Vec<f32> {
    let e = engine();
    let pool = Pool {
        op,
        batch,
        input: Size::new(w, h),
        channels: c,
    };
    let out = pool.out_size();
    let tx = e.upload_f32("x", x, &[x.len()]).unwrap();
    let to = e.tensor("o", &[batch, out.height, out.width, c]).unwrap();
    let io = PoolIo {
        input: &tx,
        output: &to,
    };
    e.run(&[&pool.build(e, io).unwrap()]).unwrap();
    e.read_f32(&to).unwrap()
}

#[test]
fn max_pool_3x3_s2_p1() {
    for (seed, &(b, h, w, c)) in [(1, 13, 17, 8), (2, 2, 3, 4), (1, 1, 1, 4), (1, 64, 31, 12)]
        .iter()
        .enumerate()
    {
        let mut rng = Rng::new(seed as u64);
        let x = rng.vec(b * h * w * c, -5.0, 5.0);
        let pool = PoolOp::Max {
            kernel: 3,
            stride: 2,
            pad: 1,
        };
        let got = run(pool, b, h, w, c, &x);
        let out = pool.out_size(Size::new(w, h));
        let (oh, ow) = (out.height, out.width);
        let mut want = vec![f32::NEG_INFINITY; b * oh * ow * c];
        for bi in 0..b {
            for oy in 0..oh {
                for ox in 0..ow {
                    for ch in 0..c {
                        let o = &mut want[((bi * oh + oy) * ow + ox) * c + ch];
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) =
                                    ((oy * 2 + ky) as isize - 1, (ox * 2 + kx) as isize - 1);
                                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                    *o = o.max(
                                        x[((bi * h + iy as usize) * w + ix as usize) * c + ch],
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
        assert_close("max pool", &got, &want, 0.0, 0.0);
    }
}

#[test]
fn adaptive_average_bins() {
    for (seed, &(h, w, oh, ow)) in [
        (4, 16, 16, 64),
        (32, 128, 16, 64),
        (5, 7, 3, 2),
        (16, 64, 16, 64),
    ]
    .iter()
    .enumerate()
    {
        let mut rng = Rng::new(10 + seed as u64);
        let c = 8;
        let x = rng.vec(h * w * c, -2.0, 2.0);
        let got = run(
            PoolOp::AdaptiveAvg {
                out: Size::new(ow, oh),
            },
            1,
            h,
            w,
            c,
            &x,
        );
        let mut want = vec![0.0f32; oh * ow * c];
        for oy in 0..oh {
            let (y0, y1) = (oy * h / oh, ((oy + 1) * h).div_ceil(oh));
            for ox in 0..ow {
                let (x0, x1) = (ox * w / ow, ((ox + 1) * w).div_ceil(ow));
                for ch in 0..c {
                    let mut s = 0.0f64;
                    for y in y0..y1 {
                        for xx in x0..x1 {
                            s += f64::from(x[(y * w + xx) * c + ch]);
                        }
                    }
                    want[(oy * ow + ox) * c + ch] = (s / ((y1 - y0) * (x1 - x0)) as f64) as f32;
                }
            }
        }
        assert_close("adaptive avg", &got, &want, 1e-6, 1e-6);
    }
}
