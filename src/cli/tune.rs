//! `dsup-wgpu tune`: measure the GEMM and attention tile candidates for every shape a model uses
//! on this adapter and keep the fastest beside the pipeline cache, where later loads find them.

use clap::Args;
use dsup_wgpu::gpu::AutotuneMode;

use super::args::{DeviceArgs, ModelArgs};

#[derive(Args)]
pub struct TuneArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    device: DeviceArgs,
    /// Forget the choices measured before on this adapter and measure every shape again.
    #[arg(long)]
    fresh: bool,
}

pub fn run(a: TuneArgs) -> anyhow::Result<()> {
    let engine = a.device.engine()?;
    let engine = a.device.with_autotune(engine, AutotuneMode::Measure)?;
    let Some(table) = engine.autotune() else {
        anyhow::bail!("the engine has no tuning table");
    };
    if a.fresh {
        table.clear();
    }
    let start = std::time::Instant::now();
    let planner = a.model.load(&engine)?;
    let measured = table.timings();
    println!("adapter: {}", engine.adapter_description());
    println!("tuning: {}", engine.tuning());
    println!(
        "model: {} ({}), batch {}",
        a.model.weights_path().display(),
        planner.backbone_summary(),
        planner.batch()
    );
    println!(
        "{} shapes measured ({} candidates) in {:.1} s; {} choices in the table",
        measured.len(),
        table.candidates_measured(),
        start.elapsed().as_secs_f64(),
        table.choices().len()
    );
    // GEMM tiles are four numbers, attention's three and a 0.
    let tiles = |t: [u32; 4]| {
        let parts: Vec<String> = t.iter().filter(|&&v| v > 0).map(u32::to_string).collect();
        parts.join("x")
    };
    for (key, times) in &measured {
        let best = times.iter().map(|t| t.1).fold(f64::INFINITY, f64::min);
        let row: Vec<String> = times
            .iter()
            .map(|&(t, ms)| {
                let mark = if ms == best { "*" } else { "" };
                format!("{}{mark} {ms:.3} ms", tiles(t))
            })
            .collect();
        println!("  {key:40} {}", row.join(", "));
    }
    for (key, why) in table.failures() {
        println!("  {key:40} not measured (the built-in rules decide): {why}");
    }
    match table.path() {
        Some(p) => println!("table: {}", p.display()),
        None => println!("table: in memory only (--no-pipeline-cache)"),
    }
    Ok(())
}
