//! Weights of the building blocks on the GPU, and the dispatches that apply them.

use crate::error::Result;
use crate::gpu::{Dispatch, Engine, GpuTensor, TensorAllocator};
use crate::kernels::attention::{Attention, View};
use crate::kernels::layernorm::{layer_norm_broadcast, Broadcast};
use crate::kernels::matmul::{BLayout, Matmul};
use crate::model::weights::WeightFile;

/// A Linear layer. The weight is kept transposed, `[in, out]` with each row zero-padded to a
/// multiple of 4 columns, and a frozen texture mirror: the fast GEMM reads `B` as `[K, N]`
/// through a texture.
pub struct Linear {
    pub weight: GpuTensor,
    pub bias: Option<GpuTensor>,
    pub out_features: usize,
    pub in_features: usize,
}

impl Linear {
    pub fn load(
        engine: &Engine,
        wf: &WeightFile,
        prefix: &str,
        out_features: usize,
        in_features: usize,
        bias: bool,
    ) -> Result<Self> {
        let w = wf.take(&format!("{prefix}.weight"), &[out_features, in_features])?;
        let b = if bias {
            Some(wf.take(&format!("{prefix}.bias"), &[out_features])?)
        } else {
            None
        };
        Self::from_data(engine, prefix, &w, b.as_deref(), out_features, in_features)
    }

    pub fn from_data(
        engine: &Engine,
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
            weight: engine.upload_weights(label, &transposed, &[in_features, stride])?,
            bias: b
                .map(|b| engine.upload_f32(label, b, &[out_features]))
                .transpose()?,
            out_features,
            in_features,
        })
    }

    pub fn product(&self, rows: usize) -> Matmul {
        Matmul::new(rows, self.out_features, self.in_features)
            .b_layout(BLayout::RowMajor)
            .b_stride(self.out_features.next_multiple_of(4))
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
        self.product(rows)
            .relu(relu)
            .build(engine, a, &self.weight, self.bias.as_ref(), c)
    }
}

pub struct Norm {
    pub gamma: GpuTensor,
    pub beta: GpuTensor,
}

impl Norm {
    pub fn load(engine: &Engine, wf: &WeightFile, prefix: &str, width: usize) -> Result<Self> {
        let g = wf.take(&format!("{prefix}.weight"), &[width])?;
        let b = wf.take(&format!("{prefix}.bias"), &[width])?;
        Ok(Self {
            gamma: engine.upload_f32(prefix, &g, &[width])?,
            beta: engine.upload_f32(prefix, &b, &[width])?,
        })
    }
}

/// `nn.TransformerDecoderLayer` (post-norm, ReLU), with `in_proj` split at load: the packed
/// Q/K/V projection for self-attention, and Q apart from K/V for cross-attention (their inputs
/// differ).
pub struct DecoderLayer {
    pub self_qkv: Linear,
    pub self_out: Linear,
    pub cross_q: Linear,
    pub cross_kv: Linear,
    pub cross_out: Linear,
    pub linear1: Linear,
    pub linear2: Linear,
    pub norm1: Norm,
    pub norm2: Norm,
    pub norm3: Norm,
}

impl DecoderLayer {
    pub fn load(
        engine: &Engine,
        wf: &WeightFile,
        prefix: &str,
        d: usize,
        ffn: usize,
    ) -> Result<Self> {
        let sa = format!("{prefix}.self_attn");
        let ca = format!("{prefix}.multihead_attn");
        let cross_w = wf.take(&format!("{ca}.in_proj_weight"), &[3 * d, d])?;
        let cross_b = wf.take(&format!("{ca}.in_proj_bias"), &[3 * d])?;
        let self_w = wf.take(&format!("{sa}.in_proj_weight"), &[3 * d, d])?;
        let self_b = wf.take(&format!("{sa}.in_proj_bias"), &[3 * d])?;
        Ok(Self {
            self_qkv: Linear::from_data(engine, &sa, &self_w, Some(&self_b), 3 * d, d)?,
            self_out: Linear::load(engine, wf, &format!("{sa}.out_proj"), d, d, true)?,
            cross_q: Linear::from_data(engine, &ca, &cross_w[..d * d], Some(&cross_b[..d]), d, d)?,
            cross_kv: Linear::from_data(
                engine,
                &ca,
                &cross_w[d * d..],
                Some(&cross_b[d..]),
                2 * d,
                d,
            )?,
            cross_out: Linear::load(engine, wf, &format!("{ca}.out_proj"), d, d, true)?,
            linear1: Linear::load(engine, wf, &format!("{prefix}.linear1"), ffn, d, true)?,
            linear2: Linear::load(engine, wf, &format!("{prefix}.linear2"), d, ffn, true)?,
            norm1: Norm::load(engine, wf, &format!("{prefix}.norm1"), d)?,
            norm2: Norm::load(engine, wf, &format!("{prefix}.norm2"), d)?,
            norm3: Norm::load(engine, wf, &format!("{prefix}.norm3"), d)?,
        })
    }
}

