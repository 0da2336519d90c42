//! What a model load is doing, for a progress display that polls it from another thread: the
//! load itself runs on the caller's thread and reports nothing through callbacks.

use std::sync::atomic::{AtomicU8, Ordering};

/// The steps of [`crate::Planner::load`], in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LoadStep {
    /// Reading the weight file and uploading it to the device.
    Weights,
    /// Timing tile candidates on the adapter (`AutotuneMode::Measure` only).
    Tiles,
    /// Building the pipelines and buffers, then running the input-independent vocabulary branch
    /// (on a driver that compiles at first dispatch, its kernels compile here).
    Pipelines,
}

impl LoadStep {
    /// A few words for a progress line.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Weights => "reading and uploading weights",
            Self::Tiles => "measuring tiles",
            Self::Pipelines => "building pipelines",
        }
    }

    const ALL: [Self; 3] = [Self::Weights, Self::Tiles, Self::Pipelines];
}

/// A snapshot of an engine's load: [`crate::gpu::Engine::load_progress`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoadProgress {
    /// The step in progress; `None` when no load runs.
    pub step: Option<LoadStep>,
    /// Pipelines this engine has built so far (each compiled once by the driver).
    pub pipelines: usize,
}

/// The step in progress, shared between the loading thread and any reader.
#[derive(Debug, Default)]
pub(crate) struct StepCell(AtomicU8);

impl StepCell {
    pub fn set(&self, step: Option<LoadStep>) {
        let code = step.map_or(0, |s| {
            1 + LoadStep::ALL.iter().position(|&x| x == s).unwrap_or(0)
        });
        self.0.store(code as u8, Ordering::Relaxed);
    }

    pub fn get(&self) -> Option<LoadStep> {
        let code = self.0.load(Ordering::Relaxed) as usize;
        code.checked_sub(1)
            .and_then(|i| LoadStep::ALL.get(i).copied())
    }
}

/// Clears the step when a load ends, by success, error or panic.
pub(crate) struct StepGuard<'a>(pub &'a StepCell);

impl Drop for StepGuard<'_> {
    fn drop(&mut self) {
        self.0.set(None);
    }
}
