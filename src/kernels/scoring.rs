//! The combined DriveSuprim score from the nine head logits of every candidate.

use super::{bit, require, require_len, to_u32, with_flags};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const KERNEL: Kernel = Kernel {
    name: "scoring",
    source: concat!(
        include_str!("../../shaders/scoring.wgsl"),
        include_str!("../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<Params>(),
    host: &[("FLAG_STABLE", FLAG_STABLE)],
    spec: &[],
};
const FLAG_STABLE: u32 = 1;

/// Rows of logits per candidate, head-major (`[batch, LOGIT_ROWS, n]`), in the order the shader
/// header lists: NC, DAC, TTC, EP, DDC, LK, TL, HC, IMI.
pub const LOGIT_ROWS: usize = 9;

/// Scores `batch` rows of `n` candidates. `coefficients` are the formula's weights in the order
/// imi, tl, nc, dac, ddc, group, ttc, ep, lk, hc (see the shader header); `stable` takes the
/// log-sum-exp forms instead of the official two-step fp32 logarithms.
#[derive(Copy, Clone, Debug)]
pub struct Score {
    /// Candidates per batch row.
    pub n: usize,
    /// Batch rows (frames) scored.
    pub batch: usize,
    /// Floats between batch rows of the logits (at least `LOGIT_ROWS * n`) and of the scores.
    pub in_batch: usize,
    /// Floats between batch rows of the scores (at least `n`); see `in_batch`.
    pub out_batch: usize,
    /// The formula's ten weights: imi, tl, nc, dac, ddc, group, then the group's ttc, ep, lk, hc.
    pub coefficients: [f32; 10],
    /// Use log-sum-exp forms; the default two-step fp32 logs let an underflowed probability veto
    /// a candidate with -inf, as the official code does.
    pub stable: bool,
}

/// The head logits read and the combined scores written.
#[derive(Copy, Clone)]
pub struct ScoreIo<'a> {
    /// `[batch, LOGIT_ROWS, n]` logits, batch rows `in_batch` floats apart.
    pub logits: &'a GpuTensor,
    /// Receives `n` scores per batch row, batch rows `out_batch` floats apart.
    pub scores: &'a GpuTensor,
}

impl Score {
    /// Most workgroups one batch row's candidates are spread over.
    pub const MAX_PARTS: usize = 16;
    /// Fewest candidates a workgroup scores.
    const MIN_PART: usize = 1024;

    /// How many workgroups score each batch row: one per `Score::MIN_PART` candidates, at
    /// most [`Score::MAX_PARTS`].
    pub fn parts(&self) -> usize {
        (self.n / Self::MIN_PART).clamp(1, Self::MAX_PARTS)
    }

    /// Checks the strides and the tensors' lengths, and records [`Score::parts`] workgroups per
    /// batch row.
    pub fn build(&self, engine: &Engine, io: ScoreIo<'_>) -> Result<Dispatch> {
        let what = "scoring";
        let (n, batch, in_batch, out_batch) = (self.n, self.batch, self.in_batch, self.out_batch);
        require(n > 0 && batch > 0, what, || "no candidates".into())?;
        require(in_batch >= LOGIT_ROWS * n && out_batch >= n, what, || {
            format!("batch strides {in_batch}/{out_batch} too short for {n} candidates")
        })?;
        require_len(
            "scoring logits",
            io.logits,
            (batch - 1) * in_batch + LOGIT_ROWS * n,
        )?;
        require_len("scoring output", io.scores, (batch - 1) * out_batch + n)?;
        let parts = self.parts();
        let part_len = n.div_ceil(parts);
        let [w_imi, w_tl, w_nc, w_dac, w_ddc, w_group, c_ttc, c_ep, c_lk, c_hc] = self.coefficients;
        let params = Params {
            n: to_u32(what, n)?,
            in_batch: to_u32(what, in_batch)?,
            out_batch: to_u32(what, out_batch)?,
            flags: bit(self.stable, FLAG_STABLE),
            neg_inf_bits: f32::NEG_INFINITY.to_bits(),
            part_len: to_u32(what, part_len)?,
            _pad: [0; 2],
            w_imi,
            w_tl,
            w_nc,
            w_dac,
            w_ddc,
            w_group,
            c_ttc,
            c_ep,
            c_lk,
            c_hc,
            _pad_end: [0.0; 2],
        };
        let subgroups = engine.tuning().subgroups;
        engine.dispatch(DispatchDesc {
            kernel: &KERNEL,
            spec: with_flags(
                engine,
                &KERNEL,
                Spec::new().with("SUBGROUPS", subgroups),
                params.flags,
            ),
            params: bytemuck::bytes_of(&params),
            tensors: &[io.logits, io.scores],
            groups: [to_u32(what, parts)?, to_u32(what, batch)?, 1],
            flops: (batch * n * 60) as f64,
        })
    }
}

uniform! {
    struct Params {
        n: u32,
        in_batch: u32,
        out_batch: u32,
        flags: u32,
        neg_inf_bits: u32,
        part_len: u32,
        _pad: [u32; 2],
        w_imi: f32,
        w_tl: f32,
        w_nc: f32,
        w_dac: f32,
        w_ddc: f32,
        w_group: f32,
        c_ttc: f32,
        c_ep: f32,
        c_lk: f32,
        c_hc: f32,
        _pad_end: [f32; 2],
    }
}
