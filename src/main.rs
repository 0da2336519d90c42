//! `dsup-wgpu`: plan trajectories for folders of camera frames, inspect adapters and weights,
//! and benchmark the planner.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand, ValueEnum};
use dsup_wgpu::gpu::{format_table, group_by_stage};
use dsup_wgpu::io::frames::{find_image, list_frames, load_frame, read_rgb};
use dsup_wgpu::io::output::{render, write_atomically, Format, FrameResult};
use dsup_wgpu::io::overlay;
use dsup_wgpu::model::{Overrides, Planner, PlannerOptions};
use dsup_wgpu::{BackendChoice, Engine, EngineOptions, Frame};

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
    Infer(InferArgs),
    /// List adapters; with --weights, describe the model and the GPU memory it needs.
    Info(InfoArgs),
    /// Time the planner end to end (and per stage with --profile).
    Bench(BenchArgs),
}

#[derive(Args)]
struct DeviceArgs {
    /// auto, vulkan, metal, dx12 or gl (auto honours WGPU_BACKEND).
    #[arg(long, default_value = "auto")]
    backend: String,
    /// Case-insensitive substring of the adapter name (default: WGPU_ADAPTER_NAME).
    #[arg(long)]
    adapter: Option<String>,
}

impl DeviceArgs {
    fn engine(&self) -> anyhow::Result<Engine> {
        let backend: BackendChoice = self.backend.parse()?;
        let engine = Engine::new(&EngineOptions {
            backend,
            adapter_name: self.adapter.clone(),
        })?;
        if engine.is_software() {
            eprintln!(
                "note: running on the software adapter {} (no hardware GPU found or chosen); expect seconds per frame",
                engine.adapter_description()
            );
        }
        Ok(engine)
    }
}

#[derive(Args)]
struct ModelArgs {
    /// Weight file (.safetensors); default: the untrained demo model in weights/.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Backbone input size, WxH (default: from the weight file).
    #[arg(long, value_parser = parse_size)]
    image_size: Option<(usize, usize)>,
    /// Candidates kept for refinement (default: from the weight file).
    #[arg(long)]
    topk: Option<usize>,
    /// Frames planned per GPU submit.
    #[arg(long, default_value_t = 1)]
    batch: usize,
}

impl ModelArgs {
    fn weights_path(&self) -> PathBuf {
        self.weights.clone().unwrap_or_else(default_weights)
    }

    fn load(&self, engine: &Engine) -> anyhow::Result<Planner> {
        let path = self.weights_path();
        let opts = PlannerOptions {
            batch: self.batch.max(1),
            overrides: Overrides {
                image_size: self.image_size.map(|(w, h)| (h, w)),
                top_k: self.topk,
                ..Default::default()
            },
            ..Default::default()
        };
        Planner::load(engine, &path, &opts).map_err(anyhow::Error::from)
    }
}

fn default_weights() -> PathBuf {
    let local = PathBuf::from("weights/demo.safetensors");
    if local.is_file() {
        local
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo.safetensors")
    }
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .to_lowercase()
        .split_once('x')
        .map(|(a, b)| (a.trim().parse(), b.trim().parse()))
        .ok_or_else(|| format!("'{s}' is not WxH"))?;
    match (w, h) {
        (Ok(w), Ok(h)) => Ok((w, h)),
        _ => Err(format!("'{s}' is not WxH")),
    }
}

#[derive(Copy, Clone, ValueEnum)]
enum FormatArg {
    Jsonl,
    Csv,
}

#[derive(Args)]
struct InferArgs {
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
}

#[derive(Args)]
struct InfoArgs {
    #[arg(long)]
    weights: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArgs,
}

#[derive(Args)]
struct BenchArgs {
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

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Infer(a) => infer(a),
        Command::Info(a) => info(a).map(|_| ExitCode::SUCCESS),
        Command::Bench(a) => bench(a).map(|_| ExitCode::SUCCESS),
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

fn infer(a: InferArgs) -> anyhow::Result<ExitCode> {
    let entries = list_frames(&a.input)?;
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
            .filter_map(|(i, e)| match load_frame(e, a.stitched) {
                Ok(f) => Some((i, f)),
                Err(err) => {
                    results.push(FrameResult {
                        frame: e.id.clone(),
                        outcome: Err(err.to_string()),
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
                        frame: id,
                        outcome: Ok(plan),
                    });
                }
                Err(e) => results.push(FrameResult {
                    frame: id,
                    outcome: Err(e.to_string()),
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
        if failed > 0 {
            format!("; {failed} failed")
        } else {
            String::new()
        }
    );
    Ok(if failed > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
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
    };
    let img = overlay::render(plan, |i| planner.vocabulary_entry(i), front.as_ref());
    let path = dir.join(format!("{id}.png"));
    let tmp = dir.join(format!(".{id}.png.tmp"));
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

fn info(a: InfoArgs) -> anyhow::Result<()> {
    let backends = a.device.backend.parse::<BackendChoice>()?.backends();
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = pollster::block_on(instance.enumerate_adapters(backends));
    println!("adapters:");
    if adapters.is_empty() {
        println!("  none (install a Vulkan/Metal/DX12 driver, or lavapipe: apt-get install mesa-vulkan-drivers)");
    }
    for ad in &adapters {
        let i = ad.get_info();
        let l = ad.limits();
        let f = ad.features();
        let has = |x: wgpu::Features, n: &str| {
            if f.contains(x) {
                n.to_string()
            } else {
                format!("no {n}")
            }
        };
        println!(
            "  {} [{:?}, {:?}] driver {} {}\n    max storage binding {} MiB, max buffer {} MiB, workgroup memory {} KiB; {}, {}, {}",
            i.name,
            i.backend,
            i.device_type,
            i.driver,
            i.driver_info,
            l.max_storage_buffer_binding_size >> 20,
            l.max_buffer_size >> 20,
            l.max_compute_workgroup_storage_size >> 10,
            has(wgpu::Features::SHADER_F16, "f16"),
            has(wgpu::Features::SUBGROUP, "subgroups"),
            has(wgpu::Features::TIMESTAMP_QUERY, "timestamps"),
        );
    }
    let Some(weights) = a.weights else {
        return Ok(());
    };
    let engine = a.device.engine()?;
    println!("chosen: {}", engine.adapter_description());
    let t0 = Instant::now();
    let planner = Planner::load(&engine, &weights, &PlannerOptions::default())?;
    let c = planner.config();
    println!(
        "model {} (loaded in {:.1} s):",
        weights.display(),
        t0.elapsed().as_secs_f64()
    );
    println!(
        "  input {}x{}, anchors {}x{} ({} tokens), d_model {}, ffn {}, heads {}, decoder {} + refinement {} layers",
        c.image_width, c.image_height, c.anchor_rows, c.anchor_cols, c.tokens(), c.d_model, c.d_ffn, c.heads,
        c.decoder_layers, c.refinement_layers
    );
    println!(
        "  vocabulary {} x {} poses, top-{}, scores: {}",
        c.vocab_size,
        c.poses,
        c.top_k,
        if c.stable_scores {
            "stable log forms"
        } else {
            "official two-step fp32 logs"
        }
    );
    println!(
        "  parameters {:.2}M",
        planner.parameter_count() as f64 / 1e6
    );
    println!(
        "  GPU memory of the plan (batch 1): {:.1} MiB",
        planner.gpu_bytes() as f64 / (1 << 20) as f64
    );
    println!("  dispatches per frame: {}", planner.dispatch_count());
    Ok(())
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

fn bench(a: BenchArgs) -> anyhow::Result<()> {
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
