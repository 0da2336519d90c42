//! Running a batch: uploads, one encoder, one submit, and a [`PendingPlans`] that reads the
//! plans back when asked. Two batches may be in flight, so a caller can decode and submit the
//! next batch while the last one runs.

use super::Planner;
use crate::error::{Error, Result};
use crate::gpu::{encode, Dispatch, Profiler};
use crate::model::frame::{EgoStatus, Frame, Plan};

/// Where a batch's images come from.
#[derive(Copy, Clone)]
pub(super) enum Source<'a> {
    /// Host frames, each uploaded to its slot.
    Frames(&'a [Frame]),
    /// A GPU buffer holding the backbone input: `(byte offset, byte count)` to copy.
    Gpu(&'a wgpu::Buffer, (u64, u64)),
}

/// A submitted batch. [`PendingPlans::wait`] blocks until the GPU is done and returns its plans;
/// dropping it abandons them.
#[must_use = "a submitted batch's plans are read with wait()"]
pub struct PendingPlans<'p> {
    planner: &'p Planner,
    slot: usize,
    frames: usize,
    read: bool,
}

impl PendingPlans<'_> {
    /// Frames in the batch.
    pub fn len(&self) -> usize {
        self.frames
    }

    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// Waits for the batch and reads its plans, in frame order.
    pub fn wait(mut self) -> Result<Vec<Plan>> {
        let readback = &self.planner.plan.readback;
        let plans = readback.read(&self.planner.engine, self.slot, self.frames);
        readback.release(self.slot);
        self.read = true;
        plans
    }
}

impl Drop for PendingPlans<'_> {
    fn drop(&mut self) {
        if !self.read {
            self.planner.plan.readback.release(self.slot);
        }
    }
}

impl Planner {
    /// Uploads and submits up to one batch of frames without waiting for the GPU. At most two
    /// batches may be in flight: a third submit before one of them is waited for is an error.
    /// Mixed input kinds are fine: each slot runs its own kind's preprocess.
    pub fn submit(&self, frames: &[Frame]) -> Result<PendingPlans<'_>> {
        if frames.is_empty() || frames.len() > self.batch {
            return Err(Error::Input(format!(
                "{} frames submitted; a batch takes 1 to {}",
                frames.len(),
                self.batch
            )));
        }
        self.validate_all(frames)?;
        let statuses = frames.iter().map(|f| f.status).collect();
        self.submit_source(Source::Frames(frames), statuses, None, false)
    }

    /// One batch: uploads, one encoder (preprocessing or the GPU input copy, the frame, the
    /// readback copies), one submit. `block` waits for a free readback buffer instead of failing
    /// (only for callers that hold no pending batch).
    pub(super) fn submit_source(
        &self,
        source: Source<'_>,
        statuses: Vec<EgoStatus>,
        profiler: Option<&mut Profiler>,
        block: bool,
    ) -> Result<PendingPlans<'_>> {
        let mut status = vec![0.0f32; self.batch * EgoStatus::FEATURES];
        for (slot, s) in status.chunks_mut(EgoStatus::FEATURES).zip(&statuses) {
            slot.copy_from_slice(&s.to_features());
        }
        let plan = &self.plan;
        let slot = plan.readback.claim(block)?;
        let pending = PendingPlans {
            planner: self,
            slot,
            frames: statuses.len(),
            read: false,
        };
        // The run lock, until the work is on the queue (a later run's uploads and writes are
        // ordered after it there).
        let mut inputs = plan.inputs.lock();
        let mut encoder = self
            .engine
            .device()
            .create_command_encoder(&Default::default());
        let pre: Vec<&Dispatch> = match source {
            Source::Frames(frames) => {
                for (slot, frame) in frames.iter().enumerate() {
                    inputs.upload(&self.engine, slot, frame)?;
                }
                inputs.dispatches(frames)
            }
            Source::Gpu(buffer, (offset, size)) => {
                let target = plan.inputs.input.buffer()?;
                encoder.copy_buffer_to_buffer(buffer, offset, target, 0, size);
                Vec::new()
            }
        };
        self.engine
            .write(&plan.inputs.status, 0, bytemuck::cast_slice(&status))?;
        let work = pre.into_iter().chain(&plan.frame_vocab).chain(&plan.core);
        encode(&self.engine, &mut encoder, work, profiler)?;
        plan.readback.record(&mut encoder, slot)?;
        self.engine.queue().submit([encoder.finish()]);
        Ok(pending)
    }
}
