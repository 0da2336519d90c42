//! `dsup-wgpu infer`: plan every frame folder, write JSON Lines or CSV and optional overlays.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use dsup_wgpu::augment::rotation::window_start;
use dsup_wgpu::io::frames::{
    find_image, list_frames, load_frame, load_panorama, read_rgb, FrameEntry,
};
use dsup_wgpu::io::output::{render, write_atomically, Format, FrameResult};
use dsup_wgpu::io::overlay;
use dsup_wgpu::model::Planner;
use dsup_wgpu::Frame;

use super::args::{DeviceArgs, FormatArg, ModelArgs};
use super::{exit_for, failed_suffix, save_png};

#[derive(Args)]
pub struct InferArgs {
    /// Folder of frame folders: <INPUT>/<frame_id>/{CAM_L0,CAM_F0,CAM_R0}.jpg + ego.json.
    input: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    device: DeviceArgs,
    /// Each frame folder holds stitched.png at the model's input size.
    #[arg(long)]
    stitched: bool,
    /// Output file (default: standard output).
    #[arg(long)]
    output: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "jsonl")]
    format: FormatArg,
    /// Add the top-k candidates with their stage-1 and refinement scores.
    #[arg(long)]
    with_topk: bool,
    /// Write a PNG per frame showing the plan.
    #[arg(long)]
    overlay: Option<PathBuf>,
    /// Stop at the first frame that fails.
    #[arg(long)]
    fail_fast: bool,
    /// Plan on the view rotated by DEG (crop-and-shift over CAM_L1..CAM_R1); the output adds
    /// the plan rotated back into the original ego frame.
    #[arg(long, value_name = "DEG", allow_hyphen_values = true)]
    rotate: Option<f64>,
}

fn load_input(e: &FrameEntry, stitched: bool, rotate: Option<f64>) -> dsup_wgpu::Result<Frame> {
    match rotate {
        Some(theta) => load_panorama(e, theta),
        None => load_frame(e, stitched),
    }
}

struct Progress {
    total: usize,
    start: Instant,
    enabled: bool,
}

impl Progress {
    fn update(&self, done: usize) {
        if !self.enabled {
            return;
        }
        let secs = self.start.elapsed().as_secs_f64();
        let rate = done as f64 / secs.max(1e-9);
        let eta = (self.total - done) as f64 / rate.max(1e-9);
        eprint!(
            "\r{done}/{} frames, {rate:.2} frames/s, ETA {eta:.0} s   ",
            self.total
        );
    }
}

pub fn run(a: InferArgs) -> anyhow::Result<ExitCode> {
    let entries = list_frames(&a.input)?;
    if let Some(theta) = a.rotate {
        if a.stitched {
            bail!("--rotate needs the five camera images; it cannot be combined with --stitched");
        }
        window_start(theta)?;
    }
    let engine = a.device.engine()?;
    let planner = a.model.load(&engine)?;
    if let Some(dir) = &a.overlay {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let progress = Progress {
        total: entries.len(),
        start: Instant::now(),
        enabled: std::io::stderr().is_terminal(),
    };
    let mut results: Vec<FrameResult> = Vec::with_capacity(entries.len());
    let mut failed = 0usize;
    'batches: for chunk in entries.chunks(planner.batch()) {
        let loaded: Vec<(usize, Frame)> = chunk
            .iter()
            .enumerate()
            .filter_map(|(i, e)| match load_input(e, a.stitched, a.rotate) {
                Ok(f) => Some((i, f)),
                Err(err) => {
                    results.push(FrameResult {
                        rotation_deg: a.rotate,
                        ..FrameResult::new(e.id.clone(), Err(err.to_string()))
                    });
                    None
                }
            })
            .collect();
        let frames: Vec<Frame> = loaded.iter().map(|(_, f)| f.clone()).collect();
        let plans = planner.plan_each(&frames);
        for ((i, frame), plan) in loaded.iter().zip(plans) {
            let id = chunk[*i].id.clone();
            match plan {
                Ok(plan) => {
                    if let Some(dir) = &a.overlay {
                        write_overlay(dir, &id, &planner, &plan, frame, &chunk[*i].dir)?;
                    }
                    results.push(FrameResult {
                        rotation_deg: a.rotate,
                        ..FrameResult::new(id, Ok(plan))
                    });
                }
                Err(e) => results.push(FrameResult {
                    rotation_deg: a.rotate,
                    ..FrameResult::new(id, Err(e.to_string()))
                }),
            }
        }
        // Keep input order within the batch.
        let start = results.len() - chunk.len();
        results[start..].sort_by_key(|r| chunk.iter().position(|e| e.id == r.frame));
        for i in start..results.len() {
            if let Err(e) = &results[i].outcome {
                failed += 1;
                eprintln!(
                    "{}{}: {e}",
                    if progress.enabled { "\n" } else { "" },
                    results[i].frame
                );
                if a.fail_fast {
                    results.truncate(i + 1);
                    break 'batches;
                }
            }
        }
        progress.update(results.len());
    }
    if progress.enabled {
        eprintln!();
    }
    let format = match a.format {
        FormatArg::Jsonl => Format::Jsonl,
        FormatArg::Csv => Format::Csv,
    };
    let text = render(&results, format, a.with_topk);
    match &a.output {
        Some(path) => write_atomically(path, &text)?,
        None => print!("{text}"),
    }
    let secs = progress.start.elapsed().as_secs_f64();
    eprintln!(
        "planned {} of {} frames in {secs:.1} s ({:.2} frames/s) on {}{}",
        results.len() - failed,
        entries.len(),
        (results.len() - failed) as f64 / secs.max(1e-9),
        engine.adapter_description(),
        failed_suffix(failed)
    );
    Ok(exit_for(failed))
}

fn write_overlay(
    dir: &Path,
    id: &str,
    planner: &Planner,
    plan: &dsup_wgpu::Plan,
    frame: &Frame,
    frame_dir: &Path,
) -> anyhow::Result<()> {
    let front = match &frame.images {
        dsup_wgpu::FrameImages::Cameras { front, .. } => Some(front.clone()),
        dsup_wgpu::FrameImages::Stitched(s) => find_image(frame_dir, "CAM_F0")
            .and_then(|p| read_rgb(&p).ok())
            .or_else(|| Some(s.clone())),
        dsup_wgpu::FrameImages::Panorama { cameras, .. } => Some(cameras[2].clone()),
    };
    let img = overlay::render(plan, |i| planner.vocabulary_entry(i), front.as_ref());
    save_png(&img, &dir.join(format!("{id}.png")))
}
