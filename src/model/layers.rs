//! Weights of the building blocks on the GPU, and the dispatches that apply them.

use crate::error::Result;
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::attention::{Attention, AttentionIo, View};
use crate::kernels::layernorm::{LayerNorm, LayerNormIo};
use crate::kernels::matmul::{BLayout, Matmul, MatmulIo};
use crate::model::weights::Loader;

/// A Linear layer. The weight is kept transposed, `[in, out]` with each row zero-padded to a
/// multiple of 4 columns, as a frozen texture: the fast GEMM reads `B` as `[K, N]` through a
/// texture.
pub struct Linear {
    /// `W` transposed to `[in, out]`, rows padded to a multiple of 4 columns; a frozen texture
    /// in the loader's precision.
    pub weight: GpuTensor,
    /// The `[out]` bias in f32, for layers that have one.
    pub bias: Option<GpuTensor>,
    /// Output width (before the padding of the weight's rows).
    pub out_features: usize,
    /// Input width.
    pub in_features: usize,
}

impl Linear {
    /// Takes `{prefix}.weight` (`[out, in]`) and, when `bias`, `{prefix}.bias` (`[out]`).
    pub fn load(
        l: &Loader<'_>,
        prefix: &str,
        out_features: usize,
        in_features: usize,
        bias: bool,
    ) -> Result<Self> {
        let w = l.take(&format!("{prefix}.weight"), &[out_features, in_features])?;
        let b = if bias {
            Some(l.take(&format!("{prefix}.bias"), &[out_features])?)
        } else {
            None
        };
        Self::from_data(l, prefix, &w, b.as_deref(), out_features, in_features)
    }

    /// From PyTorch's `[out, in]` weight.
    pub fn from_data(
        l: &Loader<'_>,
        label: &str,
        w: &[f32],
        b: Option<&[f32]>,
        out_features: usize,
        in_features: usize,
    ) -> Result<Self> {
        let stride = out_features.next_multiple_of(4);
        let mut transposed = vec![0.0f32; in_features * stride];
        for (o, row) in w.chunks_exact(in_features).enumerate() {
            for (i, v) in row.iter().enumerate() {
                transposed[i * stride + o] = *v;
            }
        }
        Ok(Self {
            weight: l.weights(label, &transposed, &[in_features, stride])?,
            bias: b.map(|b| l.f32(label, b, &[out_features])).transpose()?,
            out_features,
            in_features,
        })
    }

    /// The GEMM for `rows` input rows against the padded weight, for callers to add views, tiles
    /// or a ReLU before building it.
    pub fn product(&self, rows: usize) -> Matmul {
        Matmul::new(rows, self.out_features, self.in_features)
            .b_layout(BLayout::RowMajor)
            .b_stride(self.out_features.next_multiple_of(4))
    }

    /// The tensors of `c = a·Wᵀ + b`.
    pub fn io<'a>(&'a self, a: &'a GpuTensor, c: &'a GpuTensor) -> MatmulIo<'a> {
        MatmulIo::new(a, &self.weight, c).bias(self.bias.as_ref())
    }

    /// `c = a·Wᵀ + b` over `rows` packed rows.
    pub fn apply(
        &self,
        engine: &Engine,
        rows: usize,
        a: &GpuTensor,
        c: &GpuTensor,
        relu: bool,
    ) -> Result<Dispatch> {
        self.product(rows).relu(relu).build(engine, self.io(a, c))
    }
}

/// A LayerNorm's affine parameters, in f32.
pub struct Norm {
    /// `{prefix}.weight`, `[width]`: the per-channel scale.
    pub gamma: GpuTensor,
    /// `{prefix}.bias`, `[width]`: the per-channel shift.
    pub beta: GpuTensor,
}

impl Norm {
    /// Takes `{prefix}.weight` and `{prefix}.bias`, both `[width]`.
    pub fn load(l: &Loader<'_>, prefix: &str, width: usize) -> Result<Self> {
        let g = l.take(&format!("{prefix}.weight"), &[width])?;
        let b = l.take(&format!("{prefix}.bias"), &[width])?;
        Ok(Self {
            gamma: l.f32(prefix, &g, &[width])?,
            beta: l.f32(prefix, &b, &[width])?,
        })
    }
}

