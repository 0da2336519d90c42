//! `nn.TransformerDecoderLayer` in training mode over page-backed parameters: the forward,
//! and the whole backward (self- and cross-attention flash-style, the post-norm LayerNorms, the
//! feed-forward, the memory's gradient summed over the layers that share it).

use crate::error::Result;
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::attention::{
    Attention, AttentionBackward, AttentionBackwardIo, AttentionIo, View,
};
use crate::kernels::matmul::ReluBackward;
use crate::train::blocks::{Place, TrainLinear, TrainNorm};
use crate::train::layout::ParamLayout;

/// `nn.TransformerDecoderLayer(d, heads, ffn, dropout=0, batch_first=True)`: self-attention,
/// cross-attention to the memory, feed-forward, each followed by its residual LayerNorm.
pub struct TrainDecoderLayer {
    d: usize,
    heads: usize,
    ffn: usize,
    self_qkv: TrainLinear,
    self_out: TrainLinear,
    cross_q: TrainLinear,
    cross_kv: TrainLinear,
    cross_out: TrainLinear,
    linear1: TrainLinear,
    linear2: TrainLinear,
    norm1: TrainNorm,
    norm2: TrainNorm,
    norm3: TrainNorm,
}

/// The shape of one decoder layer's run: `batch` items of `queries` query rows and `tokens`
/// memory rows.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct DecoderRows {
    /// Batch items.
    pub batch: usize,
    /// Query rows per item.
    pub queries: usize,
    /// Memory rows per item.
    pub tokens: usize,
}

/// One layer's forward, recorded, with what its backward reads.
pub struct DecoderTape {
    /// The forward.
    pub forward: Vec<Dispatch>,
    /// `[batch * queries, d]`.
    pub output: GpuTensor,
    rows: DecoderRows,
    input: GpuTensor,
    memory: GpuTensor,
    saved: Saved,
}

/// A decoder layer's activations, kept from its forward to its backward.
struct Saved {
    qkv: GpuTensor,
    attn: GpuTensor,
    proj: GpuTensor,
    x1: GpuTensor,
    q2: GpuTensor,
    kv: GpuTensor,
    cross: GpuTensor,
    proj2: GpuTensor,
    x2: GpuTensor,
    hidden: GpuTensor,
    ff: GpuTensor,
}

/// One layer's backward, recorded.
pub struct DecoderBackward {
    /// The dispatches.
    pub backward: Vec<Dispatch>,
    /// The gradient of the layer's input queries.
    pub d_input: GpuTensor,
    /// The gradient of the memory: this layer's, plus the one given to
    /// [`TrainDecoderLayer::backward`].
    pub d_memory: GpuTensor,
}

impl TrainDecoderLayer {
    /// The layer at `prefix` (`...layers.{i}`) of `layout`.
    pub fn load(
        engine: &Engine,
        layout: &ParamLayout,
        prefix: &str,
        (d, heads, ffn): (usize, usize, usize),
    ) -> Result<Self> {
        let lin = |name: &str, shape| {
            TrainLinear::load(engine, layout, &format!("{prefix}.{name}"), shape, true)
        };
        let norm =
            |name: &str| TrainNorm::load(engine, layout, &format!("{prefix}.{name}"), d, 1e-5);
        let in_proj = |attn: &str| -> Result<(Place, Place)> {
            Ok((
                Place::of(
                    layout,
                    &format!("{prefix}.{attn}.in_proj_weight"),
                    &[3 * d, d],
                )?,
                Place::of(layout, &format!("{prefix}.{attn}.in_proj_bias"), &[3 * d])?,
            ))
        };
        let (sw, sb) = in_proj("self_attn")?;
        let (cw, cb) = in_proj("multihead_attn")?;
        let label = |what: &str| format!("{prefix} {what}");
        Ok(Self {
            d,
            heads,
            ffn,
            self_qkv: TrainLinear::new(engine, &label("self qkv"), (3 * d, d), sw, Some(sb))?,
            self_out: lin("self_attn.out_proj", (d, d))?,
            cross_q: TrainLinear::new(engine, &label("cross q"), (d, d), cw, Some(cb))?,
            cross_kv: TrainLinear::new(
                engine,
                &label("cross kv"),
                (2 * d, d),
                cw.skip(d * d),
                Some(cb.skip(d)),
            )?,
            cross_out: lin("multihead_attn.out_proj", (d, d))?,
            linear1: lin("linear1", (ffn, d))?,
            linear2: lin("linear2", (d, ffn))?,
            norm1: norm("norm1")?,
            norm2: norm("norm2")?,
            norm3: norm("norm3")?,
        })
    }

    fn linears(&self) -> [&TrainLinear; 7] {
        [
            &self.self_qkv,
            &self.self_out,
            &self.cross_q,
            &self.cross_kv,
            &self.cross_out,
            &self.linear1,
            &self.linear2,
        ]
    }

