//! Tile sweep for the texture kernels: JIT (first run minus steady) and steady GFLOP/s.
//!
//!     cargo run --release --example tile_sweep -- attention [TQxTKxWG,...] [NxHEADSxHEAD_DIM]
//!     cargo run --release --example tile_sweep -- attention_backward [ROWS,...] [NxHEADSxHEAD_DIM]
//!     cargo run --release --example tile_sweep -- matmul [MxNxK [TMxTN[xWG_XxWG_Y],...]]
//!     cargo run --release --example tile_sweep -- conv [HxWxCIxCOxKxS [TMxTN[xWG_XxWG_Y],...]]
//!     cargo run --release --example tile_sweep -- winograd [HxWxCIxCO [f2|f4]]
//!
//! Tiles with a workgroup of one row of whole subgroups and rows a multiple of the subgroup run
//! the subgroup-shared kernels where the engine's tuning has them (llvmpipe with SUBGROUP).
//!
//! GPU time from timestamp queries; run with MESA_SHADER_CACHE_DISABLE=true to see JIT cost.

use std::time::Instant;

use dsup_wgpu::gpu::{encode, Dispatch, Profiler};
use dsup_wgpu::kernels::attention::{
    Attention, AttentionBackward, AttentionBackwardIo, AttentionIo, AttentionTiles, View,
};
use dsup_wgpu::kernels::conv2d::{Conv2d, ConvIo};
use dsup_wgpu::kernels::matmul::{BLayout, Matmul, MatmulIo, Tiles};
use dsup_wgpu::kernels::winograd::{
    transform_weights, Winograd3x3, WinogradIo, WinogradScratch, WinogradTile,
};
use dsup_wgpu::Size;
use dsup_wgpu::{Engine, EngineOptions, GpuTensor};

fn filled(e: &Engine, n: usize) -> anyhow::Result<GpuTensor> {
    let v: Vec<f32> = (0..n)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    Ok(e.upload_f32("sweep", &v, &[n])?)
}

fn gpu_ms(e: &Engine, d: &Dispatch) -> anyhow::Result<f64> {
    let mut prof = Profiler::new(e, 1).ok_or_else(|| anyhow::anyhow!("no timestamps"))?;
    let mut enc = e.device().create_command_encoder(&Default::default());
    encode(e, &mut enc, [d], Some(&mut prof))?;
    e.queue().submit([enc.finish()]);
    Ok(prof.finish(e)?.iter().map(|t| t.nanos).sum::<f64>() / 1e6)
}

fn report(e: &Engine, name: &str, d: &Dispatch) -> anyhow::Result<()> {
    let t = Instant::now();
    e.run(&[d])?;
    let first = t.elapsed().as_secs_f64() * 1e3;
    let mut ms: Vec<f64> = (0..3)
        .map(|_| gpu_ms(e, d))
        .collect::<anyhow::Result<_>>()?;
    ms.sort_by(f64::total_cmp);
    println!(
        "{name:28} first {first:8.0} ms  steady {:8.1} ms  {:6.2} GFLOP/s",
        ms[1],
        d.flops() / ms[1] / 1e6
    );
    Ok(())
}

/// `TMxTN[xWG_XxWG_Y],...` from the third argument (workgroups of 8 x 4 unless given), else
/// `default`.
fn tile_list(default: &[(u32, u32)]) -> Vec<(u32, u32, u32, u32)> {
    match std::env::args().nth(3) {
        Some(list) => list
            .split(',')
            .filter_map(|t| {
                let v: Vec<u32> = t
                    .split('x')
                    .map(|x| x.parse().ok())
                    .collect::<Option<_>>()?;
                match v[..] {
                    [tm, tn] => Some((tm, tn, 8, 4)),
                    [tm, tn, wx, wy] => Some((tm, tn, wx, wy)),
                    _ => None,
                }
            })
            .collect(),
        None => default.iter().map(|&(m, n)| (m, n, 8, 4)).collect(),
    }
}

