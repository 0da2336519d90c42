//! The training losses with their gradients: a metric head's weighted binary cross-entropy
//! with logits (with the soft labels toward the teacher and `three_to_two_classes` built in),
//! the imitation cross-entropy against a softmax of target logits (over the vocabulary, or over
//! the refinement's candidates), and the fixed-order sum that turns their partial sums into a
//! loss term.

use super::{bit, groups, require, require_len, to_u32, with_flags};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const BCE: Kernel = Kernel {
    name: "bce_logits",
    source: concat!(
        include_str!("../../shaders/bce_logits.wgsl"),
        include_str!("../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<BceParams>(),
    host: &[
        ("FLAG_TEACHER", FLAG_TEACHER),
        ("FLAG_THREE_TO_TWO", FLAG_THREE_TO_TWO),
        ("FLAG_ACCUMULATE", FLAG_ACCUMULATE),
    ],
    spec: &[],
};

pub(crate) const SOFT_CE: Kernel = Kernel {
    name: "soft_ce",
    source: concat!(
        include_str!("../../shaders/soft_ce.wgsl"),
        include_str!("../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<SoftCeParams>(),
    host: &[
        ("FLAG_INDEXED", FLAG_INDEXED),
        ("FLAG_ACCUMULATE", FLAG_ACCUMULATE),
    ],
    spec: &[],
};

pub(crate) const REDUCE_SUM: Kernel = Kernel {
    name: "reduce_sum",
    source: include_str!("../../shaders/reduce_sum.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<ReduceParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const IMITATION_TARGETS: Kernel = Kernel {
    name: "imitation_targets",
    source: concat!(
        include_str!("../../shaders/imitation_targets.wgsl"),
        include_str!("../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<TargetParams>(),
    host: &[("FLAG_TEACHER", FLAG_TEACHER)],
    spec: &[],
};

const FLAG_TEACHER: u32 = 1;
const FLAG_THREE_TO_TWO: u32 = 2;
const FLAG_INDEXED: u32 = 1;
const FLAG_ACCUMULATE: u32 = 4;
/// Invocations per workgroup of the loss kernels (their shaders' `WG`).
pub const LOSS_WG: usize = 256;

/// A metric head's loss: `weight * mean_i BCE(logits_i, target_i)` over `count` logits, and
/// `d loss / d logits`.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct BceLoss {
    /// Logits (and targets) of the head, all batch rows together.
    pub count: usize,
    /// The head's loss weight.
    pub weight: f32,
    /// With a teacher: the soft label's largest move toward the teacher's probability
    /// (the official 0.15).
    pub shift: f32,
    /// Targets of exactly 0.5 count as 0 (the collision and driving-direction heads).
    pub three_to_two: bool,
    /// Where the head's partial sums go in `partials` ([`BceLoss::partials`] of them).
    pub partial_offset: usize,
    /// Where logit `i` is in the logits (and the teacher's): rows of the batch apart. The
    /// targets and the gradient are packed.
    pub logits: LogitsView,
    /// Where the head's targets start in `targets` (one metric's rows of `[metrics, batch, n]`
    /// labels).
    pub targets_offset: usize,
    /// Add the gradient to `grad` instead of replacing it.
    pub accumulate: bool,
}

/// Where the logits of a head sit among others: `row_len` per batch row, rows `row_stride`
/// floats apart from `offset` on (one head's row of `[batch, heads, n]` logits).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct LogitsView {
    /// First float of the first row.
    pub offset: usize,
    /// Logits per row.
    pub row_len: usize,
    /// Floats between rows.
    pub row_stride: usize,
}

impl LogitsView {
    /// `count` packed logits.
    pub fn packed(count: usize) -> Self {
        Self {
            offset: 0,
            row_len: count,
            row_stride: count,
        }
    }

    /// Floats a tensor needs to hold `count` logits so viewed.
    pub fn extent(&self, count: usize) -> usize {
        let rows = count.div_ceil(self.row_len.max(1));
        self.offset + (rows.max(1) - 1) * self.row_stride + self.row_len
    }
}

/// The tensors of a [`BceLoss`].
#[derive(Copy, Clone)]
pub struct BceIo<'a> {
    /// The student's logits.
    pub logits: &'a GpuTensor,
    /// The labels, one per logit.
    pub targets: &'a GpuTensor,
    /// The teacher's logits for soft labels; `None` for hard labels.
    pub teacher: Option<&'a GpuTensor>,
    /// Receives the gradient, one per logit.
    pub grad: &'a GpuTensor,
    /// Receives the weighted partial sums of the loss.
    pub partials: &'a GpuTensor,
}

impl BceLoss {
    /// The partial sums the head writes (one per workgroup).
    pub fn partials(&self) -> usize {
        self.count.div_ceil(LOSS_WG)
    }

    /// Checks the tensors and records the dispatch.
    pub fn build(&self, engine: &Engine, io: BceIo<'_>) -> Result<Dispatch> {
        let what = "bce loss";
        require(self.count > 0, what, || "no logits".into())?;
        require(self.weight.is_finite() && self.shift >= 0.0, what, || {
            format!("weight {} and shift {}", self.weight, self.shift)
        })?;
        let view = self.logits;
        require(
            view.row_len > 0 && view.row_stride >= view.row_len,
            what,
            || format!("logits view {view:?}"),
        )?;
        require_len("bce logits", io.logits, view.extent(self.count))?;
        require_len("bce targets", io.targets, self.targets_offset + self.count)?;
        if let Some(t) = io.teacher {
            require_len("bce teacher logits", t, view.extent(self.count))?;
        }
        require_len("bce gradient", io.grad, self.count)?;
        require_len(
            "bce partials",
            io.partials,
            self.partial_offset + self.partials(),
        )?;
        let flags = bit(io.teacher.is_some(), FLAG_TEACHER)
            | bit(self.three_to_two, FLAG_THREE_TO_TWO)
            | bit(self.accumulate, FLAG_ACCUMULATE);
        let params = BceParams {
            count: to_u32(what, self.count)?,
            flags,
            partial_offset: to_u32(what, self.partial_offset)?,
            logits_offset: to_u32(what, view.offset)?,
            scale: self.weight / self.count as f32,
            shift: self.shift,
            row_len: to_u32(what, view.row_len)?,
            row_stride: to_u32(what, view.row_stride)?,
            targets_offset: to_u32(what, self.targets_offset)?,
            _pad: [0; 3],
        };
        engine.dispatch(DispatchDesc {
            kernel: &BCE,
            spec: with_flags(engine, &BCE, Spec::new(), flags),
            params: bytemuck::bytes_of(&params),
            // Without a teacher the binding still needs a buffer: the targets, already read.
            tensors: &[
                io.logits,
                io.targets,
                io.teacher.unwrap_or(io.targets),
                io.grad,
                io.partials,
            ],
            groups: grid_2d(groups(what, self.count, LOSS_WG)?),
            flops: (self.count * 12) as f64,
        })
    }
}

/// The imitation loss: `weight * mean_rows CE(logits_row, softmax(target logits_row))` over
/// `rows` rows of `n` candidates, and `d loss / d logits`.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct SoftCrossEntropy {
    /// Rows (samples), one workgroup each.
    pub rows: usize,
    /// Candidates per row.
    pub n: usize,
    /// Target logits per row (the vocabulary's size; `n` unless indexed).
    pub target_n: usize,
    /// The loss weight.
    pub weight: f32,
    /// Where the rows' weighted losses go in `partials` (`rows` of them).
    pub partial_offset: usize,
    /// Where row 0's logits start in `logits`.
    pub logits_offset: usize,
    /// Floats between rows of the logits (`n` when packed); the gradient is packed.
    pub logits_stride: usize,
    /// Add the gradient to `grad` instead of replacing it.
    pub accumulate: bool,
}

/// The tensors of a [`SoftCrossEntropy`].
#[derive(Copy, Clone)]
pub struct SoftCrossEntropyIo<'a> {
    /// `[rows, n]` logits.
    pub logits: &'a GpuTensor,
    /// `[rows, target_n]` target logits, each row's largest 0.
    pub target_logits: &'a GpuTensor,
    /// `[rows, n]` u32: which target logit each candidate takes; `None`: candidate j takes j.
    pub indices: Option<&'a GpuTensor>,
    /// Receives `[rows, n]` gradients.
    pub grad: &'a GpuTensor,
    /// Receives the rows' weighted losses.
    pub partials: &'a GpuTensor,
}

impl SoftCrossEntropy {
    /// Checks the tensors and records the dispatch.
    pub fn build(&self, engine: &Engine, io: SoftCrossEntropyIo<'_>) -> Result<Dispatch> {
        let what = "soft cross-entropy";
        let (rows, n) = (self.rows, self.n);
        require(rows > 0 && n > 0, what, || "no candidates".into())?;
        require(io.indices.is_some() || self.target_n == n, what, || {
            format!("{} target logits per row for {n} candidates", self.target_n)
        })?;
        require(self.logits_stride >= n, what, || {
            format!("logits rows {} apart, shorter than {n}", self.logits_stride)
        })?;
        require_len(
            "soft cross-entropy logits",
            io.logits,
            self.logits_offset + (rows - 1) * self.logits_stride + n,
        )?;
        require_len(
            "soft cross-entropy target logits",
            io.target_logits,
            rows * self.target_n,
        )?;
        if let Some(idx) = io.indices {
            require_len("soft cross-entropy indices", idx, rows * n)?;
        }
        require_len("soft cross-entropy gradient", io.grad, rows * n)?;
        require_len(
            "soft cross-entropy partials",
            io.partials,
            self.partial_offset + rows,
        )?;
        let flags = bit(io.indices.is_some(), FLAG_INDEXED) | bit(self.accumulate, FLAG_ACCUMULATE);
        let params = SoftCeParams {
            n: to_u32(what, n)?,
            flags,
            partial_offset: to_u32(what, self.partial_offset)?,
            target_n: to_u32(what, self.target_n)?,
            scale: self.weight / rows as f32,
            logits_offset: to_u32(what, self.logits_offset)?,
            logits_stride: to_u32(what, self.logits_stride)?,
            _pad: 0,
        };
        engine.dispatch(DispatchDesc {
            kernel: &SOFT_CE,
            spec: with_flags(engine, &SOFT_CE, Spec::new(), flags),
            params: bytemuck::bytes_of(&params),
            tensors: &[
                io.logits,
                io.target_logits,
                // Without indices the binding still needs a buffer: the target logits.
                io.indices.unwrap_or(io.target_logits),
                io.grad,
                io.partials,
            ],
            groups: grid_2d(to_u32(what, rows)?),
            flops: (rows * n * 20) as f64,
        })
    }
}

/// The imitation loss's target logits: `-sum over the 8 sampled poses (4, 9, ..., 39) and x,
/// y, heading of (vocab - g)² / sigma` for every vocabulary entry and batch item, `g` the
/// item's ground truth, or with a teacher the ground truth moved toward the teacher's plan by
/// at most `shift` per coordinate (the official soft label).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct ImitationTargets {
    /// Vocabulary entries.
    pub n: usize,
    /// Poses per vocabulary entry (40: 10 Hz over 4 s), of which every fifth from the fifth
    /// is compared.
    pub poses: usize,
    /// Batch items.
    pub batch: usize,
    /// The official sigma (0.5).
    pub sigma: f32,
    /// With a teacher: the largest move toward its plan (the official 1.0).
    pub shift: f32,
    /// Where the vocabulary `[n, poses, 3]` starts in its buffer (a parameter page).
    pub vocab_offset: usize,
}

/// The tensors of [`ImitationTargets`].
#[derive(Copy, Clone)]
pub struct ImitationTargetsIo<'a> {
    /// The buffer holding the vocabulary.
    pub vocab: &'a GpuTensor,
    /// `[batch, 8, 3]` ground-truth poses.
    pub ground_truth: &'a GpuTensor,
    /// `[batch]` u32: the teacher's chosen vocabulary entry, for soft targets.
    pub teacher: Option<&'a GpuTensor>,
    /// Receives `[batch, n]` target logits.
    pub logits: &'a GpuTensor,
}

