//! The `dsup-wgpu` command line: one module per command, shared arguments in `args`.

mod args;
mod augment;
mod batches;
mod bench;
#[cfg(test)]
mod docs;
mod infer;
mod info;
mod loading;
mod robustness;
mod signal;
mod train;
mod train_report;
mod tune;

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
    /// Measure the GEMM and attention tile candidates for a model's shapes on this adapter and
    /// keep the fastest for later loads.
    Tune(tune::TuneArgs),
    /// Train DriveSuprim (the official step: EMA teacher, four views, coarse-to-fine losses)
    /// on a folder of samples, with checkpoints a later run resumes from.
    Train(train::TrainArgs),
}

/// Mesa's device-select Vulkan layer probes for a Wayland display and, without
/// `XDG_RUNTIME_DIR` (CI, containers, ssh), prints two `error:` lines that are not this tool's.
/// It only reorders adapters, which the engine ranks itself, so it is switched off there. Runs
/// first in `main`, before any thread exists.
fn quiet_window_system_probe() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none()
        && std::env::var_os("NODEVICE_SELECT").is_none()
    {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

pub fn main() -> ExitCode {
    quiet_window_system_probe();
    let result = match Cli::parse().command {
        Command::Infer(a) => infer::run(a),
        Command::Info(a) => info::run(a).map(|_| ExitCode::SUCCESS),
        Command::Bench(a) => bench::run(a).map(|_| ExitCode::SUCCESS),
        Command::Augment(a) => augment::run(a),
        Command::Robustness(a) => robustness::run(a),
        Command::Tune(a) => tune::run(a).map(|_| ExitCode::SUCCESS),
        Command::Train(a) => train::run(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            // A compiler's message spans lines: they stay lines, indented so that none can pass
            // for a line of its own.
            let lines: Vec<_> = format!("{e:#}")
                .split('\n')
                .map(|l| printable(l).into_owned())
                .collect();
            eprintln!("error: {}", lines.join("\n  "));
            ExitCode::from(2)
        }
    }
}

/// `text` with every control character (line breaks, carriage returns, terminal escapes)
/// spelled as a Rust escape: a frame folder named `x\n0001: fake` cannot forge a log line, nor
/// a name holding ESC sequences repaint the terminal.
pub fn printable(text: &str) -> std::borrow::Cow<'_, str> {
    if !text.chars().any(char::is_control) {
        return text.into();
    }
    text.chars()
        .map(|c| {
            if c.is_control() {
                c.escape_default().to_string()
            } else {
                c.to_string()
            }
        })
        .collect::<String>()
        .into()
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
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .context("cannot encode the PNG")?;
    dsup_wgpu::files::write_atomically(path, &png)?;
    Ok(())
}

/// Creates `dir` if needed and checks that files can be written in it: outputs are checked
/// before anything is planned.
fn prepare_folder(dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    tempfile::Builder::new()
        .prefix(".dsup-probe.")
        .tempfile_in(dir)
        .with_context(|| format!("cannot write in {}", dir.display()))?;
    Ok(())
}
