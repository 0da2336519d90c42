//! Running a batch: its images (host frames, a GPU tensor, application textures) and status
//! rows, the frame's dispatches and the readback copy, recorded into one encoder (the
//! planner's own, or the application's), and the [`PendingPlans`] that maps the plans back
//! without blocking. Every batch's commands write everything they read (the status rows come
//! through a copy in the same encoder, not a queue write), so batches recorded from several
//! threads into several encoders plan correctly in whatever order they are submitted.
#![deny(missing_docs)]

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use wgpu::util::DeviceExt;

use super::Planner;
use crate::camera::CameraTextures;
use crate::error::{Error, Result};
use crate::gpu::{encode, Dispatch, GpuTensor, MapState, Profiler};
use crate::model::frame::{EgoStatus, Frame, Plan};

/// Where a batch's images come from.
#[derive(Copy, Clone)]
pub(super) enum Source<'a> {
    /// Host frames, each uploaded to its slot.
    Frames(&'a [Frame]),
    /// A GPU buffer holding the backbone input: `(byte offset, byte count)` to copy.
    Gpu(&'a wgpu::Buffer, (u64, u64)),
    /// Application textures, one frame per slot.
    Textures(&'a [TextureFrame<'a>]),
}

/// One frame whose images are textures on the planner's device.
#[derive(Copy, Clone, Debug)]
pub struct TextureFrame<'a> {
    /// The camera textures.
    pub images: CameraTextures<'a>,
    /// The ego status at the frame.
    pub status: EgoStatus,
}

/// A batch recorded into an application's encoder. Once that encoder is submitted, call
/// [`RecordedPlans::submitted`] to start reading the plans back; dropping it instead gives its
/// readback buffer back (the plans stay readable on the GPU in
/// [`Planner::plans_buffer`]).
#[must_use = "call submitted() once the encoder is on the queue"]
pub struct RecordedPlans<'p> {
    planner: &'p Planner,
    slot: usize,
    frames: usize,
    open: bool,
}

impl<'p> RecordedPlans<'p> {
    /// Frames in the batch.
    pub fn len(&self) -> usize {
        self.frames
    }

    /// Whether the batch has no frames (never: a batch has at least one).
    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// Starts mapping the batch's plans. Call it only after the encoder holding the batch was
    /// submitted: mapping a buffer that an unsubmitted command buffer copies into makes that
    /// submission invalid.
    pub fn submitted(mut self) -> PendingPlans<'p> {
        self.open = false;
        PendingPlans {
            planner: self.planner,
            slot: self.slot,
            frames: self.frames,
            state: self.planner.plan.readback.start_map(self.slot),
            done: false,
        }
    }
}

impl Drop for RecordedPlans<'_> {
    fn drop(&mut self) {
        if self.open {
            self.planner.plan.readback.release(self.slot);
        }
    }
}

/// A submitted batch whose plans are on their way back. Non-blocking: [`PendingPlans::try_plans`]
/// polls once, and `.await` resolves when the map lands (on native backends the device must be
/// polled for that, as for every wgpu map: the application's `device.poll`, or any of
/// these calls). [`PendingPlans::wait`] blocks. Dropping an unread batch waits for its map to
/// land, so that its readback buffer can be reused.
#[must_use = "a submitted batch's plans are read with wait(), try_plans() or .await"]
pub struct PendingPlans<'p> {
    planner: &'p Planner,
    slot: usize,
    frames: usize,
    state: Arc<MapState>,
    done: bool,
}

