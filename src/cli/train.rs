//! `dsup-wgpu train`: the official DriveSuprim training step over a folder of samples, on the
//! engine's own kernels, with checkpoints a later run resumes from bit for bit.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Args;
use dsup_wgpu::io::npy;
use dsup_wgpu::kernels::optim::AdamConfig;
use dsup_wgpu::model::config::ModelConfig;
use dsup_wgpu::model::weights::WeightFile;
use dsup_wgpu::train::checkpoint::{self, RunState, STUDENT_FILE};
use dsup_wgpu::train::config::{fresh, from_weights};
use dsup_wgpu::train::data::validate;
use dsup_wgpu::train::feed::{read_sample, HostSample, StepFeed};
use dsup_wgpu::train::init::{initial_values, InitRng};
use dsup_wgpu::train::resnet::ResNetSpec;
use dsup_wgpu::train::schedule::Schedule;
use dsup_wgpu::train::step::{TrainConfig, Trainer, VIEWS};
use dsup_wgpu::{Engine, Size};

use super::args::{parse_size, DeviceArgs};
use super::signal::Signal;
use super::train_report::{dump_step, Report};

#[derive(Args)]
pub struct TrainArgs {
    /// Folder of sample folders: five cameras, ego.json, gt_trajectory.json (8 poses),
    /// scores.safetensors and rotations.json each.
    #[arg(long, value_name = "DIR")]
    data: PathBuf,
    /// The student's starting weights (official names); without it a fresh model (timm's and
    /// PyTorch's initialisation) of --vocab.
    #[arg(long, value_name = "S.safetensors")]
    student: Option<PathBuf>,
    /// The EMA teacher's starting weights; default: a fresh model as the official code draws
    /// one (a copy of --student when given).
    #[arg(long, value_name = "T.safetensors")]
    teacher: Option<PathBuf>,
    /// The run folder: student.safetensors and teacher.safetensors (which `infer` loads),
    /// checkpoints/, checkpoint.json, log.jsonl and loss.png.
    #[arg(long, value_name = "RUN")]
    out: Option<PathBuf>,
    /// Continue the run in RUN from its last checkpoint, to --steps steps in all.
    #[arg(long, value_name = "RUN")]
    resume: Option<PathBuf>,
    /// Samples per step.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Steps of the whole run (a resumed run goes on to this many).
    #[arg(long)]
    steps: u64,
    /// The 0-based epoch of the first step (it sets the EMA momentum).
    #[arg(long, default_value_t = 0)]
    start_epoch: u64,
    /// Adam's learning rate (the official 7.5e-5; the backbone's multiplier is 1 for ResNet).
    #[arg(long, default_value_t = 7.5e-5)]
    lr: f64,
    /// Skip the student's colour jitter, greyscale, blur and solarize.
    #[arg(long)]
    no_photometric: bool,
    /// After the first step this command runs (step 1 of a new run), write its loss terms and
    /// every trained parameter's gradient (`loss.*`, `grad.<official name>`, f32) to FILE.
    #[arg(long, value_name = "FILE.safetensors")]
    dump_step: Option<PathBuf>,
    /// Save a checkpoint every N steps (and always after the last).
    #[arg(long, default_value_t = 500, value_name = "N")]
    checkpoint_every: u64,
    /// Seed of the data order, the augmentation and a fresh model.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The trajectory vocabulary (.npy, [n, 40, 3] f32) of a fresh model.
    #[arg(long, value_name = "VOCAB.npy")]
    vocab: Option<PathBuf>,
    /// A fresh model's configuration (JSON: the dsup_config keys, and "resnet": {"stem",
    /// "widths", "blocks"}); default: the official ResNet34 DriveSuprim.
    #[arg(long, value_name = "CONFIG.json")]
    model_config: Option<PathBuf>,
    /// Backbone input size, WxH, when the weight file does not name it.
    #[arg(long, value_parser = parse_size)]
    image_size: Option<Size>,
    /// Candidates the refinement sees, when the weight file does not name it (official 256).
    #[arg(long, value_name = "K")]
    topk: Option<usize>,
    /// Time every dispatch of the last step and print where its GPU time went.
    #[arg(long)]
    profile: bool,
    #[command(flatten)]
    device: DeviceArgs,
}

