//! The nine scoring heads, with their first Linear layers fused into one GEMM.
//!
//! Each head ends in an `ffn -> 1` layer. Where the texture GEMM runs, those layers are fused
//! into the GEMMs before them: each GEMM tile also dots its finished outputs with the last
//! layer's weights (`Matmul::build_with_row_partials`), and a small kernel adds a head's partials
//! ([`PartialSums`]). On lavapipe the separate `ffn -> 1` GEMVs took 0.5 s of a full-size frame:
//! one output column leaves seven of eight lanes of every texel fetch without work.

use crate::error::Result;
use crate::gpu::{Dispatch, Engine, GpuTensor, TensorAllocator};
use crate::kernels::matmul::{Matmul, RowPartials, Tiles};
use crate::kernels::partial_sums::PartialSums;
use crate::kernels::scoring::Head;
use crate::model::layers::{part, Linear};
use crate::model::weights::WeightFile;

pub struct Heads {
    /// `[9 * ffn, d]`: every head's first layer, in [`Head::ALL`] order.
    first: Linear,
    /// The imitation head's middle layer `[ffn, ffn]`.
    imi_mid: Linear,
    /// Each head's last layer `[1, ffn]`, for the unfused path.
    last: Vec<Linear>,
    /// The last layers as one weight per column of `first`'s output (zero under the imitation
    /// head, whose last layer follows `imi_mid`), and their biases, for the fused path.
    logit_weight: GpuTensor,
    logit_bias: GpuTensor,
    imi_logit_weight: GpuTensor,
    imi_logit_bias: GpuTensor,
    pub ffn: usize,
}

pub struct HeadScratch {
    hidden: GpuTensor,
    imi_hidden: GpuTensor,
    /// Row partials of the two GEMMs (one element when the heads are not fused).
    partials: GpuTensor,
    imi_partials: GpuTensor,
}

/// The fused path's fixed tiles and the partial layouts they give.
#[derive(Copy, Clone)]
struct Fused {
    first: (Tiles, RowPartials),
    imi: (Tiles, RowPartials),
}

const IMI: usize = Head::ALL.len() - 1;

impl Heads {
    pub fn load(engine: &Engine, wf: &WeightFile, prefix: &str, d: usize) -> Result<Self> {
        let ffn = wf
            .shape(&format!("{prefix}.imi.0.weight"))?
            .first()
            .copied()
            .unwrap_or(0);
        let mut w = Vec::with_capacity(9 * ffn * d);
        let mut b = Vec::with_capacity(9 * ffn);
        let mut last = Vec::with_capacity(9);
        let mut logit_weight = vec![0.0f32; 9 * ffn];
        let mut logit_bias = Vec::with_capacity(IMI);
        let (mut imi_weight, mut imi_bias) = (Vec::new(), Vec::new());
        for (h, head) in Head::ALL.into_iter().enumerate() {
            let p = format!("{prefix}.{}", head.key());
            w.extend(wf.take(&format!("{p}.0.weight"), &[ffn, d])?);
            b.extend(wf.take(&format!("{p}.0.bias"), &[ffn])?);
            let out = format!("{p}.{}", if head == Head::Imitation { "4" } else { "2" });
            let lw = wf.take(&format!("{out}.weight"), &[1, ffn])?;
            let lb = wf.take(&format!("{out}.bias"), &[1])?;
            last.push(Linear::from_data(engine, &out, &lw, Some(&lb), 1, ffn)?);
            if h == IMI {
                (imi_weight, imi_bias) = (lw, lb);
            } else {
                logit_weight[h * ffn..(h + 1) * ffn].copy_from_slice(&lw);
                logit_bias.extend(lb);
            }
        }
        Ok(Self {
            first: Linear::from_data(engine, prefix, &w, Some(&b), 9 * ffn, d)?,
            imi_mid: Linear::load(engine, wf, &format!("{prefix}.imi.2"), ffn, ffn, true)?,
            last,
            logit_weight: engine.upload_f32("head logit weights", &logit_weight, &[9 * ffn])?,
            logit_bias: engine.upload_f32("head logit biases", &logit_bias, &[IMI])?,
            imi_logit_weight: engine.upload_f32("imitation logit weight", &imi_weight, &[ffn])?,
            imi_logit_bias: engine.upload_f32("imitation logit bias", &imi_bias, &[1])?,
            ffn,
        })
    }

    /// Rows per chunk: the fused hidden layer (`rows x 9 * ffn`) must fit one storage binding.
    /// The rows are spread evenly over the fewest chunks (8192 rows in 96 MiB: four chunks of
    /// 2048, not three of 2730 and one of 2).
    pub fn chunk_rows(&self, engine: &Engine, n: usize) -> usize {
        let limit = engine
            .limits()
            .max_storage_buffer_binding_size
            .min(96 << 20) as usize;
        let most = (limit / (9 * self.ffn * 4)).clamp(1, n.max(1));
        let chunks = n.max(1).div_ceil(most);
        n.max(1).div_ceil(chunks)
    }