impl PendingPlans<'_> {
    /// Frames in the batch.
    pub fn len(&self) -> usize {
        self.frames
    }

    /// Whether the batch has no frames (never: a batch has at least one).
    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    fn poll_device(&self) {
        // A failed poll (a lost device) shows up as the map's own error.
        let _ = self.planner.engine.device().poll(wgpu::PollType::Poll);
    }

    /// Whether the plans are back (polls the device once, without blocking).
    pub fn is_ready(&self) -> bool {
        self.poll_device();
        self.state.outcome(None).is_some()
    }

    /// The plans once the GPU is done with the batch, `None` before (polls the device once,
    /// without blocking). After it returned `Some`, the batch is read.
    pub fn try_plans(&mut self) -> Option<Result<Vec<Plan>>> {
        if self.done {
            return Some(Err(Error::Readback("this batch was already read".into())));
        }
        self.poll_device();
        let outcome = self.state.outcome(None)?;
        Some(self.finish(outcome))
    }

    /// Blocks until the GPU is done with the batch and returns its plans, in frame order.
    pub fn wait(mut self) -> Result<Vec<Plan>> {
        if let Some(plans) = self.try_plans() {
            return plans;
        }
        let outcome = self.wait_for_map()?;
        self.finish(outcome)
    }

    /// Polls the device until the batch's map has landed. After a waiting poll the map is
    /// ready, but when another thread's poll collected its callback, that thread runs it a
    /// moment later: so wait for the callback itself, re-polling now and then.
    fn wait_for_map(&self) -> Result<std::result::Result<(), String>> {
        let device = self.planner.engine.device();
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Readback(e.to_string()))?;
        for _ in 0..1000 {
            if let Some(outcome) = self.state.wait_for(std::time::Duration::from_millis(10)) {
                return Ok(outcome);
            }
            let _ = device.poll(wgpu::PollType::Poll);
        }
        Err(Error::Readback(
            "the plans' map did not land within 10 s of the GPU finishing".into(),
        ))
    }

    fn finish(&mut self, outcome: std::result::Result<(), String>) -> Result<Vec<Plan>> {
        self.done = true;
        let readback = &self.planner.plan.readback;
        let plans = match outcome {
            Ok(()) => readback.read_mapped(self.slot, self.frames),
            Err(e) => Err(Error::Readback(e)),
        };
        readback.release(self.slot);
        plans
    }
}

impl Future for PendingPlans<'_> {
    type Output = Result<Vec<Plan>>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let this = self.get_mut();
        if this.done {
            return Poll::Ready(Err(Error::Readback("this batch was already read".into())));
        }
        this.poll_device();
        match this.state.outcome(Some(cx.waker())) {
            Some(outcome) => Poll::Ready(this.finish(outcome)),
            None => Poll::Pending,
        }
    }
}

impl Drop for PendingPlans<'_> {
    fn drop(&mut self) {
        if self.done {
            return;
        }
        let readback = &self.planner.plan.readback;
        if self.state.outcome(None).is_none() {
            let _ = self.wait_for_map();
        }
        if let Some(Ok(())) = self.state.outcome(None) {
            readback.unmap(self.slot);
        }
        readback.release(self.slot);
    }
}