    /// The copies out of the parameter pages.
    pub fn repack(&self, engine: &Engine, params: &[GpuTensor]) -> Result<Vec<Dispatch>> {
        let mut work = Vec::new();
        for l in self.linears() {
            work.extend(l.repack(engine, params)?);
        }
        for n in [&self.norm1, &self.norm2, &self.norm3] {
            work.extend(n.repack(engine, params)?);
        }
        Ok(work)
    }

    /// Records the layer's forward over `input` (`[batch * queries, d]`) and `memory`
    /// (`[batch * tokens, d]`).
    pub fn forward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        rows: DecoderRows,
        (input, memory): (&GpuTensor, &GpuTensor),
    ) -> Result<DecoderTape> {
        let (d, ffn, heads) = (self.d, self.ffn, self.heads);
        let (b, n, t) = (rows.batch, rows.queries, rows.tokens);
        let (m, mt) = (b * n, b * t);
        let hd = d / heads;
        let mut take = |label: &str, r: usize, w: usize| arena.tensor(label, &[r, w]);
        let qkv = take("decoder qkv", m, 3 * d);
        let attn = take("decoder self attention", m, d);
        let proj = take("decoder self projection", m, d);
        let x1 = take("decoder x1", m, d);
        let q2 = take("decoder cross q", m, d);
        let kv = take("decoder memory kv", mt, 2 * d);
        let cross = take("decoder cross attention", m, d);
        let proj2 = take("decoder cross projection", m, d);
        let x2 = take("decoder x2", m, d);
        let hidden = take("decoder hidden", m, ffn);
        let ff = take("decoder ffn out", m, d);
        let output = take("decoder output", m, d);

        let qkv_view = View::rows(3 * d).batched(n * 3 * d);
        let packed = |r: usize| View::rows(d).batched(r * d);
        let kv_view = View::rows(2 * d).batched(t * 2 * d);
        let self_attention = Attention::new(n, n, heads, hd).batched(b).views(
            qkv_view,
            qkv_view.at(d),
            qkv_view.at(2 * d),
            packed(n),
        );
        let cross_attention = Attention::new(n, t, heads, hd).batched(b).views(
            packed(n),
            kv_view,
            kv_view.at(d),
            packed(n),
        );
        let forward = vec![
            self.self_qkv.forward(engine, m, (input, &qkv), false)?,
            self_attention.build(
                engine,
                AttentionIo {
                    q: &qkv,
                    k: &qkv,
                    v: &qkv,
                    o: &attn,
                },
            )?,
            self.self_out.forward(engine, m, (&attn, &proj), false)?,
            self.norm1.forward(engine, m, (input, &proj, &x1))?,
            self.cross_q.forward(engine, m, (&x1, &q2), false)?,
            self.cross_kv.forward(engine, mt, (memory, &kv), false)?,
            cross_attention.build(
                engine,
                AttentionIo {
                    q: &q2,
                    k: &kv,
                    v: &kv,
                    o: &cross,
                },
            )?,
            self.cross_out.forward(engine, m, (&cross, &proj2), false)?,
            self.norm2.forward(engine, m, (&x1, &proj2, &x2))?,
            self.linear1.forward(engine, m, (&x2, &hidden), true)?,
            self.linear2.forward(engine, m, (&hidden, &ff), false)?,
            self.norm3.forward(engine, m, (&x2, &ff, &output))?,
        ];

        Ok(DecoderTape {
            forward,
            output,
            rows,
            input: input.clone(),
            memory: memory.clone(),
            saved: Saved {
                qkv,
                attn,
                proj,
                x1,
                q2,
                kv,
                cross,
                proj2,
                x2,
                hidden,
                ff,
            },
        })
    }

    /// Records the backward of `tape` from `d_output`, the gradient of its output: adds every
    /// parameter's gradient to `grads`, writes the input's gradient, and the memory's plus
    /// `d_memory_so_far` (the layers after this one, which share the memory) when given.
    pub fn backward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        grads: &[GpuTensor],
        tape: &DecoderTape,
        d_output: &GpuTensor,
        d_memory_so_far: Option<&GpuTensor>,
    ) -> Result<DecoderBackward> {
        let (d, ffn, heads) = (self.d, self.ffn, self.heads);
        let rows = tape.rows;
        let (b, n, t) = (rows.batch, rows.queries, rows.tokens);
        let (m, mt) = (b * n, b * t);
        let hd = d / heads;
        let (input, memory) = (&tape.input, &tape.memory);
        let Saved {
            qkv,
            attn,
            proj,
            x1,
            q2,
            kv,
            cross,
            proj2,
            x2,
            hidden,
            ff,
        } = &tape.saved;
        let qkv_view = View::rows(3 * d).batched(n * 3 * d);
        let packed = |r: usize| View::rows(d).batched(r * d);
        let kv_view = View::rows(2 * d).batched(t * 2 * d);

        let g = |arena: &mut Arena, label: &str, w: usize, r: usize| arena.tensor(label, &[r, w]);
        let mut backward = Vec::new();
        // Feed-forward block.
        let d_s3 = g(arena, "decoder d ffn sum", d, m);
        backward.extend(
            self.norm3
                .backward(engine, arena, grads, m, (x2, ff, d_output, &d_s3))?,
        );
        let d_hidden = g(arena, "decoder d hidden", ffn, m);
        backward.extend(self.linear2.backward(
            engine,
            arena,
            grads,
            m,
            (hidden, &d_s3),
            Some((&d_hidden, None)),
        )?);
        backward.push(ReluBackward { len: m * ffn }.build(engine, hidden, &d_hidden)?);
        let d_x2 = g(arena, "decoder d x2", d, m);
        backward.extend(self.linear1.backward(
            engine,
            arena,
            grads,
            m,
            (x2, &d_hidden),
            Some((&d_x2, Some(&d_s3))),
        )?);
        // Cross-attention block.
        let d_s2 = g(arena, "decoder d cross sum", d, m);
        backward.extend(
            self.norm2
                .backward(engine, arena, grads, m, (x1, proj2, &d_x2, &d_s2))?,
        );
        let d_cross = g(arena, "decoder d cross attention", d, m);
        backward.extend(self.cross_out.backward(
            engine,
            arena,
            grads,
            m,
            (cross, &d_s2),
            Some((&d_cross, None)),
        )?);
        let d_q2 = g(arena, "decoder d cross q", d, m);
        let d_kv = g(arena, "decoder d memory kv", 2 * d, mt);
        let cross_stats = arena.tensor("decoder cross attention stats", &[b * heads * n * 2]);
        let cross_back = AttentionBackward {
            q: packed(n),
            k: kv_view,
            v: kv_view.at(d),
            o: packed(n),
            d_o: packed(n),
            d_q: packed(n),
            d_k: kv_view,
            d_v: kv_view.at(d),
            ..AttentionBackward::packed(n, t, heads, hd, b)
        };
        backward.extend(cross_back.build(
            engine,
            AttentionBackwardIo {
                q: q2,
                k: kv,
                v: kv,
                o: cross,
                d_o: &d_cross,
                stats: &cross_stats,
                d_q: &d_q2,
                d_k: &d_kv,
                d_v: &d_kv,
            },
        )?);
        // The memory feeds every layer of the decoder: its gradient is this layer's plus what
        // the layers after it gave.
        let d_memory = g(arena, "decoder d memory", d, mt);
        backward.extend(self.cross_kv.backward(
            engine,
            arena,
            grads,
            mt,
            (memory, &d_kv),
            Some((&d_memory, d_memory_so_far)),
        )?);
        let d_x1 = g(arena, "decoder d x1", d, m);
        backward.extend(self.cross_q.backward(
            engine,
            arena,
            grads,
            m,
            (x1, &d_q2),
            Some((&d_x1, Some(&d_s2))),
        )?);
        // Self-attention block.
        let d_s1 = g(arena, "decoder d self sum", d, m);
        backward.extend(self.norm1.backward(
            engine,
            arena,
            grads,
            m,
            (input, proj, &d_x1, &d_s1),
        )?);
        let d_attn = g(arena, "decoder d self attention", d, m);
        backward.extend(self.self_out.backward(
            engine,
            arena,
            grads,
            m,
            (attn, &d_s1),
            Some((&d_attn, None)),
        )?);
        let d_qkv = g(arena, "decoder d qkv", 3 * d, m);
        let self_stats = arena.tensor("decoder self attention stats", &[b * heads * n * 2]);
        let self_back = AttentionBackward {
            q: qkv_view,
            k: qkv_view.at(d),
            v: qkv_view.at(2 * d),
            d_q: qkv_view,
            d_k: qkv_view.at(d),
            d_v: qkv_view.at(2 * d),
            ..AttentionBackward::packed(n, n, heads, hd, b)
        };
        backward.extend(self_back.build(
            engine,
            AttentionBackwardIo {
                q: qkv,
                k: qkv,
                v: qkv,
                o: attn,
                d_o: &d_attn,
                stats: &self_stats,
                d_q: &d_qkv,
                d_k: &d_qkv,
                d_v: &d_qkv,
            },
        )?);
        let d_input = g(arena, "decoder d input", d, m);
        backward.extend(self.self_qkv.backward(
            engine,
            arena,
            grads,
            m,
            (input, &d_qkv),
            Some((&d_input, Some(&d_s1))),
        )?);
        Ok(DecoderBackward {
            backward,
            d_input,
            d_memory,
        })
    }
}