/// What a checkpoint keeps of the run beyond its buffers; a resumed run must agree on all of
/// it but the position.
fn run_state(
    a: &TrainArgs,
    step: u64,
    cfg: &TrainConfig,
    schedule: &Schedule,
    tracked_at_start: i64,
) -> RunState {
    RunState {
        step,
        extra: serde_json::json!({
            checkpoint::TRACKED_AT_START: tracked_at_start,
            "epoch": schedule.epoch(step + 1),
            "samples": schedule.samples,
            "batch": a.batch,
            "start_epoch": a.start_epoch,
            "seed": a.seed,
            // As text: the shortest form that reads back to the same bits.
            "lr": a.lr.to_string(),
            "photometric": !a.no_photometric,
            "image_size": cfg.model.image_size().to_string(),
            "top_k": cfg.model.top_k,
            "next_samples": schedule.batch_of(step + 1),
        }),
    }
}

/// The settings a resumed run must share with the run it continues.
const RESUMED_KEYS: [&str; 8] = [
    "samples",
    "batch",
    "start_epoch",
    "seed",
    "lr",
    "photometric",
    "image_size",
    "top_k",
];

/// The model to train: the run's own (its current checkpoint's student) when resuming, else
/// the starting weights, else a fresh model's description; with the file the weights come from.
fn model_of(
    a: &TrainArgs,
    out: &std::path::Path,
) -> anyhow::Result<(ModelConfig, ResNetSpec, Option<WeightFile>)> {
    let start = match &a.resume {
        Some(_) => Some(checkpoint::current_folder(out)?.join(STUDENT_FILE)),
        None => a.student.clone(),
    };
    if let Some(path) = start {
        let wf = WeightFile::open(&path)?;
        let (model, resnet) = from_weights(&wf, a.image_size, a.topk).with_context(|| {
            format!(
                "the model of {} (--image-size and --topk set what the file does not)",
                path.display()
            )
        })?;
        return Ok((model, resnet, Some(wf)));
    }
    let vocab = a.vocab.as_ref().context(
        "a fresh model needs its trajectory vocabulary: --vocab VOCAB.npy (or start from --student S.safetensors)",
    )?;
    let text = match &a.model_config {
        Some(p) => Some(
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
        ),
        None => None,
    };
    let (shape, _) = npy::read_f32(vocab)?;
    let (model, resnet) = fresh(text.as_deref(), &shape, a.image_size, a.topk)
        .with_context(|| format!("the fresh model of {}", vocab.display()))?;
    Ok((model, resnet, None))
}

pub fn run(a: TrainArgs) -> anyhow::Result<ExitCode> {
    let signal = Signal::watch()?;
    let out = match (&a.resume, &a.out) {
        (Some(r), Some(o)) if r != o => bail!(
            "--resume {} and --out {} name different run folders",
            r.display(),
            o.display()
        ),
        (Some(dir), _) | (None, Some(dir)) => dir.clone(),
        (None, None) => bail!("give the run folder: --out RUN (or --resume RUN)"),
    };
    if a.resume.is_none() && out.join(checkpoint::POINTER_FILE).exists() {
        bail!(
            "{} already holds a run: continue it with --resume {0}, or choose another --out",
            out.display()
        );
    }
    if a.checkpoint_every == 0 {
        bail!("--checkpoint-every must be at least 1");
    }
    let (model, resnet, student) = model_of(&a, &out)?;
    let samples = validate(&a.data, model.vocab_size, VIEWS - 1)?;
    let schedule = Schedule::new(samples.len(), a.batch, a.start_epoch, a.seed)?;
    super::prepare_folder(&out)?;
    let engine = a.device.engine()?;
    let page_limit = engine.limits().max_storage_buffer_binding_size as usize / 4;
    let cfg = TrainConfig {
        model,
        resnet,
        batch: a.batch,
        adam: AdamConfig::new(a.lr),
        page_limit: page_limit.min(1 << 28),
        photometric: !a.no_photometric,
    };
    let trainer = Trainer::new(&engine, cfg)?;
    let (done, tracked_at_start) = if a.resume.is_some() {
        let state = checkpoint::load(&engine, &trainer, &out)?;
        let want = run_state(&a, state.step, trainer.config(), &schedule, 0);
        for key in RESUMED_KEYS {
            if state.extra.get(key) != want.extra.get(key) {
                bail!(
                    "the run in {} has {key} {}, this command {}: resume with the run's own settings",
                    out.display(),
                    state.extra.get(key).unwrap_or(&serde_json::Value::Null),
                    want.extra[key]
                );
            }
        }
        let tracked = state.extra.get(checkpoint::TRACKED_AT_START);
        (
            state.step,
            tracked.and_then(serde_json::Value::as_i64).unwrap_or(0),
        )
    } else {
        start_values(&engine, &trainer, &a, student.as_ref())?;
        // The official counters go on from the starting weights' (4 a step).
        let tracked = student.as_ref().and_then(|wf| {
            let mut names = wf.names();
            names.sort();
            names
                .iter()
                .find(|n| n.ends_with(".num_batches_tracked"))
                .and_then(|n| wf.int64_scalar(n))
        });
        (0, tracked.unwrap_or(0))
    };
    if done >= a.steps {
        eprintln!(
            "the run in {} has done {done} of {} steps already",
            out.display(),
            a.steps
        );
        return Ok(ExitCode::SUCCESS);
    }
    if signal.is_set() {
        eprintln!(
            "{}: stopped before the first step",
            signal.received().unwrap_or("signal")
        );
        return Ok(ExitCode::from(signal.exit_code()));
    }
    let run = Run {
        a: &a,
        out: &out,
        engine: &engine,
        trainer: &trainer,
        schedule: &schedule,
        samples: &samples,
        signal: &signal,
        tracked_at_start,
    };
    let mut report = Report::open(&out, done, a.steps, schedule.steps_per_epoch(), a.batch)?;
    let result = run.steps(done, &mut report);
    // The training's own error comes first; the curve's, if any, after it.
    let drawn = report.finish();
    result?;
    drawn?;
    Ok(if signal.is_set() {
        ExitCode::from(signal.exit_code())
    } else {
        ExitCode::SUCCESS
    })
}

