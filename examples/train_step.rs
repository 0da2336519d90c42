//! Full-size training steps of DriveSuprim R34 on the engine's kernels, timed.
//!
//!     cargo run --release --example train_step -- [--batch B] [--steps N] [--size WxH] [--vocab N] [--profile] [--no-photometric]
//!
//! A fresh model (timm's initialisation for the backbone, PyTorch's module defaults for the
//! head, seed 0, a random vocabulary) and random inputs: the teacher's forward, the student's
//! four views with their losses and backward, Adam and the EMA per step. Prints the adapter,
//! the arena's size, the time to record the step, and ms per step after the first (which
//! compiles the pipelines). Speed only: the step's arithmetic is checked against the official
//! code by tests/training.rs. `--profile` adds one step with every dispatch timed, by kernel.

use std::time::Instant;

use dsup_wgpu::gpu::{format_table, group_by_stage};
use dsup_wgpu::kernels::optim::AdamConfig;
use dsup_wgpu::model::config::{BackboneKind, ModelConfig};
use dsup_wgpu::train::init::{initial_values, InitRng};
use dsup_wgpu::train::resnet::ResNetSpec;
use dsup_wgpu::train::step::{TrainConfig, Trainer, VIEWS};
use dsup_wgpu::{Engine, EngineOptions, GpuTensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
    };
    let batch: usize = flag("--batch").map_or(Ok(1), |v| v.parse())?;
    let steps: usize = flag("--steps").map_or(Ok(3), |v| v.parse())?;
    let (width, height) = match flag("--size") {
        Some(s) => {
            let (w, h) = s
                .split_once('x')
                .ok_or_else(|| anyhow::anyhow!("--size WxH"))?;
            (w.parse()?, h.parse()?)
        }
        None => (2048usize, 512usize),
    };
    let mut model = ModelConfig::for_backbone(BackboneKind::ResNet34);
    (model.image_width, model.image_height) = (width, height);
    (model.anchor_rows, model.anchor_cols) = (height / 32, width / 32);
    if let Some(n) = flag("--vocab") {
        model.vocab_size = n.parse()?;
    }
    let engine = Engine::new(&EngineOptions::default())?;
    println!("adapter: {}", engine.adapter_description());
    let limit = engine.limits().max_storage_buffer_binding_size as usize / 4;
    let cfg = TrainConfig {
        model,
        resnet: ResNetSpec::R34,
        batch,
        adam: AdamConfig::new(7.5e-5),
        page_limit: limit.min(1 << 28),
        photometric: !args.iter().any(|a| a == "--no-photometric"),
    };
    let t0 = Instant::now();
    let trainer = Trainer::new(&engine, cfg)?;
    println!(
        "recorded the step in {:.1} s: {} pages, {:.1} M trained parameters",
        t0.elapsed().as_secs_f64(),
        trainer.layout().pages().len(),
        trainer.layout().trained_floats() as f64 / 1e6
    );
    let mut rng = InitRng::new(0);
    let layout = trainer.layout();
    for pages in [&trainer.params, &trainer.teacher] {
        trainer.upload(&engine, pages, |e| Ok(initial_values(e, layout, &mut rng)))?;
    }
    let inputs = trainer.inputs();
    let mut fill = |t: &GpuTensor, lo: f64, hi: f64| -> anyhow::Result<()> {
        let v: Vec<f32> = (0..t.len())
            .map(|_| (lo + (hi - lo) * rng.unit()) as f32)
            .collect();
        engine.write(t, 0, bytemuck::cast_slice(&v))?;
        Ok(())
    };
    fill(&inputs.teacher_image, 0.0, 1.0)?;
    fill(&inputs.status, -1.0, 1.0)?;
    for v in 0..VIEWS {
        fill(&inputs.images[v], 0.0, 1.0)?;
        fill(&inputs.labels[v], 0.0, 1.0)?;
        fill(&inputs.ground_truth[v], -5.0, 5.0)?;
    }
    let mut times = Vec::new();
    for step in 1..=steps as u64 {
        let t = Instant::now();
        if trainer.config().photometric {
            trainer.draw_photometric(&engine, 0, step)?;
        }
        let terms = trainer.step(&engine, step, 0.0)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        println!(
            "step {step}: {ms:.0} ms, loss {:.4} ({terms:?})",
            terms.total
        );
        if step > 1 {
            times.push(ms);
        }
    }
    if args.iter().any(|a| a == "--profile") {
        let (_, timings) = trainer.step_profiled(&engine, steps as u64 + 1, 0.0)?;
        let stages = group_by_stage(&timings, 1);
        println!("{}", format_table(&stages, None));
    }
    if !times.is_empty() {
        times.sort_by(f64::total_cmp);
        println!(
            "median step after the first: {:.0} ms for batch {batch} at {width}x{height}",
            times[times.len() / 2]
        );
    }
    Ok(())
}
