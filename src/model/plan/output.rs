//! The plans as they lie on the GPU after a run: one fixed-layout record per batch slot, which
//! an application can bind (to draw the path without a readback) and which the host reads back
//! and parses with the same [`PlanLayout`].
#![deny(missing_docs)]

use crate::error::{Error, Result};
use crate::model::frame::{Candidate, Plan};

/// Where each frame's plan lies in [`Planner::plans_buffer`](super::Planner::plans_buffer), in
/// 32-bit little-endian words. Batch slot `b` starts at word `b * stride`:
///
/// | words | content |
/// |---|---|
/// | 0 | vocabulary index of the selected trajectory (u32) |
/// | 1 | its refinement score (f32) |
/// | 2 | its slot among the candidates (u32) |
/// | 3 | number of candidates `k` (u32) |
/// | 4 .. 4 + 3P | the selected trajectory: `(x, y, heading)` f32 per pose, P poses |
/// | then 3 per candidate | vocabulary index (u32), stage-1 score (f32), refinement score (f32) |
///
/// followed by zeros up to `stride`, a multiple of 4 (a record starts on a 16-byte boundary,
/// so a shader can read it as `vec4`s).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct PlanLayout {
    /// Batch slots in the buffer.
    pub slots: usize,
    /// Words per slot.
    pub stride: usize,
    /// Candidates per frame (the model's top-k).
    pub candidates: usize,
    /// Trajectory floats per frame (3 per pose).
    pub pose_floats: usize,
}

impl PlanLayout {
    /// Word of the selected trajectory's vocabulary index.
    pub const VOCAB_INDEX: usize = 0;
    /// Word of its refinement score.
    pub const SCORE: usize = 1;
    /// Word of its slot among the candidates.
    pub const CANDIDATE_SLOT: usize = 2;
    /// Word of the number of candidates.
    pub const CANDIDATE_COUNT: usize = 3;
    /// First word of the trajectory.
    pub const TRAJECTORY: usize = 4;

    pub(crate) fn new(slots: usize, candidates: usize, pose_floats: usize) -> Self {
        let words = Self::TRAJECTORY + pose_floats + 3 * candidates;
        Self {
            slots,
            stride: words.next_multiple_of(4),
            candidates,
            pose_floats,
        }
    }

    /// Where a record's candidates start.
    pub fn candidates_word(&self) -> usize {
        Self::TRAJECTORY + self.pose_floats
    }

    /// Bytes of the whole buffer.
    pub fn bytes(&self) -> u64 {
        (self.slots * self.stride * 4) as u64
    }

    /// The plans of the first `frames` slots of `words` (a copy of the buffer).
    pub fn parse(&self, words: &[u32], frames: usize) -> Result<Vec<Plan>> {
        if frames > self.slots || words.len() < frames * self.stride {
            return Err(Error::Readback(format!(
                "{} words hold no {frames} plans of {} words (of {} slots)",
                words.len(),
                self.stride,
                self.slots
            )));
        }
        let f32_at = |w: &[u32], i: usize| f32::from_bits(w[i]);
        Ok(words
            .chunks(self.stride)
            .take(frames)
            .map(|w| {
                let trajectory = w[Self::TRAJECTORY..Self::TRAJECTORY + self.pose_floats]
                    .chunks(3)
                    .map(|c| [c[0], c[1], c[2]].map(f32::from_bits))
                    .collect();
                let at = self.candidates_word();
                let top_k = w[at..at + 3 * self.candidates]
                    .chunks(3)
                    .map(|c| Candidate {
                        vocab_index: c[0] as usize,
                        stage1_score: f32::from_bits(c[1]),
                        refinement_score: f32::from_bits(c[2]),
                    })
                    .collect();
                Plan {
                    vocab_index: w[Self::VOCAB_INDEX] as usize,
                    score: f32_at(w, Self::SCORE),
                    trajectory,
                    top_k,
                }
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_parses_back() {
        let layout = PlanLayout::new(2, 2, 6);
        assert_eq!(layout.stride, 16);
        let mut words = vec![0u32; 32];
        let slot = &mut words[16..];
        slot[0] = 77;
        slot[1] = 0.5f32.to_bits();
        slot[2] = 1;
        slot[3] = 2;
        for (i, w) in slot[4..10].iter_mut().enumerate() {
            *w = (i as f32).to_bits();
        }
        slot[10..16].copy_from_slice(&[5, 1f32.to_bits(), 2f32.to_bits(), 77, 0, 3f32.to_bits()]);
        let plans = layout.parse(&words, 2).unwrap();
        assert_eq!(plans[1].vocab_index, 77);
        assert_eq!(plans[1].score, 0.5);
        assert_eq!(plans[1].trajectory, vec![[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]);
        assert_eq!(plans[1].top_k[1].vocab_index, 77);
        assert_eq!(plans[1].top_k[1].refinement_score, 3.0);
        assert!(layout.parse(&words, 3).is_err());
        assert!(layout.parse(&words[..20], 2).is_err());
    }
}