/// Scratch shared by every decoder layer of one stage.
pub struct DecoderScratch {
    pub qkv: GpuTensor,
    pub attn: GpuTensor,
    pub proj: GpuTensor,
    pub x1: GpuTensor,
    pub x2: GpuTensor,
    pub hidden: GpuTensor,
    pub kv: GpuTensor,
}

impl DecoderScratch {
    pub fn new(
        alloc: &mut TensorAllocator,
        rows: usize,
        mem_rows: usize,
        d: usize,
        ffn: usize,
    ) -> Result<Self> {
        Ok(Self {
            qkv: alloc.tensor("decoder qkv", &[rows, 3 * d])?,
            attn: alloc.tensor("decoder attention", &[rows, d])?,
            proj: alloc.tensor("decoder projection", &[rows, d])?,
            x1: alloc.tensor("decoder x1", &[rows, d])?,
            x2: alloc.tensor("decoder x2", &[rows, d])?,
            hidden: alloc.tensor("decoder hidden", &[rows, ffn])?,
            kv: alloc.tensor("decoder memory kv", &[mem_rows, 2 * d])?,
        })
    }
}

/// What one decoder layer reads and writes.
pub struct LayerIo<'a> {
    pub batch: usize,
    /// Queries per batch item.
    pub queries: usize,
    /// Memory tokens per batch item.
    pub tokens: usize,
    pub heads: usize,
    pub eps: f32,
    pub input: &'a GpuTensor,
    pub memory: &'a GpuTensor,
    pub output: &'a GpuTensor,
    /// Input-independent results of the self-attention block and of the cross-attention query
    /// projection (`[queries, d]` each, shared by the batch): when given, the layer starts at
    /// cross-attention.
    pub cached_self: Option<(&'a GpuTensor, &'a GpuTensor)>,
    /// A beta row per batch item for the last LayerNorm (the status encoding folded in).
    pub norm3_beta: Option<&'a GpuTensor>,
}

/// Labels dispatches `"{part}/{kernel}"` so profiles can split a layer into its sub-blocks.
pub fn part(name: &str, work: Vec<Dispatch>) -> Vec<Dispatch> {
    work.into_iter()
        .map(|d| {
            let kernel = d.label().split("::").next().unwrap_or("").to_string();
            d.with_label(format!("{name}/{kernel}"))
        })
        .collect()
}

/// The self-attention sub-block `norm(x + out(SA(qkv(x))))` over `batch * n` rows into `dst`.
#[allow(clippy::too_many_arguments)]
pub fn self_attention_block(
    engine: &Engine,
    qkv_proj: &Linear,
    out_proj: &Linear,
    norm: &Norm,
    s: &DecoderScratch,
    batch: usize,
    n: usize,
    heads: usize,
    eps: f32,
    x: &GpuTensor,
    dst: &GpuTensor,
) -> Result<Vec<Dispatch>> {
    let d = out_proj.out_features;
    let rows = batch * n;
    let qkv = View::rows(3 * d).batched(n * 3 * d);
    let mut attn = Attention::new(n, n, heads, d / heads);
    attn.batch = batch;
    Ok(vec![
        qkv_proj.apply(engine, rows, x, &s.qkv, false)?,
        attn.build(
            engine,
            &s.qkv,
            qkv,
            &s.qkv,
            qkv.at(d),
            &s.qkv,
            qkv.at(2 * d),
            &s.attn,
            View::rows(d).batched(n * d),
        )?,
        out_proj.apply(engine, rows, &s.attn, &s.proj, false)?,
        layer_norm_broadcast(
            engine,
            rows,
            d,
            eps,
            x,
            Some(&s.proj),
            &norm.gamma,
            &norm.beta,
            dst,
            Broadcast::default(),
        )?,
    ])
}