/// `nn.TransformerDecoderLayer` (post-norm, ReLU), with `in_proj` split at load: the packed
/// Q/K/V projection for self-attention, and Q apart from K/V for cross-attention (their inputs
/// differ).
pub struct DecoderLayer {
    /// `self_attn.in_proj_weight` / `in_proj_bias` whole: the packed Q, K, V projection, `d -> 3d`.
    pub self_qkv: Linear,
    /// `self_attn.out_proj`, `d -> d`.
    pub self_out: Linear,
    /// The first third of `multihead_attn.in_proj_*`: the queries' projection, `d -> d`.
    pub cross_q: Linear,
    /// The last two thirds of `multihead_attn.in_proj_*`: the memory tokens' keys and values,
    /// `d -> 2d`.
    pub cross_kv: Linear,
    /// `multihead_attn.out_proj`, `d -> d`.
    pub cross_out: Linear,
    /// `linear1`: the feed-forward expansion, `d -> ffn` (a ReLU follows).
    pub linear1: Linear,
    /// `linear2`: the feed-forward projection back, `ffn -> d`.
    pub linear2: Linear,
    /// `norm1`, over the self-attention residual.
    pub norm1: Norm,
    /// `norm2`, over the cross-attention residual.
    pub norm2: Norm,
    /// `norm3`, over the feed-forward residual.
    pub norm3: Norm,
}

impl DecoderLayer {
    /// The layer under `prefix` (`...layers.{i}`), of width `d` with an `ffn`-wide feed-forward.
    pub fn load(l: &Loader<'_>, prefix: &str, d: usize, ffn: usize) -> Result<Self> {
        let sa = format!("{prefix}.self_attn");
        let ca = format!("{prefix}.multihead_attn");
        let cross_w = l.take(&format!("{ca}.in_proj_weight"), &[3 * d, d])?;
        let cross_b = l.take(&format!("{ca}.in_proj_bias"), &[3 * d])?;
        let self_w = l.take(&format!("{sa}.in_proj_weight"), &[3 * d, d])?;
        let self_b = l.take(&format!("{sa}.in_proj_bias"), &[3 * d])?;
        Ok(Self {
            self_qkv: Linear::from_data(l, &sa, &self_w, Some(&self_b), 3 * d, d)?,
            self_out: Linear::load(l, &format!("{sa}.out_proj"), d, d, true)?,
            cross_q: Linear::from_data(l, &ca, &cross_w[..d * d], Some(&cross_b[..d]), d, d)?,
            cross_kv: Linear::from_data(l, &ca, &cross_w[d * d..], Some(&cross_b[d..]), 2 * d, d)?,
            cross_out: Linear::load(l, &format!("{ca}.out_proj"), d, d, true)?,
            linear1: Linear::load(l, &format!("{prefix}.linear1"), ffn, d, true)?,
            linear2: Linear::load(l, &format!("{prefix}.linear2"), d, ffn, true)?,
            norm1: Norm::load(l, &format!("{prefix}.norm1"), d)?,
            norm2: Norm::load(l, &format!("{prefix}.norm2"), d)?,
            norm3: Norm::load(l, &format!("{prefix}.norm3"), d)?,
        })
    }

    /// The self-attention sub-block: `self_qkv`, `self_out`, `norm1`.
    pub fn self_attention(&self) -> SelfAttentionBlock<'_> {
        SelfAttentionBlock {
            qkv: &self.self_qkv,
            out: &self.self_out,
            norm: &self.norm1,
        }
    }

    /// The feed-forward sub-block: `linear1`, `linear2`, `norm3`.
    pub fn feed_forward(&self) -> FeedForwardBlock<'_> {
        FeedForwardBlock {
            linear1: &self.linear1,
            linear2: &self.linear2,
            norm: &self.norm3,
        }
    }
}

/// Scratch shared by every decoder layer of one stage.
pub struct DecoderScratch {
    /// `[rows, 3d]`: the packed self-attention Q/K/V; later the cross-attention's output
    /// projection.
    pub qkv: GpuTensor,
    /// `[rows, d]`: the self-attention output before its projection; later the cross-attention
    /// queries.
    pub attn: GpuTensor,
    /// `[rows, d]`: a sub-block's output before its residual LayerNorm (and the cross-attention
    /// output).
    pub proj: GpuTensor,
    /// `[rows, d]`: the queries after the self-attention block.
    pub x1: GpuTensor,
    /// `[rows, d]`: the queries after the cross-attention block.
    pub x2: GpuTensor,
    /// `[rows, ffn]`: the feed-forward hidden layer.
    pub hidden: GpuTensor,
    /// `[mem_rows, 2d]`: the memory tokens' packed keys and values.
    pub kv: GpuTensor,
}

