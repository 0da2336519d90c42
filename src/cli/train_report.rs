//! What `train` tells: a progress line on a terminal (epoch, step, each loss term, samples/s,
//! time left), every step's terms in `RUN/log.jsonl`, the loss curve in `RUN/loss.png` at the
//! end, and `--dump-step`'s file of the first step's terms and gradients.

use std::collections::HashMap;
use std::io::{BufRead, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use dsup_wgpu::files::write_atomically;
use dsup_wgpu::train::checkpoint::{serialize, NamedTensor};
use dsup_wgpu::train::curve;
use dsup_wgpu::train::step::{LossTerms, Trainer};
use dsup_wgpu::Engine;

/// Every step's terms, one JSON object per line.
pub const LOG_FILE: &str = "log.jsonl";
/// The loss curve drawn at the end.
pub const CURVE_FILE: &str = "loss.png";

fn as_row(t: &LossTerms) -> [f32; 6] {
    [
        t.total,
        t.first_ori,
        t.first_aug,
        t.soft,
        t.refine_ori,
        t.refine_aug,
    ]
}

pub struct Report {
    dir: PathBuf,
    log: std::fs::File,
    history: Vec<(u64, [f32; 6])>,
    terminal: bool,
    started: Instant,
    first: u64,
    ran: u64,
    steps: u64,
    steps_per_epoch: u64,
    batch: usize,
}

impl Report {
    /// Opens the run's log, keeping the lines of the `done` steps a checkpoint holds (a run
    /// killed after its last save logged steps it will run again).
    pub fn open(
        dir: &Path,
        done: u64,
        steps: u64,
        steps_per_epoch: u64,
        batch: usize,
    ) -> anyhow::Result<Self> {
        let path = dir.join(LOG_FILE);
        let mut history = Vec::new();
        let mut kept = String::new();
        if done > 0 {
            if let Ok(file) = std::fs::File::open(&path) {
                for line in std::io::BufReader::new(file).lines() {
                    let line = line.with_context(|| format!("cannot read {}", path.display()))?;
                    let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else {
                        continue;
                    };
                    let Some(step) = v.get("step").and_then(serde_json::Value::as_u64) else {
                        continue;
                    };
                    if step > done {
                        continue;
                    }
                    let term = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
                    let row = curve::SERIES.map(|(k, _)| term(k).unwrap_or(f64::NAN) as f32);
                    history.push((step, row));
                    kept.push_str(&line);
                    kept.push('\n');
                }
            }
        }
        write_atomically(&path, kept.as_bytes())?;
        let log = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            log,
            history,
            terminal: std::io::stderr().is_terminal(),
            started: Instant::now(),
            first: done,
            ran: 0,
            steps,
            steps_per_epoch,
            batch,
        })
    }

    /// Logs one step and redraws the progress line.
    pub fn step(&mut self, step: u64, epoch: u64, t: &LossTerms) -> anyhow::Result<()> {
        let secs = self.started.elapsed().as_secs_f64();
        let mut line = serde_json::json!({"step": step, "epoch": epoch});
        for ((name, _), v) in curve::SERIES.iter().zip(as_row(t)) {
            line[*name] = serde_json::json!(v);
        }
        line["seconds"] = serde_json::json!((secs * 1e3).round() / 1e3);
        writeln!(self.log, "{line}").context("cannot write the training log")?;
        self.history.push((step, as_row(t)));
        self.ran += 1;
        let ran = self.ran as f64;
        let rate = ran * self.batch as f64 / secs.max(1e-9);
        let left = (self.steps - step) as f64 * secs / ran.max(1.0);
        let text = format!(
            "epoch {epoch} step {step}/{} ({} of the epoch) loss {:.4} [first {:.4}/{:.4} soft {:.4} refine {:.4}/{:.4}] {rate:.2} samples/s, {} left",
            self.steps,
            (step - 1) % self.steps_per_epoch + 1,
            t.total,
            t.first_ori,
            t.first_aug,
            t.soft,
            t.refine_ori,
            t.refine_aug,
            clock(left),
        );
        if self.terminal {
            let width = 40usize;
            let filled = (step as usize * width) / self.steps.max(1) as usize;
            eprint!(
                "\r\x1b[K[{}{}] {text}",
                "#".repeat(filled),
                ".".repeat(width - filled)
            );
            let _ = std::io::stderr().flush();
        } else if step == self.first + 1 || step.is_multiple_of(50) || step == self.steps {
            eprintln!("{text}");
        }
        Ok(())
    }

    /// Ends the progress line and draws the loss curve of every logged step.
    pub fn finish(&mut self) -> anyhow::Result<()> {
        if self.terminal {
            eprintln!();
        }
        if self.history.is_empty() {
            return Ok(());
        }
        let img = curve::render(&self.history);
        super::save_png(&img, &self.dir.join(CURVE_FILE))?;
        eprintln!(
            "{} steps in {:.1} s; log {}, curve {}",
            self.ran,
            self.started.elapsed().as_secs_f64(),
            self.dir.join(LOG_FILE).display(),
            self.dir.join(CURVE_FILE).display()
        );
        Ok(())
    }
}

fn clock(secs: f64) -> String {
    let s = secs.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Writes the step's loss terms (`loss.total`, `loss.first_ori`, ...) and every trained
/// parameter's gradient (`grad.<official name>`), f32, to `path`.
pub fn dump_step(
    engine: &Engine,
    trainer: &Trainer,
    terms: &LossTerms,
    path: &Path,
) -> anyhow::Result<()> {
    let mut tensors: Vec<NamedTensor> = curve::SERIES
        .iter()
        .zip(as_row(terms))
        .map(|((name, _), v)| (format!("loss.{name}"), vec![1], vec![v]))
        .collect();
    for (e, v) in trainer.download(engine, &trainer.grads)? {
        if e.group.is_trained() {
            tensors.push((format!("grad.{}", e.name), e.shape.clone(), v));
        }
    }
    let meta = HashMap::from([(
        "dsup_wgpu.dump".to_owned(),
        "the first step's loss terms and gradients".to_owned(),
    )]);
    let bytes = serialize(&tensors, meta)?;
    write_atomically(path, &bytes)?;
    Ok(())
}
