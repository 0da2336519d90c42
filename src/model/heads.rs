//! The nine scoring heads: the eight metric heads' first Linear layers as one GEMM, the
//! imitation head's three layers on their own.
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
    /// `[8 * ffn, d]`: the eight metric heads' first layers, in [`Head::ALL`] order.
    metric_first: Linear,
    /// The imitation head's first layer `[ffn, d]`.
    imi_first: Linear,
    /// The imitation head's middle layer `[ffn, ffn]`.
    imi_mid: Linear,
    /// Each head's last layer `[1, ffn]`, for the unfused path.
    last: Vec<Linear>,
    /// The metric heads' last layers as one weight per column of `metric_first`'s output, and
    /// their biases, for the fused path.
    logit_weight: GpuTensor,
    logit_bias: GpuTensor,
    imi_logit_weight: GpuTensor,
    imi_logit_bias: GpuTensor,
    /// Hidden width of every head, read from `imi.0.weight`.
    pub ffn: usize,
}

/// Intermediates of [`Heads::build`], sized for one chunk of rows. On the fused path only the
/// imitation head's first layer is stored (its middle layer reads it); the other hidden layers
/// exist only as row partials.
pub struct HeadScratch {
    /// The metric heads' hidden layer (unfused path only; one element otherwise).
    hidden: GpuTensor,
    /// The imitation head's first hidden layer.
    imi_in: GpuTensor,
    /// The imitation head's second hidden layer (unfused path only; one element otherwise).
    imi_hidden: GpuTensor,
    /// Row partials of the two fused GEMMs (one element when the heads are not fused).
    partials: GpuTensor,
    imi_partials: GpuTensor,
}

