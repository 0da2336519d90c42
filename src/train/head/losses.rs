//! One evaluation of a stage's losses: the eight metrics' weighted BCE and the imitation
//! cross-entropy, their gradients, their sum in a fixed order.

use crate::error::Result;
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::loss::{
    BceIo, BceLoss, LogitsView, ReduceSum, SoftCrossEntropy, SoftCrossEntropyIo,
};
use crate::kernels::scoring::LOGIT_ROWS;

/// The heads in the official ModuleDict order, which is also the logits' row order.
pub const HEADS: [&str; LOGIT_ROWS] = [
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "time_to_collision_within_bound",
    "ego_progress",
    "driving_direction_compliance",
    "lane_keeping",
    "traffic_light_compliance",
    "history_comfort",
    "imi",
];
/// The labelled metrics: the heads but the imitation one.
pub const METRICS: usize = 8;
/// The official loss weight of each metric's BCE (`trajectory_pdm_weight`).
const METRIC_WEIGHTS: [f32; METRICS] = [3.0, 3.0, 4.0, 2.0, 1.0, 2.0, 3.0, 1.0];
/// The metrics whose labels of 0.5 count as 0 (`three_to_two_classes`): collisions and
/// driving direction.
const THREE_TO_TWO: [bool; METRICS] = [true, false, false, false, true, false, false, false];
/// The imitation loss's weight (`trajectory_imi_weight`) and sigma.
const IMI_WEIGHT: f32 = 1.0;
pub(super) const SIGMA: f32 = 0.5;
/// The soft labels' largest moves toward the teacher: per trajectory coordinate, per score.
pub const TRAJECTORY_SHIFT: f32 = 1.0;
/// See [`TRAJECTORY_SHIFT`].
pub const SCORE_SHIFT: f32 = 0.15;

/// One evaluation of the nine heads' losses: eight weighted BCEs and the imitation
/// cross-entropy, the gradients into `d_logits` (one `[batch * n]` tensor per head).
#[derive(Copy, Clone)]
pub(super) struct LossSet<'a> {
    pub(super) batch: usize,
    pub(super) n: usize,
    /// `[batch, 9, n]`.
    pub(super) logits: &'a GpuTensor,
    /// `[8, batch, n]`.
    pub(super) labels: &'a GpuTensor,
    /// `[batch, target_n]` imitation target logits.
    pub(super) target_logits: &'a GpuTensor,
    /// The candidates' places among the target logits, and how many those are.
    pub(super) indices: Option<(&'a GpuTensor, usize)>,
    /// The teacher's `[batch, 9, n]` logits, for soft labels.
    pub(super) teacher: Option<&'a GpuTensor>,
    pub(super) scale: f32,
    pub(super) accumulate: bool,
}

impl LossSet<'_> {
    /// The dispatches, their weighted loss summed into `out[slot]` in a fixed order.
    pub(super) fn record(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        d_logits: &[GpuTensor],
        (out, slot): (&GpuTensor, usize),
    ) -> Result<Vec<Dispatch>> {
        let (batch, n) = (self.batch, self.n);
        let count = batch * n;
        let per_metric = count.div_ceil(crate::kernels::loss::LOSS_WG);
        let partials = arena.tensor("loss partials", &[METRICS * per_metric + batch]);
        let mut work = Vec::new();
        for m in 0..METRICS {
            let bce = BceLoss {
                count,
                weight: METRIC_WEIGHTS[m] * self.scale,
                shift: SCORE_SHIFT,
                three_to_two: THREE_TO_TWO[m],
                partial_offset: m * per_metric,
                logits: LogitsView {
                    offset: m * n,
                    row_len: n,
                    row_stride: LOGIT_ROWS * n,
                },
                targets_offset: m * count,
                accumulate: self.accumulate,
            };
            work.push(bce.build(
                engine,
                BceIo {
                    logits: self.logits,
                    targets: self.labels,
                    teacher: self.teacher,
                    grad: &d_logits[m],
                    partials: &partials,
                },
            )?);
        }
        let ce = SoftCrossEntropy {
            rows: batch,
            n,
            target_n: self.indices.map_or(n, |(_, target_n)| target_n),
            weight: IMI_WEIGHT * self.scale,
            partial_offset: METRICS * per_metric,
            logits_offset: METRICS * n,
            logits_stride: LOGIT_ROWS * n,
            accumulate: self.accumulate,
        };
        work.push(ce.build(
            engine,
            SoftCrossEntropyIo {
                logits: self.logits,
                target_logits: self.target_logits,
                indices: self.indices.map(|(idx, _)| idx),
                grad: &d_logits[METRICS],
                partials: &partials,
            },
        )?);
        work.push(
            ReduceSum {
                len: METRICS * per_metric + batch,
                slot,
            }
            .build(engine, &partials, out)?,
        );
        Ok(work)
    }
}
