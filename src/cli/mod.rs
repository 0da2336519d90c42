//! The `dsup-wgpu` command line: one module per command, shared arguments in `args`.

mod args;
mod augment;
mod batches;
mod bench;
mod infer;
mod info;
mod robustness;
mod signal;

use std::path::Path;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "dsup-wgpu",
    version,
    about = "DriveSuprim trajectory planning on wgpu"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Plan a trajectory for every frame folder under INPUT.
    Infer(infer::InferArgs),
    /// List adapters; with --weights, describe the model and the GPU memory it needs.
    Info(info::InfoArgs),
    /// Time the planner end to end (and per stage with --profile).
    Bench(bench::BenchArgs),
    /// Write rotated (crop-and-shift) views of each frame, for training pipelines.
    Augment(augment::AugmentArgs),
    /// Plan on rotated views and measure how far the plan moves from the unrotated one.
    Robustness(robustness::RobustnessArgs),
}

pub fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Command::Infer(a) => infer::run(a),
        Command::Info(a) => info::run(a).map(|_| ExitCode::SUCCESS),
        Command::Bench(a) => bench::run(a).map(|_| ExitCode::SUCCESS),
        Command::Augment(a) => augment::run(a),
        Command::Robustness(a) => robustness::run(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn failed_suffix(failed: usize) -> String {
    if failed > 0 {
        format!("; {failed} failed")
    } else {
        String::new()
    }
}

/// 1 when any frame failed: the run went on, but not everything was done.
fn exit_for(failed: usize) -> ExitCode {
    if failed > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    }
}

/// Writes a PNG through a temporary file in the same folder, so no half-written image is left.
fn save_png(img: &image::RgbImage, path: &Path) -> anyhow::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp"));
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
