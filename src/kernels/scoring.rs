//! The combined DriveSuprim score from the nine head logits.

use bytemuck::{Pod, Zeroable};

use super::{require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::{Dispatch, DispatchDesc, Engine, GpuTensor};

const KERNEL: Kernel = Kernel {
    name: "scoring",
    source: include_str!("../../shaders/scoring.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
};

/// Heads in the order of the logits buffer (`[batch, head, n]`), which is also the order of the
/// official state_dict.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Head {
    NoAtFaultCollisions,
    DrivableAreaCompliance,
    TimeToCollision,
    EgoProgress,
    DrivingDirectionCompliance,
    LaneKeeping,
    TrafficLightCompliance,
    HistoryComfort,
    Imitation,
}

impl Head {
    pub const ALL: [Head; 9] = [
        Head::NoAtFaultCollisions,
        Head::DrivableAreaCompliance,
        Head::TimeToCollision,
        Head::EgoProgress,
        Head::DrivingDirectionCompliance,
        Head::LaneKeeping,
        Head::TrafficLightCompliance,
        Head::HistoryComfort,
        Head::Imitation,
    ];

    /// The key of this head in the official `heads` ModuleDict.
    pub fn key(self) -> &'static str {
        match self {
            Head::NoAtFaultCollisions => "no_at_fault_collisions",
            Head::DrivableAreaCompliance => "drivable_area_compliance",
            Head::TimeToCollision => "time_to_collision_within_bound",
            Head::EgoProgress => "ego_progress",
            Head::DrivingDirectionCompliance => "driving_direction_compliance",
            Head::LaneKeeping => "lane_keeping",
            Head::TrafficLightCompliance => "traffic_light_compliance",
            Head::HistoryComfort => "history_comfort",
            Head::Imitation => "imi",
        }
    }
}

/// Coefficients of the score formula; `Default` is the official one.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ScoreWeights {
    pub imi: f32,
    pub tl: f32,
    pub nc: f32,
    pub dac: f32,
    pub ddc: f32,
    pub group: f32,
    pub ttc: f32,
    pub ep: f32,
    pub lk: f32,
    pub hc: f32,
}

impl Default for ScoreWeights {
    fn default() -> Self {
        Self {
            imi: 0.02,
            tl: 0.1,
            nc: 0.5,
            dac: 0.5,
            ddc: 0.3,
            group: 6.0,
            ttc: 5.0,
            ep: 5.0,
            lk: 2.0,
            hc: 1.0,
        }
    }
}

/// How the logarithms are evaluated.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub enum LogMode {
    /// As the official code: probability in fp32, then `log`; an underflow gives -inf.
    #[default]
    Official,
    /// log-sum-exp and -softplus(-x): finite wherever the logits are.
    Stable,
}

/// Scores `batch` rows of `n` candidates. `logits` row `b` starts at `b * in_batch` and holds the
/// nine heads one after the other (`[9, n]`); scores land at `b * out_batch + i`.
#[allow(clippy::too_many_arguments)]
pub fn score(
    engine: &Engine,
    n: usize,
    batch: usize,
    logits: &GpuTensor,
    in_batch: usize,
    scores: &GpuTensor,
    out_batch: usize,
    weights: &ScoreWeights,
    mode: LogMode,
) -> Result<Dispatch> {
    let what = "scoring";
    require(n > 0 && batch > 0, what, || "no candidates".into())?;
    require(in_batch >= 9 * n && out_batch >= n, what, || {
        format!("batch strides {in_batch}/{out_batch} too short for {n} candidates")
    })?;
    require_len("scoring logits", logits, (batch - 1) * in_batch + 9 * n)?;
    require_len("scoring output", scores, (batch - 1) * out_batch + n)?;
    let params = Params {
        n: to_u32(what, n)?,
        in_batch: to_u32(what, in_batch)?,
        out_batch: to_u32(what, out_batch)?,
        flags: u32::from(mode == LogMode::Stable),
        neg_inf_bits: f32::NEG_INFINITY.to_bits(),
        _pad: [0; 3],
        w: [
            weights.imi,
            weights.tl,
            weights.nc,
            weights.dac,
            weights.ddc,
            weights.group,
            weights.ttc,
            weights.ep,
            weights.lk,
            weights.hc,
            0.0,
            0.0,
        ],
    };
    engine.dispatch(DispatchDesc {
        kernel: &KERNEL,
        spec: Spec::new(),
        params: bytemuck::bytes_of(&params),
        tensors: &[logits, scores],
        groups: [to_u32(what, batch)?, 1, 1],
        flops: (batch * n * 60) as f64,
    })
}

#[repr(C)]
#[derive(Copy, Clone, Pod, Zeroable)]
struct Params {
    n: u32,
    in_batch: u32,
    out_batch: u32,
    flags: u32,
    neg_inf_bits: u32,
    _pad: [u32; 3],
    w: [f32; 12],
}
