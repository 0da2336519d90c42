//! The one small readback per batch: the plan records (see [`PlanLayout`]) copied into one of
//! [`IN_FLIGHT`] staging buffers, mapped asynchronously once the batch is on the queue, parsed
//! when the map lands. The next batch can be submitted before the last one is read.

use std::sync::{Arc, Condvar, Mutex};

use super::output::PlanLayout;
use crate::error::{Error, Result};
use crate::gpu::{Engine, GpuTensor, MapState};
use crate::model::frame::Plan;

/// Batches that may be submitted and not yet read back.
pub const IN_FLIGHT: usize = 2;

pub(super) struct Readback {
    /// The plan records the last dispatch of a frame writes.
    pub plans: GpuTensor,
    pub layout: PlanLayout,
    staging: [wgpu::Buffer; IN_FLIGHT],
    /// Which staging buffers a recorded batch still has to be read from, and a signal when one
    /// is given back.
    busy: Mutex<[bool; IN_FLIGHT]>,
    freed: Condvar,
}

impl Readback {
    pub fn new(engine: &Engine, plans: GpuTensor, layout: PlanLayout) -> Self {
        Self {
            staging: [(); IN_FLIGHT].map(|_| engine.staging(layout.bytes())),
            plans,
            layout,
            busy: Mutex::new([false; IN_FLIGHT]),
            freed: Condvar::new(),
        }
    }

    /// Claims a free staging buffer for a batch about to be recorded. With `block`, waits for
    /// one to be given back (a caller must not hold a pending batch then: its own could be the
    /// one it waits for); without, fails when all are taken.
    pub fn claim(&self, block: bool) -> Result<usize> {
        let mut busy = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(slot) = busy.iter().position(|b| !b) {
                busy[slot] = true;
                return Ok(slot);
            }
            if !block {
                return Err(Error::Usage(format!(
                    "{IN_FLIGHT} batches are already recorded and not read back; read one first"
                )));
            }
            busy = self.freed.wait(busy).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Gives a staging buffer back (after it was read, or when its batch is abandoned before
    /// its map started: a later copy into it is queued after the earlier one).
    pub fn release(&self, slot: usize) {
        let mut busy = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(b) = busy.get_mut(slot) {
            *b = false;
        }
        self.freed.notify_one();
    }

    /// Copies the plan records into staging buffer `slot`, after the frame's dispatches.
    pub fn record(&self, encoder: &mut wgpu::CommandEncoder, slot: usize) -> Result<()> {
        encoder.copy_buffer_to_buffer(
            self.plans.buffer()?,
            0,
            &self.staging[slot],
            0,
            self.layout.bytes(),
        );
        Ok(())
    }

    /// Starts mapping staging buffer `slot`; its copy must be on the queue already.
    pub fn start_map(&self, slot: usize) -> Arc<MapState> {
        MapState::start(&self.staging[slot].slice(..))
    }

    /// Unmaps staging buffer `slot` without reading it (an abandoned batch).
    pub fn unmap(&self, slot: usize) {
        self.staging[slot].unmap();
    }

    /// The plans of the first `frames` slots from mapped staging buffer `slot`, which is then
    /// unmapped.
    pub fn read_mapped(&self, slot: usize, frames: usize) -> Result<Vec<Plan>> {
        let staging = &self.staging[slot];
        let words: Vec<u32> = {
            let view = staging
                .slice(..)
                .get_mapped_range()
                .map_err(|e| Error::Readback(e.to_string()))?;
            bytemuck::pod_collect_to_vec(&view)
        };
        staging.unmap();
        self.layout.parse(&words, frames)
    }
}
