//! `dsup-wgpu`: plan trajectories for folders of camera frames, inspect adapters and weights,
//! and benchmark the planner.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand, ValueEnum};
use dsup_wgpu::augment::robustness::{self, Deviation, Turn};
use dsup_wgpu::augment::rotation::{
    into_original_frame, into_rotated_frame, max_angle_deg, panorama_layout, window_offset,
    window_start,
};
use dsup_wgpu::gpu::{default_cache_dir, format_table, group_by_stage, Precision};
use dsup_wgpu::io::frames::{
    find_image, list_frames, load_frame, load_panorama, read_ego, read_rgb, read_trajectory,
    FrameEntry,
};
use dsup_wgpu::io::output::{render, write_atomically, Format, FrameResult};
use dsup_wgpu::io::overlay;
use dsup_wgpu::kernels::preprocess::Preprocess;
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
    /// Write rotated (crop-and-shift) views of each frame, for training pipelines.
    Augment(AugmentArgs),
    /// Plan on rotated views and measure how far the plan moves from the unrotated one.
    Robustness(RobustnessArgs),
}

#[derive(Args)]
struct AugmentArgs {
    /// Folder of frame folders with CAM_L1, CAM_L0, CAM_F0, CAM_R0, CAM_R1 and ego.json.
    input: PathBuf,
    /// Rotate every frame by DEG (positive: the ego turns left).
    #[arg(
        long,
        value_name = "DEG",
        allow_hyphen_values = true,
        conflicts_with = "random"
    )]
    angle: Option<f64>,
    /// Rotate by a uniform angle in [-MAX_DEG, MAX_DEG] (with probability --prob, else 0).
    #[arg(long, value_name = "MAX_DEG")]
    random: Option<f64>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 1.0)]
    prob: f64,
    /// Output folder: one frame folder per input frame, usable with `infer --stitched`.
    #[arg(long)]
    output: PathBuf,
    /// Size of the written views, WxH.
    #[arg(long, value_parser = parse_size, default_value = "2048x512")]
    image_size: (usize, usize),
    #[command(flatten)]
    device: DeviceArgs,
}

#[derive(Args)]
struct RobustnessArgs {
    /// Folder of frame folders with all five cameras and ego.json.
    input: PathBuf,
    /// View rotations to test, degrees.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        default_value = "-30,-15,0,15,30"
    )]
    angles: Vec<f64>,
    /// Folder for robustness.json and robustness.png.
    #[arg(long)]
    output: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    device: DeviceArgs,
}

#[derive(Args)]
struct DeviceArgs {
    /// auto, vulkan, metal, dx12 or gl (auto honours WGPU_BACKEND).
    #[arg(long, default_value = "auto")]
    backend: String,
    /// Case-insensitive substring of the adapter name (default: WGPU_ADAPTER_NAME).
    #[arg(long)]
    adapter: Option<String>,
    /// Do not read or write the persisted pipeline cache (default folder: $DSUP_WGPU_CACHE_DIR,
    /// else $XDG_CACHE_HOME/dsup-wgpu, else ~/.cache/dsup-wgpu).
    #[arg(long)]
    no_pipeline_cache: bool,
}