    fn first_product(&self, rows: usize) -> Matmul {
        self.first.product(rows).relu(true)
    }

    fn imi_product(&self, rows: usize) -> Matmul {
        self.imi_mid
            .product(rows)
            .relu(true)
            .a_view(9 * self.ffn, IMI * self.ffn)
    }

    /// The fused path, when both GEMMs run the texture kernel with tiles that do not straddle
    /// two heads; the tiles of a full chunk serve every chunk.
    fn fused(&self, engine: &Engine, chunk: usize) -> Option<Fused> {
        let layout = |m: Matmul| {
            let tiles = m.effective_tiles(engine);
            let rp = m.row_partials(engine)?;
            self.ffn.is_multiple_of(rp.columns).then_some((tiles, rp))
        };
        Some(Fused {
            first: layout(self.first_product(chunk))?,
            imi: layout(self.imi_product(chunk))?,
        })
    }

    pub fn scratch(&self, alloc: &mut TensorAllocator, chunk: usize) -> Result<HeadScratch> {
        let (p, pi) = self.fused(alloc.engine(), chunk).map_or((1, 1), |f| {
            (chunk * f.first.1.stride, chunk * f.imi.1.stride)
        });
        Ok(HeadScratch {
            hidden: alloc.tensor("head hidden", &[chunk, 9 * self.ffn])?,
            imi_hidden: alloc.tensor("imitation hidden", &[chunk, self.ffn])?,
            partials: alloc.tensor("head partials", &[p])?,
            imi_partials: alloc.tensor("imitation partials", &[pi])?,
        })
    }

    /// Logits `[batch, 9, n]` (head-major, as the scoring kernel reads them) from `x`
    /// (`[batch * n, d]`), `chunk` rows at a time.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        &self,
        engine: &Engine,
        s: &HeadScratch,
        batch: usize,
        n: usize,
        chunk: usize,
        x: &GpuTensor,
        logits: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let f = self.ffn;
        let d = self.first.in_features;
        let fused = self.fused(engine, chunk);
        let mut work = Vec::new();
        for b in 0..batch {
            for c0 in (0..n).step_by(chunk) {
                let rows = chunk.min(n - c0);
                let first = self.first_product(rows).a_view(d, (b * n + c0) * d);
                let imi = self.imi_product(rows);
                let (w1, b1) = (&self.first.weight, self.first.bias.as_ref());
                let (w2, b2) = (&self.imi_mid.weight, self.imi_mid.bias.as_ref());
                let Some(fu) = fused else {
                    let hidden = first.build(engine, x, w1, b1, &s.hidden)?;
                    let imitation = imi.build(engine, &s.hidden, w2, b2, &s.imi_hidden)?;
                    work.extend(part("hidden", vec![hidden]));
                    work.extend(part("imitation", vec![imitation]));
                    work.extend(part(
                        "logits",
                        self.gemvs(engine, s, (b, n, c0, rows), logits)?,
                    ));
                    continue;
                };
                let hidden = first.tiles(fu.first.0).build_with_row_partials(
                    engine,
                    x,
                    w1,
                    b1,
                    &self.logit_weight,
                    &s.partials,
                    &s.hidden,
                )?;
                let imitation = imi.tiles(fu.imi.0).build_with_row_partials(
                    engine,
                    &s.hidden,
                    w2,
                    b2,
                    &self.imi_logit_weight,
                    &s.imi_partials,
                    &s.imi_hidden,
                )?;
                let sums = |rp: RowPartials, groups, head: usize| PartialSums {
                    rows,
                    stride: rp.stride,
                    group: f / rp.columns,
                    groups,
                    out_stride: n,
                    out_offset: (b * 9 + head) * n + c0,
                };
                let logit_sums = vec![
                    sums(fu.first.1, IMI, 0).build(
                        engine,
                        &s.partials,
                        &self.logit_bias,
                        logits,
                    )?,
                    sums(fu.imi.1, 1, IMI).build(
                        engine,
                        &s.imi_partials,
                        &self.imi_logit_bias,
                        logits,
                    )?,
                ];
                work.extend(part("hidden", vec![hidden]));
                work.extend(part("imitation", vec![imitation]));
                work.extend(part("logits", logit_sums));
            }
        }
        Ok(work)
    }

    /// The unfused last layers: one GEMV per head over its slice of the hidden layer.
    fn gemvs(
        &self,
        engine: &Engine,
        s: &HeadScratch,
        (b, n, c0, rows): (usize, usize, usize, usize),
        logits: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let f = self.ffn;
        self.last
            .iter()
            .enumerate()
            .map(|(h, last)| {
                let (a, stride, offset) = if h == IMI {
                    (&s.imi_hidden, f, 0)
                } else {
                    (&s.hidden, 9 * f, h * f)
                };
                last.product(rows)
                    .a_view(stride, offset)
                    .c_view(1, (b * 9 + h) * n + c0)
                    .build(engine, a, &last.weight, last.bias.as_ref(), logits)
            })
            .collect()
    }
}