/// A run's steps with what they read.
struct Run<'a> {
    a: &'a TrainArgs,
    out: &'a std::path::Path,
    engine: &'a Engine,
    trainer: &'a Trainer,
    schedule: &'a Schedule,
    samples: &'a [dsup_wgpu::train::data::Sample],
    signal: &'a Signal,
    /// The starting weights' BatchNorm step counter.
    tracked_at_start: i64,
}

impl Run<'_> {
    fn save(&self, step: u64) -> anyhow::Result<()> {
        let state = run_state(
            self.a,
            step,
            self.trainer.config(),
            self.schedule,
            self.tracked_at_start,
        );
        checkpoint::save(self.engine, self.trainer, self.out, &state)?;
        Ok(())
    }

    fn read(&self, step: u64) -> anyhow::Result<Vec<HostSample>> {
        let n = self.trainer.config().model.vocab_size;
        self.schedule
            .batch_of(step)
            .into_iter()
            .map(|i| read_sample(&self.samples[i], n).map_err(anyhow::Error::from))
            .collect()
    }

    /// Steps `done + 1 ..= --steps`. A sample that cannot be read stops the run after saving
    /// the steps finished since the last checkpoint; a non-finite loss stops it without saving.
    fn steps(&self, done: u64, report: &mut Report) -> anyhow::Result<()> {
        let (a, engine, trainer) = (self.a, self.engine, self.trainer);
        let mut feed = StepFeed::new(engine, trainer)?;
        let mut saved = done;
        std::thread::scope(|s| -> anyhow::Result<()> {
            // The next step's samples decode while this one runs.
            let mut next = Some(s.spawn(move || self.read(done + 1)));
            for step in done + 1..=a.steps {
                let batch = next
                    .take()
                    .context("no batch read")?
                    .join()
                    .map_err(|_| anyhow::anyhow!("the sample reader panicked"))
                    .and_then(|b| b)
                    .and_then(|batch| {
                        feed.write(engine, trainer, &batch)?;
                        Ok(batch)
                    });
                if let Err(e) = batch {
                    // The step before is whole: keep it.
                    if step - 1 > saved {
                        self.save(step - 1)?;
                        return Err(e.context(format!(
                            "step {step}: the run stops; steps to {} are saved, continue with --resume {} once the data is fixed",
                            step - 1,
                            self.out.display()
                        )));
                    }
                    return Err(e.context(format!("step {step}: the run stops")));
                }
                if step < a.steps {
                    next = Some(s.spawn(move || self.read(step + 1)));
                }
                if !a.no_photometric {
                    trainer.draw_photometric(engine, a.seed, step)?;
                }
                let terms = self.one_step(step)?;
                if step == done + 1 {
                    if let Some(path) = &a.dump_step {
                        dump_step(engine, trainer, &terms, path)?;
                    }
                }
                if !terms.total.is_finite() {
                    let kept = if saved == 0 {
                        "no checkpoint was saved yet".to_string()
                    } else {
                        format!("its last checkpoint (step {saved}) is left as it was")
                    };
                    bail!(
                        "step {step}: the loss is {} ({terms:?}); the run stops, {kept}",
                        terms.total
                    );
                }
                report.step(step, self.schedule.epoch(step), &terms)?;
                let stop = self.signal.is_set();
                if step % a.checkpoint_every == 0 || step == a.steps || stop {
                    self.save(step)?;
                    saved = step;
                }
                if stop && step < a.steps {
                    eprintln!(
                        "\n{}: stopped after step {step}, saved; continue with --resume {}",
                        self.signal.received().unwrap_or("signal"),
                        self.out.display()
                    );
                    break;
                }
            }
            Ok(())
        })
    }

    /// One step, timed dispatch by dispatch when it is the last and --profile asks.
    fn one_step(&self, step: u64) -> anyhow::Result<dsup_wgpu::train::step::LossTerms> {
        let (engine, trainer) = (self.engine, self.trainer);
        let momentum = self.schedule.momentum(step, true);
        if !(self.a.profile && step == self.a.steps) {
            return Ok(trainer.step(engine, step, momentum)?);
        }
        let (terms, timings) = trainer.step_profiled(engine, step, momentum)?;
        let kernels = dsup_wgpu::gpu::group_by_stage(&timings, 1);
        eprintln!(
            "\nstep {step}, every dispatch timed on {}:\n{}",
            engine.adapter_description(),
            dsup_wgpu::gpu::format_table(&kernels, None)
        );
        Ok(terms)
    }
}