impl DeviceArgs {
    fn engine(&self) -> anyhow::Result<Engine> {
        let backend: BackendChoice = self.backend.parse()?;
        let engine = Engine::new(&EngineOptions {
            backend,
            adapter_name: self.adapter.clone(),
            pipeline_cache_dir: if self.no_pipeline_cache {
                None
            } else {
                default_cache_dir()
            },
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
    /// Storage of the GEMM, conv and attention weights; arithmetic is f32 either way.
    #[arg(long, value_enum, default_value = "f32")]
    precision: PrecisionArg,
}

#[derive(Copy, Clone, ValueEnum)]
enum PrecisionArg {
    F32,
    F16,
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
            precision: match self.precision {
                PrecisionArg::F32 => Precision::F32,
                PrecisionArg::F16 => Precision::F16,
            },
            ..Default::default()
        };
        let planner = Planner::load(engine, &path, &opts)?;
        if let Err(e) = engine.save_pipeline_cache() {
            eprintln!("warning: {e}");
        }
        Ok(planner)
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
        Command::Augment(a) => augment(a),
        Command::Robustness(a) => robustness_cmd(a),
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
    println!("  {}", intermediates_line(&planner));
    println!("  dispatches per frame: {}", planner.dispatch_count());
    Ok(())
}

fn intermediates_line(planner: &Planner) -> String {
    let (separate, shared) = planner.intermediate_bytes();
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    format!(
        "intermediate buffers: {:.1} MiB, shared by liveness ({:.1} MiB if each had its own; texture mirrors extra)",
        mib(shared),
        mib(separate)
    )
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

/// SplitMix64 over (seed, frame index): reproducible angles whatever the frame order.
fn unit_random(seed: u64, index: u64, stream: u64) -> f64 {
    let mut z = seed
        .wrapping_add(index.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(stream.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

fn augment(a: AugmentArgs) -> anyhow::Result<ExitCode> {
    let pick: Box<dyn Fn(u64) -> f64> = match (a.angle, a.random) {
        (Some(theta), None) => {
            window_start(theta)?;
            Box::new(move |_| theta)
        }
        (None, Some(max)) => {
            if !(0.0..=max_angle_deg()).contains(&max) {
                bail!(
                    "--random {max}: must be in 0..={:.2} degrees",
                    max_angle_deg()
                );
            }
            if !(0.0..=1.0).contains(&a.prob) {
                bail!("--prob {}: must be in 0..=1", a.prob);
            }
            let (seed, prob) = (a.seed, a.prob);
            Box::new(move |i| {
                if unit_random(seed, i, 0) < prob {
                    (unit_random(seed, i, 1) * 2.0 - 1.0) * max
                } else {
                    0.0
                }
            })
        }
        _ => bail!("give --angle DEG or --random MAX_DEG"),
    };
    let entries = list_frames(&a.input)?;
    let engine = a.device.engine()?;
    let (w, h) = a.image_size;
    let cam_bytes = 1920 * 1080 * 3;
    let pixels = engine.tensor("panorama pixels", &[5 * cam_bytes / 4])?;
    let out = engine.tensor("rotated view", &[h, w, 4])?;
    let mut pre = Preprocess::new(&engine, panorama_layout(0, 0.0)?, w, h)?;
    let dispatch = pre.build(&engine, &pixels, &out, 0)?;
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("cannot create {}", a.output.display()))?;
    let start = Instant::now();
    let (mut done, mut failed) = (0usize, 0usize);
    for (i, e) in entries.iter().enumerate() {
        let theta = pick(i as u64);
        let result = (|| -> anyhow::Result<()> {
            let frame = load_panorama(e, theta)?;
            let dsup_wgpu::FrameImages::Panorama { cameras, .. } = &frame.images else {
                bail!("internal: not a panorama");
            };
            for (c, img) in cameras.iter().enumerate() {
                engine.write(&pixels, (c * cam_bytes) as u64, &img.data);
            }
            pre.shift(&engine, &dispatch, window_start(theta)?, 0)?;
            engine.run(&[&dispatch])?;
            let view = engine.read_f32(&out)?;
            let rgb: Vec<u8> = view
                .chunks(4)
                .flat_map(|p| {
                    p[..3]
                        .iter()
                        .map(|v| (v * 255.0).round() as u8)
                        .collect::<Vec<_>>()
                })
                .collect();
            let dir = a.output.join(&e.id);
            std::fs::create_dir_all(&dir)?;
            let img = image::RgbImage::from_raw(w as u32, h as u32, rgb).context("view size")?;
            save_png(&img, &dir.join("stitched.png"))?;
            let ego = read_ego(&e.dir.join("ego.json"))?;
            let ego_json = serde_json::json!({"driving_command": ego.driving_command,
                "velocity": ego.velocity, "acceleration": ego.acceleration});
            write_atomically(&dir.join("ego.json"), &(ego_json.to_string() + "\n"))?;
            let info = serde_json::json!({"angle_deg": theta, "offset_px": window_offset(theta),
                "window_start_px": window_start(theta)?});
            write_atomically(&dir.join("rotation.json"), &(info.to_string() + "\n"))?;
            let gt = e.dir.join("gt_trajectory.json");
            if gt.is_file() {
                let rotated = into_rotated_frame(&read_trajectory(&gt)?, theta);
                let text = serde_json::json!({"trajectory": rotated}).to_string() + "\n";
                write_atomically(&dir.join("gt_trajectory.json"), &text)?;
            }
            Ok(())
        })();
        match result {
            Ok(()) => done += 1,
            Err(err) => {
                failed += 1;
                eprintln!("{}: {err:#}", e.id);
            }
        }
    }
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "wrote {done} rotated views of {} frames to {} in {secs:.1} s ({:.2} images/s) on {}{}",
        entries.len(),
        a.output.display(),
        done as f64 / secs.max(1e-9),
        engine.adapter_description(),
        failed_suffix(failed)
    );
    Ok(exit_for(failed))
}

fn robustness_cmd(a: RobustnessArgs) -> anyhow::Result<ExitCode> {
    let mut angles = a.angles.clone();
    for &t in &angles {
        window_start(t)?;
    }
    if !angles.contains(&0.0) {
        angles.push(0.0);
    }
    angles.sort_by(f64::total_cmp);
    angles.dedup();
    let entries = list_frames(&a.input)?;
    let engine = a.device.engine()?;
    let planner = a.model.load(&engine)?;
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("cannot create {}", a.output.display()))?;
    let mut frames_json = Vec::new();
    let mut per_angle: Vec<Vec<(Turn, Deviation)>> = vec![Vec::new(); angles.len()];
    let mut failed = 0usize;
    for e in &entries {
        let base = match load_panorama(e, 0.0) {
            Ok(f) => f,
            Err(err) => {
                failed += 1;
                eprintln!("{}: {err}", e.id);
                frames_json.push(serde_json::json!({"frame": e.id, "error": err.to_string()}));
                continue;
            }
        };
        let frames: Vec<Frame> = angles
            .iter()
            .map(|&t| {
                let mut f = base.clone();
                if let dsup_wgpu::FrameImages::Panorama { angle_deg, .. } = &mut f.images {
                    *angle_deg = t;
                }
                f
            })
            .collect();
        let plans = planner
            .plan(&frames)
            .with_context(|| format!("frame {}", e.id))?;
        let zero = angles.iter().position(|&t| t == 0.0).unwrap_or(0);
        let reference = plans[zero].trajectory.clone();
        let turn = robustness::classify(&reference);
        let mut rows = Vec::new();
        for (k, (&t, p)) in angles.iter().zip(&plans).enumerate() {
            let back = into_original_frame(&p.trajectory, t);
            let d = robustness::deviation(&back, &reference);
            per_angle[k].push((turn, d));
            rows.push(
                serde_json::json!({"angle_deg": t, "vocab_index": p.vocab_index, "deviation": d}),
            );
        }
        frames_json.push(serde_json::json!({"frame": e.id, "turn": turn, "plans": rows}));
    }
    let split = |k: usize, turn: Option<Turn>| {
        let devs: Vec<Deviation> = per_angle[k]
            .iter()
            .filter(|(t, _)| turn.is_none_or(|x| x == *t))
            .map(|(_, d)| *d)
            .collect();
        robustness::mean(&devs)
    };
    let means: Vec<serde_json::Value> = angles
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            serde_json::json!({"angle_deg": t, "all": split(k, None), "left": split(k, Some(Turn::Left)),
                "forward": split(k, Some(Turn::Forward)), "right": split(k, Some(Turn::Right))})
        })
        .collect();
    let count = |turn: Turn| {
        per_angle
            .first()
            .map_or(0, |v| v.iter().filter(|(t, _)| *t == turn).count())
    };
    let summary = serde_json::json!({
        "weights": a.model.weights_path(),
        "angles_deg": angles,
        "frames": frames_json,
        "mean": means,
        "counts": {"left": count(Turn::Left), "forward": count(Turn::Forward), "right": count(Turn::Right)},
        "plot": "robustness.png: x = view rotation (deg), y = mean final-pose L2 (m) from the 0-degree plan; \
                 black: all frames, blue: left turns, green: near-forward, red: right turns",
    });
    write_atomically(
        &a.output.join("robustness.json"),
        &(serde_json::to_string_pretty(&summary)? + "\n"),
    )?;
    let series: Vec<([u8; 3], Vec<Option<f32>>)> = [
        ([0, 0, 0], None),
        ([40, 90, 220], Some(Turn::Left)),
        ([30, 160, 60], Some(Turn::Forward)),
        ([220, 40, 40], Some(Turn::Right)),
    ]
    .into_iter()
    .map(|(c, turn)| {
        (
            c,
            (0..angles.len())
                .map(|k| split(k, turn).map(|d| d.final_l2))
                .collect(),
        )
    })
    .collect();
    save_png(
        &robustness::plot(&angles, &series),
        &a.output.join("robustness.png"),
    )?;
    for (k, &t) in angles.iter().enumerate() {
        if let Some(d) = split(k, None) {
            println!(
                "{t:>7.1} deg: final-pose L2 {:.3} m, mean L2 {:.3} m, heading {:.2} deg",
                d.final_l2, d.mean_l2, d.heading_deg
            );
        }
    }
    println!("wrote {}", a.output.join("robustness.json").display());
    Ok(exit_for(failed))
}