fn main() -> anyhow::Result<()> {
    let what = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "attention".into());
    let e = Engine::new(&EngineOptions::default())?;
    match what.as_str() {
        "attention" => {
            let shape: Vec<usize> = std::env::args()
                .nth(3)
                .map(|s| s.split('x').filter_map(|x| x.parse().ok()).collect())
                .unwrap_or_else(|| vec![2048, 8, 32]);
            let [n, heads, hd] = shape[..] else {
                anyhow::bail!("shape is NxHEADSxHEAD_DIM");
            };
            let qkv = filled(&e, n * 3 * heads * hd)?;
            let o = e.tensor("o", &[n * heads * hd])?;
            let d = heads * hd;
            let sets: Vec<(u32, u32, u32)> = match std::env::args().nth(2) {
                Some(list) => list
                    .split(',')
                    .map(|t| {
                        let v: Vec<u32> = t.split('x').filter_map(|x| x.parse().ok()).collect();
                        (v[0], v[1], v.get(2).copied().unwrap_or(64))
                    })
                    .collect(),
                None => vec![(4, 8, 64), (8, 8, 64), (16, 8, 64), (32, 4, 64)],
            };
            for (tq, tk, wg) in sets {
                let qkv_rows = View::rows(3 * d);
                let a = Attention::new(n, n, heads, hd)
                    .with_tiles(AttentionTiles { tq, tk, wg })
                    .views(qkv_rows, qkv_rows.at(d), qkv_rows.at(2 * d), View::rows(d));
                let io = AttentionIo {
                    q: &qkv,
                    k: &qkv,
                    v: &qkv,
                    o: &o,
                };
                let disp = a.build(&e, io)?;
                report(&e, &format!("attention tq{tq} tk{tk} wg{wg}"), &disp)?;
            }
        }
        "attention_backward" => {
            let shape: Vec<usize> = std::env::args()
                .nth(3)
                .map(|s| s.split('x').filter_map(|x| x.parse().ok()).collect())
                .unwrap_or_else(|| vec![2048, 8, 32]);
            let [n, heads, hd] = shape[..] else {
                anyhow::bail!("shape is NxHEADSxHEAD_DIM");
            };
            let d = heads * hd;
            // Self-attention as the decoders run it: Q, K and V packed in one buffer, their
            // gradients packed the same way.
            let qkv = filled(&e, n * 3 * d)?;
            let o = filled(&e, n * d)?;
            let d_o = filled(&e, n * d)?;
            let stats = e.tensor("stats", &[2 * heads * n])?;
            let d_qkv = e.tensor("dqkv", &[n * 3 * d])?;
            let rule = AttentionBackward::rows_per_invocation(&e, hd);
            let rows: Vec<usize> = match std::env::args().nth(2) {
                Some(list) => list.split(',').filter_map(|x| x.parse().ok()).collect(),
                None => vec![1, 2, 4],
            };
            let packed = View::rows(3 * d);
            let mut a = AttentionBackward::packed(n, n, heads, hd, 1);
            (a.q, a.k, a.v) = (packed, packed.at(d), packed.at(2 * d));
            (a.d_q, a.d_k, a.d_v) = (packed, packed.at(d), packed.at(2 * d));
            for r in rows {
                let io = AttentionBackwardIo {
                    q: &qkv,
                    k: &qkv,
                    v: &qkv,
                    o: &o,
                    d_o: &d_o,
                    stats: &stats,
                    d_q: &d_qkv,
                    d_k: &d_qkv,
                    d_v: &d_qkv,
                };
                let passes = a.build_owning(&e, io, r)?;
                let mark = if r == rule { " (rule)" } else { "" };
                for (pass, disp) in ["stats", "dq", "dkdv"].iter().zip(&passes) {
                    report(&e, &format!("backward {pass} rows {r}{mark}"), disp)?;
                }
            }
        }
        "matmul" => {
            let dims: Vec<usize> = std::env::args()
                .nth(2)
                .unwrap_or_else(|| "2048x9216x256".into())
                .split('x')
                .filter_map(|x| x.parse().ok())
                .collect();
            let (m, n, k) = (dims[0], dims[1], dims[2]);
            let a = filled(&e, m * k)?;
            let b = filled(&e, k * n)?;
            let c = e.tensor("c", &[m * n])?;
            let tiles = tile_list(&[(8, 8), (16, 8), (16, 16), (32, 8), (8, 16)]);
            for (tm, tn, wx, wy) in tiles {
                let mm = Matmul::new(m, n, k)
                    .b_layout(BLayout::RowMajor)
                    .with_tiles(Tiles {
                        tm,
                        tn,
                        wg_x: wx,
                        wg_y: wy,
                    });
                let disp = mm.build(&e, MatmulIo::new(&a, &b, &c))?;
                report(&e, &format!("matmul {tm}x{tn} wg{wx}x{wy}"), &disp)?;
            }
        }
        "winograd" => {
            // HxWxCIxCO of the input; default a layer-1 conv of the full-size R34. Each of the
            // three steps is timed on its own, with the scratch the ResNet gives it (the
            // products texture-only where the GEMMs read mirrors).
            let dims: Vec<usize> = std::env::args()
                .nth(2)
                .unwrap_or_else(|| "128x512x64x64".into())
                .split('x')
                .filter_map(|x| x.parse().ok())
                .collect();
            anyhow::ensure!(dims.len() == 4, "winograd shape is HxWxCIxCO");
            let tile = match std::env::args().nth(3).as_deref() {
                None | Some("f4") => WinogradTile::F4x4,
                Some("f2") => WinogradTile::F2x2,
                Some(other) => anyhow::bail!("winograd tile is f2 or f4, not {other}"),
            };
            let wg = Winograd3x3 {
                tile,
                batch: 1,
                size: Size::new(dims[1], dims[0]),
                in_c: dims[2],
                out_c: dims[3],
                relu: true,
                max_images_per_pass: None,
            };
            let x = filled(&e, dims[0] * dims[1] * dims[2])?;
            let raw: Vec<f32> = (0..dims[3] * dims[2] * 9)
                .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
                .collect();
            let transformed = transform_weights(tile, &raw, dims[3], dims[2]);
            let u = e.upload_f32("u", &transformed, &[transformed.len()])?;
            let b = filled(&e, dims[3])?;
            let o = e.tensor("o", &[dims[0] * dims[1] * dims[3]])?;
            let (v_len, m_len) = wg.scratch_len(&e);
            let m = if e.tuning().storage_activations {
                e.tensor("m", &[m_len])?
            } else {
                e.texture_tensor("m", &[m_len])?
            };
            let scratch = WinogradScratch {
                v: e.tensor("v", &[v_len])?,
                m,
            };
            let io = WinogradIo {
                conv: ConvIo {
                    input: &x,
                    weight: &u,
                    bias: &b,
                    residual: Some(&x).filter(|_| dims[2] == dims[3]),
                    output: &o,
                },
                scratch: &scratch,
            };
            let steps = wg.build(&e, io)?;
            for (name, d) in ["input transform", "GEMMs", "output transform"]
                .iter()
                .zip(&steps)
            {
                report(&e, &format!("winograd {tile:?} {name}"), d)?;
            }
        }
        _ => {
            // HxWxCIxCOxKxS of the input; default a layer-3 3x3 conv.
            let dims: Vec<usize> = std::env::args()
                .nth(2)
                .unwrap_or_else(|| "32x128x128x128x3x1".into())
                .split('x')
                .filter_map(|x| x.parse().ok())
                .collect();
            anyhow::ensure!(dims.len() == 6, "conv shape is HxWxCIxCOxKxS");
            let cv = Conv2d {
                batch: 1,
                input: Size::new(dims[1], dims[0]),
                in_c: dims[2],
                out_c: dims[3],
                kernel: dims[4],
                stride: dims[5],
                pad: dims[4] / 2,
                relu: true,
                tiles: None,
                staging: Default::default(),
            };
            let x = filled(&e, dims[0] * dims[1] * dims[2])?;
            let w = filled(&e, cv.weight_len())?;
            let b = filled(&e, dims[3])?;
            let o = e.tensor("o", &cv.output_shape())?;
            let tiles = tile_list(&[(8, 8), (16, 8), (16, 16), (32, 8), (32, 4), (8, 16)]);
            for (tm, tn, wx, wy) in tiles {
                let t = Tiles {
                    tm,
                    tn,
                    wg_x: wx,
                    wg_y: wy,
                };
                let io = ConvIo {
                    input: &x,
                    weight: &w,
                    bias: &b,
                    residual: None,
                    output: &o,
                };
                let disp = cv.with_tiles(t).build(&e, io)?;
                report(&e, &format!("conv {tm}x{tn} wg{wx}x{wy}"), &disp)?;
            }
        }
    }
    Ok(())
}