/// The student and teacher of a new run: the given files, else fresh models (the teacher its
/// own draw, as the official code builds two models; with a student file and no teacher file,
/// a copy of the student).
fn start_values(
    engine: &Engine,
    trainer: &Trainer,
    a: &TrainArgs,
    student: Option<&WeightFile>,
) -> anyhow::Result<()> {
    let layout = trainer.layout();
    let vocab = match &a.vocab {
        Some(p) if student.is_none() => Some(npy::read_f32(p)?.1),
        _ => None,
    };
    let fresh = |seed: u64| {
        let mut rng = InitRng::new(seed);
        let vocab = vocab.clone();
        move |e: &dsup_wgpu::train::ParamEntry| -> dsup_wgpu::Result<Vec<f32>> {
            if e.name.ends_with(".vocab") {
                if let Some(v) = &vocab {
                    return Ok(v.clone());
                }
            }
            Ok(initial_values(e, layout, &mut rng))
        }
    };
    fn from_file(
        wf: &WeightFile,
    ) -> impl FnMut(&dsup_wgpu::train::ParamEntry) -> dsup_wgpu::Result<Vec<f32>> + '_ {
        move |e| wf.take(&e.name, &e.shape)
    }
    match student {
        Some(wf) => trainer.upload(engine, &trainer.params, from_file(wf))?,
        None => trainer.upload(engine, &trainer.params, fresh(a.seed))?,
    }
    match (&a.teacher, student) {
        (Some(path), _) => {
            let wf = WeightFile::open(path)?;
            let cfg = trainer.config();
            let (model, resnet) =
                from_weights(&wf, Some(trainer.image_size()), Some(cfg.model.top_k))?;
            if model.vocab_size != cfg.model.vocab_size
                || model.d_model != cfg.model.d_model
                || resnet != cfg.resnet
            {
                bail!(
                    "the teacher {} is not the student's model (vocabulary {}, width {}, backbone {:?}; the student's {}, {}, {:?})",
                    path.display(),
                    model.vocab_size,
                    model.d_model,
                    resnet,
                    cfg.model.vocab_size,
                    cfg.model.d_model,
                    cfg.resnet
                );
            }
            trainer.upload(engine, &trainer.teacher, from_file(&wf))?;
        }
        (None, Some(wf)) => trainer.upload(engine, &trainer.teacher, from_file(wf))?,
        (None, None) => trainer.upload(engine, &trainer.teacher, fresh(a.seed ^ 0x7EAC_4E12))?,
    }
    Ok(())
}
