//! One training step as a program: its dispatches in order, with the host's transfers between
//! them, over intermediates from one arena. Placing the program derives every intermediate's
//! lifetime from that order (the memory planner of `gpu::arena`), so the activations of views
//! run one after the other share buffers, and an activation lives exactly from the forward that
//! writes it to the backward that last reads it.

use crate::error::Error;
use crate::error::Result;
use crate::gpu::{encode, Arena, Dispatch, Engine, GpuTensor, Profiler, Schedule, Step, Timing};

/// A step's work, recorded before any intermediate has memory.
#[derive(Default)]
pub struct Program {
    arena: Arena,
    steps: Vec<Step>,
    dispatches: Vec<Dispatch>,
    /// Bytes of the shared buffers, once placed.
    placed_bytes: Option<u64>,
}

impl Program {
    /// An empty program.
    pub fn new() -> Self {
        Self::default()
    }

    /// The arena the program's intermediates come from.
    pub fn arena(&mut self) -> &mut Arena {
        &mut self.arena
    }

    /// Appends dispatches, run in order after what is there.
    pub fn push(&mut self, dispatches: impl IntoIterator<Item = Dispatch>) {
        for d in dispatches {
            self.steps.push(Step::of(&d));
            self.dispatches.push(d);
        }
    }

    /// Marks the host writing `tensors` at this point (uploads before the dispatches after it).
    pub fn host_writes(&mut self, label: &str, tensors: &[&GpuTensor]) {
        self.steps.push(Step::host_writes(label, tensors));
    }

    /// Marks the host reading `tensors` at this point (they are kept until here).
    pub fn host_reads(&mut self, label: &str, tensors: &[&GpuTensor]) {
        self.steps.push(Step::host_reads(label, tensors));
    }

    /// Gives the intermediates memory: lifetimes from the recorded order, checked by replaying
    /// it over the packing. Returns the bytes of the shared buffers.
    pub fn place(&mut self, engine: &Engine) -> Result<u64> {
        let schedule = Schedule {
            load: Vec::new(),
            frame: std::mem::take(&mut self.steps),
        };
        let plan = std::mem::take(&mut self.arena).place(engine, &schedule)?;
        self.steps = schedule.frame;
        let bytes = plan.buffer_bytes.iter().sum();
        self.placed_bytes = Some(bytes);
        for d in &self.dispatches {
            d.bind(engine)?;
        }
        Ok(bytes)
    }

    /// Bytes of the intermediates' shared buffers, once placed.
    pub fn placed_bytes(&self) -> Option<u64> {
        self.placed_bytes
    }

    /// Every dispatch, in order.
    pub fn dispatches(&self) -> &[Dispatch] {
        &self.dispatches
    }

    /// Runs the whole program once (uploads queued before it land first).
    pub fn run(&self, engine: &Engine) -> Result<()> {
        engine.run(&self.dispatches.iter().collect::<Vec<_>>())
    }

    /// Runs the program once with a timestamp around every dispatch: the dispatches' GPU
    /// times, in order. A query set holds at most 4096 timestamps, so the program runs as
    /// consecutive submissions of at most 2000 dispatches. Fails on an adapter without
    /// timestamp queries.
    pub fn run_profiled(&self, engine: &Engine) -> Result<Vec<Timing>> {
        const PER_SUBMIT: usize = 2000;
        let mut profiler = Profiler::new(engine, PER_SUBMIT as u32)
            .ok_or_else(|| Error::shape("profile", "the adapter has no timestamp queries"))?;
        let mut timings = Vec::with_capacity(self.dispatches.len());
        for chunk in self.dispatches.chunks(PER_SUBMIT) {
            let mut encoder = engine.device().create_command_encoder(&Default::default());
            encode(engine, &mut encoder, chunk, Some(&mut profiler))?;
            profiler.resolve(&mut encoder);
            engine.queue().submit([encoder.finish()]);
            timings.extend(profiler.finish(engine)?);
        }
        Ok(timings)
    }
}