impl ImitationTargets {
    /// Checks the tensors and records the dispatch.
    pub fn build(&self, engine: &Engine, io: ImitationTargetsIo<'_>) -> Result<Dispatch> {
        let what = "imitation targets";
        require(
            self.n > 0 && self.batch > 0 && self.poses >= 40,
            what,
            || {
                format!(
                    "{} entries of {} poses for {} items: 8 sampled poses need 40",
                    self.n, self.poses, self.batch
                )
            },
        )?;
        require(self.sigma > 0.0 && self.shift >= 0.0, what, || {
            format!("sigma {} and shift {}", self.sigma, self.shift)
        })?;
        require_len(
            "imitation vocabulary",
            io.vocab,
            self.vocab_offset + self.n * self.poses * 3,
        )?;
        require_len("imitation ground truth", io.ground_truth, self.batch * 24)?;
        if let Some(t) = io.teacher {
            require_len("imitation teacher plans", t, self.batch)?;
        }
        require_len("imitation target logits", io.logits, self.batch * self.n)?;
        let flags = bit(io.teacher.is_some(), FLAG_TEACHER);
        let params = TargetParams {
            n: to_u32(what, self.n)?,
            batch: to_u32(what, self.batch)?,
            poses: to_u32(what, self.poses)?,
            flags,
            inv_sigma: 1.0 / self.sigma,
            shift: self.shift,
            vocab_offset: to_u32(what, self.vocab_offset)?,
            _pad: 0,
        };
        engine.dispatch(DispatchDesc {
            kernel: &IMITATION_TARGETS,
            spec: with_flags(engine, &IMITATION_TARGETS, Spec::new(), flags),
            params: bytemuck::bytes_of(&params),
            // Without a teacher the binding still needs a buffer: the ground truth.
            tensors: &[
                io.vocab,
                io.ground_truth,
                io.teacher.unwrap_or(io.ground_truth),
                io.logits,
            ],
            groups: grid_2d(groups(what, self.batch * self.n, 64)?),
            flops: (self.batch * self.n * 72) as f64,
        })
    }
}