impl Planner {
    /// Uploads and submits up to one batch of frames without waiting for the GPU. At most two
    /// batches may be in flight: a third submit before one of them is read is an error.
    /// Mixed input kinds are fine: each slot runs its own kind's preprocess.
    pub fn submit(&self, frames: &[Frame]) -> Result<PendingPlans<'_>> {
        self.check_count(frames.len())?;
        self.validate_all(frames)?;
        let statuses: Vec<EgoStatus> = frames.iter().map(|f| f.status).collect();
        self.submit_source(Source::Frames(frames), &statuses, None, false)
    }

    /// Records up to one batch of frames whose images are the application's textures into the
    /// application's `encoder`: the crop and resize from the textures, the whole model, the
    /// plans into [`Planner::plans_buffer`] and the copy for the readback. Nothing is
    /// submitted and nothing blocks; submit the encoder, then call
    /// [`RecordedPlans::submitted`]. Textures and statuses are checked first, and whatever
    /// the planner creates for the batch is created inside error scopes before anything is
    /// recorded, so a rejected batch (wrong size, format, usage, a texture of another device)
    /// is an `Err` and leaves the encoder as it was. At most two batches may be recorded and
    /// not yet read back.
    pub fn record(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        frames: &[TextureFrame<'_>],
    ) -> Result<RecordedPlans<'_>> {
        self.check_count(frames.len())?;
        self.validate_textures(frames)?;
        let statuses: Vec<EgoStatus> = frames.iter().map(|f| f.status).collect();
        let recorded = self.claim(frames.len(), false)?;
        let status = self.status_rows(&statuses)?;
        self.plan.inputs.textures()?.record(
            &self.engine,
            encoder,
            &images(frames),
            &self.plan.inputs.input,
        )?;
        self.record_frame(encoder, &status, Vec::new(), None, recorded.slot)?;
        Ok(recorded)
    }

    /// As [`Planner::record`], for frames whose backbone input is already a tensor on the
    /// GPU (`[n, image_height, image_width, 4]`, as [`Planner::plan_gpu_input`] takes it).
    pub fn record_gpu_input(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        input: &GpuTensor,
        statuses: &[EgoStatus],
    ) -> Result<RecordedPlans<'_>> {
        self.check_count(statuses.len())?;
        let (buffer, frame_bytes) = self.gpu_input(input, statuses)?;
        let recorded = self.claim(statuses.len(), false)?;
        let status = self.status_rows(statuses)?;
        let target = self.plan.inputs.input.buffer()?;
        let bytes = statuses.len() as u64 * frame_bytes;
        encoder.copy_buffer_to_buffer(buffer, 0, target, 0, bytes);
        self.record_frame(encoder, &status, Vec::new(), None, recorded.slot)?;
        Ok(recorded)
    }

    pub(super) fn check_count(&self, frames: usize) -> Result<()> {
        if frames == 0 || frames > self.batch {
            return Err(Error::FrameCount {
                given: frames,
                batch: self.batch,
            });
        }
        Ok(())
    }

    /// Checks texture frames (naming the first bad one).
    pub(super) fn validate_textures(&self, frames: &[TextureFrame<'_>]) -> Result<()> {
        for (i, f) in frames.iter().enumerate() {
            self.plan
                .inputs
                .validate_textures(&f.images, self.status_check, &f.status)
                .map_err(|e| Error::Frame {
                    index: i,
                    cause: Box::new(e),
                })?;
        }
        Ok(())
    }

    /// Claims a readback buffer for a batch about to be recorded.
    fn claim(&self, frames: usize, block: bool) -> Result<RecordedPlans<'_>> {
        let slot = self.plan.readback.claim(block)?;
        Ok(RecordedPlans {
            planner: self,
            slot,
            frames,
            open: true,
        })
    }

    /// A buffer holding the batch's status rows (zeros past its frames), copied into the
    /// status tensor by the batch's own commands. Not a `wgpu::util::StagingBelt`: a belt must be
    /// finished before the submit that reads it and recalled after, and a batch recorded into
    /// an application's encoder is submitted when the application says, not the planner.
    fn status_rows(&self, statuses: &[EgoStatus]) -> Result<wgpu::Buffer> {
        let mut rows = vec![0.0f32; self.batch * EgoStatus::FEATURES];
        for (row, s) in rows.chunks_mut(EgoStatus::FEATURES).zip(statuses) {
            row.copy_from_slice(&s.to_features());
        }
        self.engine.checked("creating the status rows", || {
            self.engine
                .device()
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("status rows"),
                    contents: bytemuck::cast_slice(&rows),
                    usage: wgpu::BufferUsages::COPY_SRC,
                })
        })
    }

    /// The status copy, `pre` (preprocessing), the per-frame vocabulary branch if any, the
    /// core and the readback copy into staging buffer `slot`.
    fn record_frame(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        status: &wgpu::Buffer,
        pre: Vec<&Dispatch>,
        profiler: Option<&mut Profiler>,
        slot: usize,
    ) -> Result<()> {
        let plan = &self.plan;
        encoder.copy_buffer_to_buffer(status, 0, plan.inputs.status.buffer()?, 0, status.size());
        let work = pre.into_iter().chain(&plan.frame_vocab).chain(&plan.core);
        encode(&self.engine, encoder, work, profiler)?;
        plan.readback.record(encoder, slot)
    }

    /// One batch through the planner's own encoder and one submit. `block` waits for a free
    /// readback buffer instead of failing (only for callers that hold no pending batch).
    pub(super) fn submit_source(
        &self,
        source: Source<'_>,
        statuses: &[EgoStatus],
        profiler: Option<&mut Profiler>,
        block: bool,
    ) -> Result<PendingPlans<'_>> {
        let recorded = self.claim(statuses.len(), block)?;
        let status = self.status_rows(statuses)?;
        let plan = &self.plan;
        let mut encoder = self
            .engine
            .device()
            .create_command_encoder(&Default::default());
        // The upload lock: host uploads go through queue writes into the per-slot upload
        // buffers, so they are held until the work reading them is on the queue.
        let mut inputs = plan.inputs.lock();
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
            Source::Textures(frames) => {
                plan.inputs.textures()?.record(
                    &self.engine,
                    &mut encoder,
                    &images(frames),
                    &plan.inputs.input,
                )?;
                Vec::new()
            }
        };
        self.record_frame(&mut encoder, &status, pre, profiler, recorded.slot)?;
        self.engine.checked("submitting a batch", || {
            self.engine.queue().submit([encoder.finish()])
        })?;
        drop(inputs);
        Ok(recorded.submitted())
    }
}

fn images<'a>(frames: &[TextureFrame<'a>]) -> Vec<CameraTextures<'a>> {
    frames.iter().map(|f| f.images).collect()
}
