//! The one small readback per batch: where each selection lands in a staging buffer, the
//! copies that put it there, and the plans parsed back out of it. There are
//! [`IN_FLIGHT`] staging buffers, so the next batch can be submitted before the last one is read.

use std::sync::{Condvar, Mutex};

use super::refine::Refinement;
use super::select::Selection;
use crate::error::{Error, Result};
use crate::gpu::{Engine, GpuTensor};
use crate::model::frame::{Candidate, Plan};

/// What is read back, in staging order.
pub(super) struct ReadbackLayout {
    top_idx: Part,
    top_val: Part,
    refine_scores: Part,
    best_idx: Part,
    best_val: Part,
    best_traj: Part,
    staging: [wgpu::Buffer; IN_FLIGHT],
    /// Which staging buffers a submitted batch still has to be read from, and a signal when
    /// one is given back.
    busy: Mutex<[bool; IN_FLIGHT]>,
    freed: Condvar,
    words: u64,
    k: usize,
    pose_floats: usize,
}

/// Batches that may be submitted and not yet read back.
pub const IN_FLIGHT: usize = 2;

/// One tensor's words at `offset` words into the staging buffer.
struct Part {
    tensor: GpuTensor,
    offset: usize,
    words: usize,
}

impl ReadbackLayout {
    /// `k` candidates and `pose_floats` floats of trajectory per frame.
    pub fn new(
        engine: &Engine,
        sel: &Selection,
        refine: &Refinement,
        (k, pose_floats): (usize, usize),
    ) -> Self {
        let mut at = 0;
        let mut part = |t: &GpuTensor| {
            let p = Part {
                tensor: t.clone(),
                offset: at,
                words: t.len(),
            };
            at += t.len();
            p
        };
        let (top_idx, top_val, refine_scores) =
            (part(&sel.top_idx), part(&sel.top_val), part(&refine.scores));
        let (best_idx, best_val, best_traj) = (
            part(&refine.best_idx),
            part(&refine.best_val),
            part(&refine.best_traj),
        );
        let words = at as u64;
        Self {
            k,
            pose_floats,
            top_idx,
            top_val,
            refine_scores,
            best_idx,
            best_val,
            best_traj,
            staging: [(); IN_FLIGHT].map(|_| engine.staging(words * 4)),
            busy: Mutex::new([false; IN_FLIGHT]),
            freed: Condvar::new(),
            words,
        }
    }

    fn parts(&self) -> [&Part; 6] {
        [
            &self.top_idx,
            &self.top_val,
            &self.refine_scores,
            &self.best_idx,
            &self.best_val,
            &self.best_traj,
        ]
    }

    /// The tensors the host reads after a frame.
    pub fn tensors(&self) -> impl Iterator<Item = &GpuTensor> {
        self.parts().into_iter().map(|p| &p.tensor)
    }

    /// Claims a free staging buffer for a batch about to be submitted. With `block`, waits for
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
                return Err(Error::Input(format!(
                    "{IN_FLIGHT} batches are already submitted and not read back; wait for one first"
                )));
            }
            busy = self.freed.wait(busy).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Gives a staging buffer back (after it was read, or when its batch is abandoned: a later
    /// copy into it is queued after the earlier one, so reuse is safe either way).
    pub fn release(&self, slot: usize) {
        let mut busy = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(b) = busy.get_mut(slot) {
            *b = false;
        }
        self.freed.notify_one();
    }

    /// Copies every part into staging buffer `slot`, after the frame's dispatches.
    pub fn record(&self, encoder: &mut wgpu::CommandEncoder, slot: usize) -> Result<()> {
        let staging = &self.staging[slot];
        for p in self.parts() {
            encoder.copy_buffer_to_buffer(
                p.tensor.buffer()?,
                0,
                staging,
                p.offset as u64 * 4,
                p.words as u64 * 4,
            );
        }
        Ok(())
    }

    /// Maps staging buffer `slot` (after its batch was submitted) and parses the plans of the
    /// first `frames` batch slots.
    pub fn read(&self, engine: &Engine, slot: usize, frames: usize) -> Result<Vec<Plan>> {
        let bytes = engine.map_staging(&self.staging[slot], self.words * 4)?;
        let words: Vec<u32> = bytemuck::pod_collect_to_vec(&bytes);
        let slice = |p: &Part, slot: usize, per: usize| {
            let start = p.offset + slot * per;
            &words[start..start + per]
        };
        let f32s = |w: &[u32]| -> Vec<f32> { w.iter().map(|&v| f32::from_bits(v)).collect() };
        let (k, pc) = (self.k, self.pose_floats);
        Ok((0..frames)
            .map(|s| {
                let top_idx = slice(&self.top_idx, s, k);
                let top_val = f32s(slice(&self.top_val, s, k));
                let refine = f32s(slice(&self.refine_scores, s, k));
                let best = (slice(&self.best_idx, s, 1)[0] as usize).min(k - 1);
                Plan {
                    vocab_index: top_idx[best] as usize,
                    score: f32s(slice(&self.best_val, s, 1))[0],
                    trajectory: f32s(slice(&self.best_traj, s, pc))
                        .chunks(3)
                        .map(|c| [c[0], c[1], c[2]])
                        .collect(),
                    top_k: (0..k)
                        .map(|i| Candidate {
                            vocab_index: top_idx[i] as usize,
                            stage1_score: top_val[i],
                            refinement_score: refine[i],
                        })
                        .collect(),
                }
            })
            .collect())
    }
}
