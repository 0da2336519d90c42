//! `dsup-wgpu bench`: ms per frame end to end, and per stage from GPU timestamps.

use std::time::Instant;

use anyhow::bail;
use clap::Args;
use dsup_wgpu::gpu::{format_table, group_by_stage};
use dsup_wgpu::model::Planner;
use dsup_wgpu::Frame;

use super::args::{DeviceArgs, ModelArgs};
use super::info::intermediates_line;

#[derive(Args)]
pub struct BenchArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    device: DeviceArgs,
    /// Timed frames after the warm-up.
    #[arg(long, default_value_t = 5)]
    frames: usize,
    /// Split the per-stage GPU times further, into each layer's sub-blocks.
    #[arg(long)]
    profile: bool,
}

fn synthetic_frame(planner: &Planner) -> anyhow::Result<Frame> {
    let c = planner.config();
    let (w, h) = (c.image_width, c.image_height);
    let mut seed = 12345u32;
    let data: Vec<u8> = (0..w * h * 3)
        .map(|_| {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 24) as u8
        })
        .collect();
    Ok(Frame {
        images: dsup_wgpu::FrameImages::Stitched(dsup_wgpu::RgbImage::new(w, h, data)?),
        status: dsup_wgpu::EgoStatus {
            driving_command: [0.0, 1.0, 0.0, 0.0],
            velocity: [5.0, 0.0],
            acceleration: [0.0, 0.0],
        },
    })
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    if a.frames == 0 {
        bail!("--frames must be at least 1");
    }
    let engine = a.device.engine()?;
    let t0 = Instant::now();
    let planner = a.model.load(&engine)?;
    let load_s = t0.elapsed().as_secs_f64();
    let c = planner.config();
    println!("adapter: {}", engine.adapter_description());
    println!(
        "model: {} ({}x{}, vocabulary {}, top-{}), batch {}, load {load_s:.2} s, plan GPU memory {:.1} MiB",
        a.model.weights_path().display(),
        c.image_width,
        c.image_height,
        c.vocab_size,
        c.top_k,
        planner.batch(),
        planner.gpu_bytes() as f64 / (1 << 20) as f64
    );
    println!("{}", intermediates_line(&planner));
    let frames = vec![synthetic_frame(&planner)?; planner.batch()];
    let t1 = Instant::now();
    planner.plan(&frames)?;
    println!(
        "warm-up (first frame, includes driver shader compilation): {:.1} ms",
        t1.elapsed().as_secs_f64() * 1e3
    );
    let mut times = Vec::with_capacity(a.frames);
    for _ in 0..a.frames {
        let t = Instant::now();
        planner.plan(&frames)?;
        times.push(t.elapsed().as_secs_f64() / planner.batch() as f64);
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    println!(
        "end to end: median {:.2} ms per frame ({:.2} frames/s), min {:.2} ms, max {:.2} ms over {} runs",
        median * 1e3,
        1.0 / median,
        times[0] * 1e3,
        times[times.len() - 1] * 1e3,
        times.len()
    );
    if a.profile {
        match planner.plan_profiled(&frames) {
            Ok((_, timings)) => {
                println!(
                    "\nper stage (GPU timestamps):\n{}",
                    format_table(&group_by_stage(&timings, 1))
                );
                println!(
                    "per sub-block:\n{}",
                    format_table(&group_by_stage(&timings, 2))
                );
            }
            Err(e) => println!("no profile: {e}"),
        }
    }
    Ok(())
}