/// The fused path's fixed tiles and the partial layouts they give.
#[derive(Copy, Clone)]
struct Fused {
    metric: (Tiles, RowPartials),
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
        let mut w = Vec::with_capacity(IMI * ffn * d);
        let mut b = Vec::with_capacity(IMI * ffn);
        let mut last = Vec::with_capacity(Head::COUNT);
        let mut logit_weight = Vec::with_capacity(IMI * ffn);
        let mut logit_bias = Vec::with_capacity(IMI);
        let (mut imi_weight, mut imi_bias) = (Vec::new(), Vec::new());
        let (mut imi_w, mut imi_b) = (Vec::new(), Vec::new());
        for head in Head::ALL {
            let p = format!("{prefix}.{}", head.key());
            let fw = l.take(&format!("{p}.0.weight"), &[ffn, d])?;
            let fb = l.take(&format!("{p}.0.bias"), &[ffn])?;
            let out = format!("{p}.{}", if head == Head::Imitation { "4" } else { "2" });
            let lw = l.take(&format!("{out}.weight"), &[1, ffn])?;
            let lb = l.take(&format!("{out}.bias"), &[1])?;
            last.push(Linear::from_data(l, &out, &lw, Some(&lb), 1, ffn)?);
            if head == Head::Imitation {
                (imi_w, imi_b) = (fw, fb);
                (imi_weight, imi_bias) = (lw, lb);
            } else {
                w.extend(fw);
                b.extend(fb);
                logit_weight.extend(lw);
                logit_bias.extend(lb);
            }
        }
        let imi0 = format!("{prefix}.imi.0");
        Ok(Self {
            metric_first: Linear::from_data(l, prefix, &w, Some(&b), IMI * ffn, d)?,
            imi_first: Linear::from_data(l, &imi0, &imi_w, Some(&imi_b), ffn, d)?,
            imi_mid: Linear::load(l, &format!("{prefix}.imi.2"), ffn, ffn, true)?,
            last,
            logit_weight: l.f32("head logit weights", &logit_weight, &[IMI * ffn])?,
            logit_bias: l.f32("head logit biases", &logit_bias, &[IMI])?,
            imi_logit_weight: l.f32("imitation logit weight", &imi_weight, &[ffn])?,
            imi_logit_bias: l.f32("imitation logit bias", &imi_bias, &[1])?,
            ffn,
        })
    }

    /// Rows per chunk: every stored intermediate (`rows x 8 * ffn` unfused, `rows x ffn` and
    /// the partials fused) must fit one storage binding. The rows are spread evenly over the
    /// fewest chunks (8192 rows unfused in 96 MiB: three of 2731, not two of 3072 and one of
    /// 2048).
    pub fn chunk_rows(&self, engine: &Engine, n: usize) -> usize {
        let limit = engine
            .limits()
            .max_storage_buffer_binding_size
            .min(96 << 20) as usize;
        let row_bytes = match self.fused(engine, n.max(1)) {
            Some(f) => 4 * self.ffn.max(f.metric.1.stride).max(f.imi.1.stride),
            None => 4 * IMI * self.ffn,
        };
        let most = (limit / row_bytes.max(1)).clamp(1, n.max(1));
        let chunks = n.max(1).div_ceil(most);
        n.max(1).div_ceil(chunks)
    }

    fn metric_product(&self, rows: usize) -> Matmul {
        self.metric_first.product(rows).relu(true)
    }

    fn imi_first_product(&self, rows: usize) -> Matmul {
        self.imi_first.product(rows).relu(true)
    }

    fn imi_product(&self, rows: usize) -> Matmul {
        self.imi_mid.product(rows).relu(true)
    }

    /// The fused path, when both partial-writing GEMMs run the texture kernel with tiles that
    /// do not straddle two heads; the tiles of a full chunk serve every chunk.
    fn fused(&self, engine: &Engine, chunk: usize) -> Option<Fused> {
        let layout = |m: Matmul| {
            let tiles = m.effective_tiles(engine);
            let rp = m.row_partials(engine)?;
            self.ffn.is_multiple_of(rp.columns).then_some((tiles, rp))
        };
        Some(Fused {
            metric: layout(self.metric_product(chunk))?,
            imi: layout(self.imi_product(chunk))?,
        })
    }

    /// Scratch for GEMMs of up to `chunk` rows, for the path that runs at that chunk.
    pub fn scratch(&self, engine: &Engine, arena: &mut Arena, chunk: usize) -> HeadScratch {
        let f = self.ffn;
        match self.fused(engine, chunk) {
            Some(fu) => HeadScratch {
                hidden: arena.tensor("head hidden", &[1]),
                imi_in: arena.tensor("imitation input", &[chunk, f]),
                imi_hidden: arena.tensor("imitation hidden", &[1]),
                partials: arena.tensor("head partials", &[chunk * fu.metric.1.stride]),
                imi_partials: arena.tensor("imitation partials", &[chunk * fu.imi.1.stride]),
            },
            None => HeadScratch {
                hidden: arena.tensor("head hidden", &[chunk, IMI * f]),
                imi_in: arena.tensor("imitation input", &[chunk, f]),
                imi_hidden: arena.tensor("imitation hidden", &[chunk, f]),
                partials: arena.tensor("head partials", &[1]),
                imi_partials: arena.tensor("imitation partials", &[1]),
            },
        }
    }

    /// Logits `[batch, 9, n]` (head-major, as the scoring kernel reads them) from `x`
    /// (`[batch * n, d]`), `rows.chunk` rows at a time; each dispatch labelled with its part
    /// (`hidden` for the metric heads, `imitation`, `logits`).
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
        let d = self.metric_first.in_features;
        let fused = self.fused(engine, chunk);
        let mut work = Vec::new();
        for b in 0..batch {
            for c0 in (0..n).step_by(chunk) {
                let rows = chunk.min(n - c0);
                let at = (b * n + c0) * d;
                let metric = self.metric_product(rows).a_view(d, at);
                let imi_first = self
                    .imi_first_product(rows)
                    .a_view(d, at)
                    .build(engine, self.imi_first.io(x, &s.imi_in))?;
                let imi = self.imi_product(rows);
                let Some(fu) = fused else {
                    let metric_io = self.metric_first.io(x, &s.hidden);
                    work.push(metric.build(engine, metric_io)?.in_part("hidden"));
                    work.push(imi_first.in_part("imitation"));
                    let imi_io = self.imi_mid.io(&s.imi_in, &s.imi_hidden);
                    work.push(imi.build(engine, imi_io)?.in_part("imitation"));
                    let gemvs = self.gemvs(engine, s, (b, n, c0, rows), logits)?;
                    work.extend(gemvs.into_iter().map(|d| d.in_part("logits")));
                    continue;
                };
                let hidden = metric.with_tiles(fu.metric.0).build(
                    engine,
                    self.metric_first
                        .io(x, &s.hidden)
                        .partials_only(&self.logit_weight, &s.partials),
                )?;
                let imitation = imi.with_tiles(fu.imi.0).build(
                    engine,
                    self.imi_mid
                        .io(&s.imi_in, &s.imi_hidden)
                        .partials_only(&self.imi_logit_weight, &s.imi_partials),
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
                    sums(fu.metric.1, IMI, 0).build(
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
                work.push(imi_first.in_part("imitation"));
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
                    (&s.hidden, IMI * f, h * f)
                };
                last.product(rows)
                    .a_view(stride, offset)
                    .c_view(1, (b * Head::COUNT + h) * n + c0)
                    .build(engine, last.io(a, logits))
            })
            .collect()
    }
}
