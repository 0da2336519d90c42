//! One full-size frame through the planner with a per-stage GPU profile.
//!
//!     cargo run --release --example full_frame -- WEIGHTS.safetensors [--frames N] [--batch B]
//!
//! Uses a synthetic camera frame (three 1920x1080 images); prints load time, the per-stage
//! table from timestamp queries, wall-clock ms per frame and the GPU memory of the plan.

use std::time::Instant;

use dsup_wgpu::gpu::{format_table, group_by_stage};
use dsup_wgpu::{
    EgoStatus, Engine, EngineOptions, Frame, FrameImages, Planner, PlannerOptions, RgbImage,
};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args
        .first()
        .ok_or_else(|| anyhow::anyhow!("usage: full_frame WEIGHTS [--frames N] [--batch B]"))?;
    let flag = |name: &str, default: usize| -> anyhow::Result<usize> {
        match args.iter().position(|a| a == name) {
            Some(i) => Ok(args
                .get(i + 1)
                .ok_or_else(|| anyhow::anyhow!("{name} needs a value"))?
                .parse()?),
            None => Ok(default),
        }
    };
    let frames_n = flag("--frames", 2)?;
    let batch = flag("--batch", 1)?;
    let engine = Engine::new(&EngineOptions::default())?;
    println!("adapter: {}", engine.adapter_description());
    let t0 = Instant::now();
    let opts = PlannerOptions {
        batch,
        ..Default::default()
    };
    let planner = Planner::load(&engine, path.as_ref(), &opts)?;
    let cfg = planner.config();
    println!(
        "load: {:.1} s (vocabulary branch included); {}x{} input, vocabulary {}, top-{}, {} dispatches/frame, plan GPU memory {:.1} MiB",
        t0.elapsed().as_secs_f64(),
        cfg.image_width,
        cfg.image_height,
        cfg.vocab_size,
        cfg.top_k,
        planner.dispatch_count(),
        planner.gpu_bytes() as f64 / (1 << 20) as f64
    );
    let mut seed = 1u32;
    let mut image = || {
        let data: Vec<u8> = (0..1920 * 1080 * 3)
            .map(|_| {
                seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
                (seed >> 24) as u8
            })
            .collect();
        RgbImage::new(1920, 1080, data)
    };
    let frame = Frame {
        images: FrameImages::Cameras {
            left: image()?,
            front: image()?,
            right: image()?,
        },
        status: EgoStatus {
            driving_command: [0.0, 1.0, 0.0, 0.0],
            velocity: [5.0, 0.0],
            acceleration: [0.1, 0.0],
        },
    };
    let frames = vec![frame; batch];
    // The first run compiles every shader in the driver (lavapipe JITs at first dispatch).
    let t1 = Instant::now();
    let (plans, timings) = planner.plan_profiled(&frames)?;
    println!(
        "first (cold) profiled run: {:.1} s; plan: vocabulary index {} score {:.4}",
        t1.elapsed().as_secs_f64(),
        plans[0].vocab_index,
        plans[0].score
    );
    let (_, timings2) = planner.plan_profiled(&frames)?;
    let _ = timings;
    println!(
        "\nper stage (warm, GPU timestamps, batch {batch}):\n{}",
        format_table(&group_by_stage(&timings2, 1), None)
    );
    println!(
        "per sub-block:\n{}",
        format_table(&group_by_stage(&timings2, 2), None)
    );
    let t2 = Instant::now();
    for _ in 0..frames_n {
        planner.plan(&frames)?;
    }
    let per = t2.elapsed().as_secs_f64() / (frames_n * batch) as f64;
    println!(
        "wall clock: {:.1} ms per frame ({:.3} frames/s) over {} run(s) of batch {batch}",
        per * 1e3,
        1.0 / per,
        frames_n
    );
    Ok(())
}