/// `out[slot] = values[0] + ... + values[len - 1]`, in a fixed order.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ReduceSum {
    /// Values summed.
    pub len: usize,
    /// Where the sum goes in `out`.
    pub slot: usize,
}

impl ReduceSum {
    /// Checks the tensors and records the dispatch.
    pub fn build(&self, engine: &Engine, values: &GpuTensor, out: &GpuTensor) -> Result<Dispatch> {
        let what = "reduce sum";
        require_len("reduce sum values", values, self.len)?;
        require_len("reduce sum output", out, self.slot + 1)?;
        let params = ReduceParams {
            len: to_u32(what, self.len)?,
            slot: to_u32(what, self.slot)?,
            _pad: [0; 2],
        };
        engine.dispatch(DispatchDesc {
            kernel: &REDUCE_SUM,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[values, out],
            groups: [1, 1, 1],
            flops: self.len as f64,
        })
    }
}

uniform! {
    struct BceParams {
        count: u32,
        flags: u32,
        partial_offset: u32,
        logits_offset: u32,
        scale: f32,
        shift: f32,
        row_len: u32,
        row_stride: u32,
        targets_offset: u32,
        _pad: [u32; 3],
    }
}

uniform! {
    struct SoftCeParams {
        n: u32,
        flags: u32,
        partial_offset: u32,
        target_n: u32,
        scale: f32,
        logits_offset: u32,
        logits_stride: u32,
        _pad: u32,
    }
}

uniform! {
    struct ReduceParams {
        len: u32,
        slot: u32,
        _pad: [u32; 2],
    }
}

uniform! {
    struct TargetParams {
        n: u32,
        batch: u32,
        poses: u32,
        flags: u32,
        inv_sigma: f32,
        shift: f32,
        vocab_offset: u32,
        _pad: u32,
    }
}