impl DecoderScratch {
    /// For `rows` query rows and `mem_rows` memory rows (all batch items together).
    pub fn new(arena: &mut Arena, rows: usize, mem_rows: usize, d: usize, ffn: usize) -> Self {
        Self {
            qkv: arena.tensor("decoder qkv", &[rows, 3 * d]),
            attn: arena.tensor("decoder attention", &[rows, d]),
            proj: arena.tensor("decoder projection", &[rows, d]),
            x1: arena.tensor("decoder x1", &[rows, d]),
            x2: arena.tensor("decoder x2", &[rows, d]),
            hidden: arena.tensor("decoder hidden", &[rows, ffn]),
            kv: arena.tensor("decoder memory kv", &[mem_rows, 2 * d]),
        }
    }
}

/// The query rows a block runs over: `batch` items of `queries` rows.
#[derive(Copy, Clone, Debug)]
pub struct Rows {
    /// Batch items.
    pub batch: usize,
    /// Query rows per batch item.
    pub queries: usize,
    /// Attention heads, each `d / heads` wide.
    pub heads: usize,
    /// The LayerNorms' epsilon.
    pub eps: f32,
}

impl Rows {
    /// All query rows, `batch * queries`.
    pub fn total(&self) -> usize {
        self.batch * self.queries
    }
}

/// `norm(x + out(SA(qkv(x))))`.
pub struct SelfAttentionBlock<'w> {
    /// The packed Q/K/V projection, `d -> 3d`.
    pub qkv: &'w Linear,
    /// The attention output projection, `d -> d`.
    pub out: &'w Linear,
    /// The LayerNorm over the residual sum.
    pub norm: &'w Norm,
}

impl SelfAttentionBlock<'_> {
    /// The dispatches writing the block's output for `x` (`[rows.total(), d]`) to `dst`; uses
    /// `s.qkv`, `s.attn` and `s.proj`.
    pub fn build(
        &self,
        engine: &Engine,
        rows: Rows,
        s: &DecoderScratch,
        x: &GpuTensor,
        dst: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let d = self.out.out_features;
        let n = rows.queries;
        let qkv = View::rows(3 * d).batched(n * 3 * d);
        let attention = Attention::new(n, n, rows.heads, d / rows.heads)
            .batched(rows.batch)
            .views(qkv, qkv.at(d), qkv.at(2 * d), View::rows(d).batched(n * d));
        let io = AttentionIo {
            q: &s.qkv,
            k: &s.qkv,
            v: &s.qkv,
            o: &s.attn,
        };
        Ok(vec![
            self.qkv.apply(engine, rows.total(), x, &s.qkv, false)?,
            attention.build(engine, io)?,
            self.out
                .apply(engine, rows.total(), &s.attn, &s.proj, false)?,
            LayerNorm::new(rows.total(), d, rows.eps).build(
                engine,
                LayerNormIo {
                    x,
                    y: Some(&s.proj),
                    gamma: &self.norm.gamma,
                    beta: &self.norm.beta,
                    out: dst,
                },
            )?,
        ])
    }
}

/// `norm(x + lin2(relu(lin1(x))))`.
pub struct FeedForwardBlock<'w> {
    /// The expansion, `d -> ffn`, with its ReLU fused.
    pub linear1: &'w Linear,
    /// The projection back, `ffn -> d`.
    pub linear2: &'w Linear,
    /// The LayerNorm over the residual sum.
    pub norm: &'w Norm,
}