/// The feed-forward sub-block `norm(x + lin2(relu(lin1(x))))`; `beta` replaces the norm's beta
/// with one row per `beta_period` rows when given.
#[allow(clippy::too_many_arguments)]
pub fn feed_forward_block(
    engine: &Engine,
    lin1: &Linear,
    lin2: &Linear,
    norm: &Norm,
    s: &DecoderScratch,
    rows: usize,
    eps: f32,
    x: &GpuTensor,
    dst: &GpuTensor,
    beta: Option<(&GpuTensor, usize)>,
) -> Result<Vec<Dispatch>> {
    let d = lin2.out_features;
    let (beta, beta_period) = beta.unwrap_or((&norm.beta, 0));
    Ok(vec![
        lin1.apply(engine, rows, x, &s.hidden, true)?,
        lin2.apply(engine, rows, &s.hidden, &s.proj, false)?,
        layer_norm_broadcast(
            engine,
            rows,
            d,
            eps,
            x,
            Some(&s.proj),
            &norm.gamma,
            beta,
            dst,
            Broadcast {
                x_period: 0,
                beta_period,
            },
        )?,
    ])
}

pub fn decoder_layer(
    engine: &Engine,
    l: &DecoderLayer,
    s: &DecoderScratch,
    io: &LayerIo<'_>,
) -> Result<Vec<Dispatch>> {
    let d = l.self_out.out_features;
    let (b, n, t) = (io.batch, io.queries, io.tokens);
    let rows = b * n;
    let mut work = Vec::new();
    // Self-attention, unless it was cached at load.
    let (x1, x1_period, q, q_batch) = match io.cached_self {
        Some((x1, q)) => (x1, n, q, 0),
        None => {
            work.extend(part(
                "self_attention",
                self_attention_block(
                    engine,
                    &l.self_qkv,
                    &l.self_out,
                    &l.norm1,
                    s,
                    b,
                    n,
                    io.heads,
                    io.eps,
                    io.input,
                    &s.x1,
                )?,
            ));
            work.extend(part(
                "cross_attention",
                vec![l.cross_q.apply(engine, rows, &s.x1, &s.attn, false)?],
            ));
            (&s.x1, 0, &s.attn, n * d)
        }
    };
    // Cross-attention to the memory tokens.
    let mut cross_work = vec![];
    cross_work.push(l.cross_kv.apply(engine, b * t, io.memory, &s.kv, false)?);
    let mut cross = Attention::new(n, t, io.heads, d / io.heads);
    cross.batch = b;
    let kv = View::rows(2 * d).batched(t * 2 * d);
    cross_work.push(cross.build(
        engine,
        q,
        View::rows(d).batched(q_batch),
        &s.kv,
        kv,
        &s.kv,
        kv.at(d),
        &s.proj,
        View::rows(d).batched(n * d),
    )?);
    cross_work.push(l.cross_out.apply(engine, rows, &s.proj, &s.qkv, false)?);
    cross_work.push(layer_norm_broadcast(
        engine,
        rows,
        d,
        io.eps,
        x1,
        Some(&s.qkv),
        &l.norm2.gamma,
        &l.norm2.beta,
        &s.x2,
        Broadcast {
            x_period: x1_period,
            beta_period: 0,
        },
    )?);
    work.extend(part("cross_attention", cross_work));
    work.extend(part(
        "ffn",
        feed_forward_block(
            engine,
            &l.linear1,
            &l.linear2,
            &l.norm3,
            s,
            rows,
            io.eps,
            &s.x2,
            io.output,
            io.norm3_beta.map(|b| (b, n)),
        )?,
    ));
    Ok(work)
}
