//! The nine scoring heads, with their first Linear layers fused into one GEMM.
//!
//! Each head ends in an `ffn -> 1` layer. Where the texture GEMM runs, those layers are fused
//! into the GEMMs before them: each GEMM tile also dots its finished outputs with the last
//! layer's weights (`MatmulIo::row_partials`), and a small kernel adds a head's partials
//! ([`PartialSums`]). On lavapipe the separate `ffn -> 1` GEMVs took 0.5 s of a full-size frame:
//! one output column leaves seven of eight lanes of every texel fetch without work.

use crate::error::Result;
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::matmul::{Matmul, RowPartials, Tiles};
use crate::kernels::partial_sums::{PartialSums, PartialSumsIo};
use crate::kernels::scoring::LOGIT_ROWS;
use crate::model::layers::Linear;
use crate::model::weights::Loader;

/// The nine heads, in the order of the official state_dict, which is also the order of the
/// logit rows the scoring kernel reads.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Head {
    /// NC: no at-fault collisions.
    NoAtFaultCollisions,
    /// DAC: drivable area compliance.
    DrivableAreaCompliance,
    /// TTC: time to collision within bound.
    TimeToCollision,
    /// EP: ego progress.
    EgoProgress,
    /// DDC: driving direction compliance.
    DrivingDirectionCompliance,
    /// LK: lane keeping.
    LaneKeeping,
    /// TL: traffic light compliance.
    TrafficLightCompliance,
    /// HC: history comfort.
    HistoryComfort,
    /// `imi`: imitation of the expert, a logit softmaxed over the candidates; the only head with
    /// a middle layer.
    Imitation,
}

impl Head {
    /// Number of heads, one logit row each.
    pub const COUNT: usize = LOGIT_ROWS;