impl FeedForwardBlock<'_> {
    /// `beta`, when given, replaces the norm's beta with one row per `rows.queries` rows.
    pub fn build(
        &self,
        engine: &Engine,
        rows: Rows,
        s: &DecoderScratch,
        (x, dst): (&GpuTensor, &GpuTensor),
        beta: Option<&GpuTensor>,
    ) -> Result<Vec<Dispatch>> {
        let d = self.linear2.out_features;
        let mut norm = LayerNorm::new(rows.total(), d, rows.eps);
        if beta.is_some() {
            norm.beta_period = rows.queries;
        }
        Ok(vec![
            self.linear1
                .apply(engine, rows.total(), x, &s.hidden, true)?,
            self.linear2
                .apply(engine, rows.total(), &s.hidden, &s.proj, false)?,
            norm.build(
                engine,
                LayerNormIo {
                    x,
                    y: Some(&s.proj),
                    gamma: &self.norm.gamma,
                    beta: beta.unwrap_or(&self.norm.beta),
                    out: dst,
                },
            )?,
        ])
    }
}

/// What one decoder layer reads and writes.
pub struct LayerIo<'a> {
    /// The query rows of `input` and `output`.
    pub rows: Rows,
    /// Memory tokens per batch item.
    pub tokens: usize,
    /// The queries, `[rows.total(), d]`; not read when `cached_self` is given.
    pub input: &'a GpuTensor,
    /// The memory tokens, `[rows.batch * tokens, d]`.
    pub memory: &'a GpuTensor,
    /// The layer's output, `[rows.total(), d]`.
    pub output: &'a GpuTensor,
    /// Input-independent results of the self-attention block and of the cross-attention query
    /// projection (`[queries, d]` each, shared by the batch): when given, the layer starts at
    /// cross-attention.
    pub cached_self: Option<(&'a GpuTensor, &'a GpuTensor)>,
    /// A beta row per batch item for the last LayerNorm (the status encoding folded in).
    pub norm3_beta: Option<&'a GpuTensor>,
}

fn in_part(part: &'static str, work: Vec<Dispatch>) -> impl Iterator<Item = Dispatch> {
    work.into_iter().map(move |d| d.in_part(part))
}

/// The layer's dispatches, each labelled with its sub-block (`self_attention`,
/// `cross_attention`, `ffn`).
pub fn decoder_layer(
    engine: &Engine,
    l: &DecoderLayer,
    s: &DecoderScratch,
    io: &LayerIo<'_>,
) -> Result<Vec<Dispatch>> {
    let d = l.self_out.out_features;
    let (rows, n, t) = (io.rows, io.rows.queries, io.tokens);
    let b = rows.batch;
    let mut work = Vec::new();
    // Self-attention, unless it was cached at load.
    let (x1, x1_period, q, q_batch) = match io.cached_self {
        Some((x1, q)) => (x1, n, q, 0),
        None => {
            let sa = l.self_attention().build(engine, rows, s, io.input, &s.x1)?;
            work.extend(in_part("self_attention", sa));
            let cross_q = l
                .cross_q
                .apply(engine, rows.total(), &s.x1, &s.attn, false)?;
            work.push(cross_q.in_part("cross_attention"));
            (&s.x1, 0, &s.attn, n * d)
        }
    };
    // Cross-attention to the memory tokens.
    let kv = View::rows(2 * d).batched(t * 2 * d);
    let cross = Attention::new(n, t, rows.heads, d / rows.heads)
        .batched(b)
        .views(
            View::rows(d).batched(q_batch),
            kv,
            kv.at(d),
            View::rows(d).batched(n * d),
        );
    let norm2 = LayerNorm {
        x_period: x1_period,
        ..LayerNorm::new(rows.total(), d, rows.eps)
    };
    let cross_work = vec![
        l.cross_kv.apply(engine, b * t, io.memory, &s.kv, false)?,
        cross.build(
            engine,
            AttentionIo {
                q,
                k: &s.kv,
                v: &s.kv,
                o: &s.proj,
            },
        )?,
        l.cross_out
            .apply(engine, rows.total(), &s.proj, &s.qkv, false)?,
        norm2.build(
            engine,
            LayerNormIo {
                x: x1,
                y: Some(&s.qkv),
                gamma: &l.norm2.gamma,
                beta: &l.norm2.beta,
                out: &s.x2,
            },
        )?,
    ];
    work.extend(in_part("cross_attention", cross_work));
    let ffn = l
        .feed_forward()
        .build(engine, rows, s, (&s.x2, io.output), io.norm3_beta)?;
    work.extend(in_part("ffn", ffn));
    Ok(work)
}
