//! The plans an application binds and the host reads back: one fixed-layout record per frame
//! (see `model::PlanLayout`), assembled from the selection and refinement outputs.

use super::{require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const KERNEL: Kernel = Kernel {
    name: "plan_output",
    source: include_str!("../../shaders/plan_output.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<Params>(),
    host: &[],
    spec: &[],
};

/// `batch` frames of `k` candidates and `pose_floats` trajectory floats, `stride` words each.
#[derive(Copy, Clone, Debug)]
pub struct PlanOutput {
    /// Frames, one record each.
    pub batch: usize,
    /// Candidates listed in each record (the top-k size).
    pub k: usize,
    /// Floats of the selected trajectory.
    pub pose_floats: usize,
    /// Words between records, at least [`PlanOutput::words`]; the words past the record are zeroed.
    pub stride: usize,
}

/// The selection's and refinement's outputs, and the plan records they become.
#[derive(Copy, Clone)]
pub struct PlanOutputIo<'a> {
    /// `[batch, k]` vocabulary indices of the candidates (u32).
    pub top_idx: &'a GpuTensor,
    /// `[batch, k]` their stage-1 scores.
    pub top_val: &'a GpuTensor,
    /// `[batch, k]` their refinement scores.
    pub refine_scores: &'a GpuTensor,
    /// `[batch]` the winning candidate's slot (u32).
    pub best_idx: &'a GpuTensor,
    /// `[batch]` its refinement score.
    pub best_val: &'a GpuTensor,
    /// `[batch, pose_floats]` its trajectory.
    pub best_traj: &'a GpuTensor,
    /// `[batch, stride]` the records.
    pub plans: &'a GpuTensor,
}

impl PlanOutput {
    /// Words a frame's record needs before padding: the header, the trajectory, the candidates.
    pub fn words(k: usize, pose_floats: usize) -> usize {
        4 + pose_floats + 3 * k
    }

    /// Checks the stride and the tensors' lengths, and records one workgroup per frame writing
    /// its whole `stride`-word record.
    pub fn build(&self, engine: &Engine, io: PlanOutputIo<'_>) -> Result<Dispatch> {
        let what = "plan output";
        let (b, k, pc) = (self.batch, self.k, self.pose_floats);
        require(b > 0 && k > 0, what, || "no frames or no candidates".into())?;
        require(self.stride >= Self::words(k, pc), what, || {
            format!(
                "stride {} is shorter than a record's {} words",
                self.stride,
                Self::words(k, pc)
            )
        })?;
        require_len("plan output top-k indices", io.top_idx, b * k)?;
        require_len("plan output top-k scores", io.top_val, b * k)?;
        require_len("plan output refinement scores", io.refine_scores, b * k)?;
        require_len("plan output best slot", io.best_idx, b)?;
        require_len("plan output best score", io.best_val, b)?;
        require_len("plan output trajectory", io.best_traj, b * pc)?;
        require_len("plan output records", io.plans, b * self.stride)?;
        let params = Params {
            k: to_u32(what, k)?,
            pose_floats: to_u32(what, pc)?,
            stride: to_u32(what, self.stride)?,
            batch: to_u32(what, b)?,
        };
        engine.dispatch(DispatchDesc {
            kernel: &KERNEL,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[
                io.top_idx,
                io.top_val,
                io.refine_scores,
                io.best_idx,
                io.best_val,
                io.best_traj,
                io.plans,
            ],
            groups: [to_u32(what, b)?, 1, 1],
            flops: 0.0,
        })
    }
}

uniform! {
    struct Params {
        k: u32,
        pose_floats: u32,
        stride: u32,
        batch: u32,
    }
}