    /// Every head, in state_dict and logit-row order.
    pub const ALL: [Head; Head::COUNT] = [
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

/// One set of the nine scoring heads (stage 1's or the refinement's), each an MLP from a
/// `d`-wide query row to one logit.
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
    /// Hidden width of every head, read from `imi.0.weight`.
    pub ffn: usize,
}

/// Intermediates of [`Heads::build`], sized for one chunk of rows.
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

const IMI: usize = Head::COUNT - 1;

/// Which rows the heads run over: `n` rows per batch item, `chunk` rows per GEMM.
#[derive(Copy, Clone, Debug)]
pub struct HeadRows {
    /// Batch items.
    pub batch: usize,
    /// Rows (candidates) per batch item.
    pub n: usize,
    /// Most rows per GEMM, from [`Heads::chunk_rows`].
    pub chunk: usize,
}

impl Heads {
    /// Loads the nine heads under `prefix` (a `heads` ModuleDict) for `d`-wide inputs; the hidden
    /// width comes from the file.
    pub fn load(l: &Loader<'_>, prefix: &str, d: usize) -> Result<Self> {
        let ffn = l
            .file
            .shape(&format!("{prefix}.imi.0.weight"))?
            .first()
            .copied()
            .unwrap_or(0);
        let heads = Head::COUNT;
        let mut w = Vec::with_capacity(heads * ffn * d);
        let mut b = Vec::with_capacity(heads * ffn);
        let mut last = Vec::with_capacity(heads);
        let mut logit_weight = vec![0.0f32; heads * ffn];
        let mut logit_bias = Vec::with_capacity(IMI);
        let (mut imi_weight, mut imi_bias) = (Vec::new(), Vec::new());
        for (h, head) in Head::ALL.into_iter().enumerate() {
            let p = format!("{prefix}.{}", head.key());
            w.extend(l.take(&format!("{p}.0.weight"), &[ffn, d])?);
            b.extend(l.take(&format!("{p}.0.bias"), &[ffn])?);
            let out = format!("{p}.{}", if head == Head::Imitation { "4" } else { "2" });
            let lw = l.take(&format!("{out}.weight"), &[1, ffn])?;
            let lb = l.take(&format!("{out}.bias"), &[1])?;
            last.push(Linear::from_data(l, &out, &lw, Some(&lb), 1, ffn)?);
            if h == IMI {
                (imi_weight, imi_bias) = (lw, lb);
            } else {
                logit_weight[h * ffn..(h + 1) * ffn].copy_from_slice(&lw);
                logit_bias.extend(lb);
            }
        }
        Ok(Self {
            first: Linear::from_data(l, prefix, &w, Some(&b), heads * ffn, d)?,
            imi_mid: Linear::load(l, &format!("{prefix}.imi.2"), ffn, ffn, true)?,
            last,
            logit_weight: l.f32("head logit weights", &logit_weight, &[heads * ffn])?,
            logit_bias: l.f32("head logit biases", &logit_bias, &[IMI])?,
            imi_logit_weight: l.f32("imitation logit weight", &imi_weight, &[ffn])?,
            imi_logit_bias: l.f32("imitation logit bias", &imi_bias, &[1])?,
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
        let most = (limit / (Head::COUNT * self.ffn * 4)).clamp(1, n.max(1));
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
            .a_view(Head::COUNT * self.ffn, IMI * self.ffn)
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

    /// Scratch for GEMMs of up to `chunk` rows; the partials are sized for the fused path when
    /// it runs at that chunk.
    pub fn scratch(&self, engine: &Engine, arena: &mut Arena, chunk: usize) -> HeadScratch {
        let (p, pi) = self.fused(engine, chunk).map_or((1, 1), |f| {
            (chunk * f.first.1.stride, chunk * f.imi.1.stride)
        });
        HeadScratch {
            hidden: arena.tensor("head hidden", &[chunk, Head::COUNT * self.ffn]),
            imi_hidden: arena.tensor("imitation hidden", &[chunk, self.ffn]),
            partials: arena.tensor("head partials", &[p]),
            imi_partials: arena.tensor("imitation partials", &[pi]),
        }
    }

    /// Logits `[batch, 9, n]` (head-major, as the scoring kernel reads them) from `x`
    /// (`[batch * n, d]`), `rows.chunk` rows at a time; each dispatch labelled with its part
    /// (`hidden`, `imitation`, `logits`).
    pub fn build(
        &self,
        engine: &Engine,
        s: &HeadScratch,
        rows: HeadRows,
        x: &GpuTensor,
        logits: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let HeadRows { batch, n, chunk } = rows;
        let f = self.ffn;
        let d = self.first.in_features;
        let fused = self.fused(engine, chunk);
        let mut work = Vec::new();
        for b in 0..batch {
            for c0 in (0..n).step_by(chunk) {
                let rows = chunk.min(n - c0);
                let first = self.first_product(rows).a_view(d, (b * n + c0) * d);
                let imi = self.imi_product(rows);
                let first_io = self.first.io(x, &s.hidden);
                let imi_io = self.imi_mid.io(&s.hidden, &s.imi_hidden);
                let Some(fu) = fused else {
                    work.push(first.build(engine, first_io)?.in_part("hidden"));
                    work.push(imi.build(engine, imi_io)?.in_part("imitation"));
                    let gemvs = self.gemvs(engine, s, (b, n, c0, rows), logits)?;
                    work.extend(gemvs.into_iter().map(|d| d.in_part("logits")));
                    continue;
                };
                let hidden = first.with_tiles(fu.first.0).build(
                    engine,
                    first_io.row_partials(&self.logit_weight, &s.partials),
                )?;
                let imitation = imi.with_tiles(fu.imi.0).build(
                    engine,
                    imi_io.row_partials(&self.imi_logit_weight, &s.imi_partials),
                )?;
                let sums = |rp: RowPartials, groups, head: usize| PartialSums {
                    rows,
                    stride: rp.stride,
                    group: f / rp.columns,
                    groups,
                    out_stride: n,
                    out_offset: (b * Head::COUNT + head) * n + c0,
                };
                let logit_sums = [
                    sums(fu.first.1, IMI, 0).build(
                        engine,
                        PartialSumsIo {
                            partials: &s.partials,
                            bias: &self.logit_bias,
                            out: logits,
                        },
                    )?,
                    sums(fu.imi.1, 1, IMI).build(
                        engine,
                        PartialSumsIo {
                            partials: &s.imi_partials,
                            bias: &self.imi_logit_bias,
                            out: logits,
                        },
                    )?,
                ];
                work.push(hidden.in_part("hidden"));
                work.push(imitation.in_part("imitation"));
                work.extend(logit_sums.into_iter().map(|d| d.in_part("logits")));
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
                    (&s.hidden, Head::COUNT * f, h * f)
                };
                last.product(rows)
                    .a_view(stride, offset)
                    .c_view(1, (b * Head::COUNT + h) * n + c0)
                    .build(engine, last.io(a, logits))
            })
            .collect()
    }
}
