//! The vocabulary encoder in training mode: `MemoryEffTransformer`, one post-norm
//! self-attention layer over every vocabulary entry, and its backward.

use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::attention::{Attention, AttentionBackward, AttentionBackwardIo, AttentionIo};
use crate::kernels::matmul::ReluBackward;
use crate::train::blocks::{TrainLinear, TrainNorm};
use crate::train::layout::ParamLayout;

/// `MemoryEffTransformer`: bias-free attention projections, post-norm, a ReLU feed-forward.
pub(super) struct VocabEncoder {
    to_q: TrainLinear,
    to_k: TrainLinear,
    to_v: TrainLinear,
    to_out: TrainLinear,
    linear1: TrainLinear,
    linear2: TrainLinear,
    norm1: TrainNorm,
    norm3: TrainNorm,
    heads: usize,
}

impl VocabEncoder {
    pub(super) fn load(
        engine: &Engine,
        layout: &ParamLayout,
        prefix: &str,
        d: usize,
        heads: usize,
    ) -> Result<Self> {
        let ffn = layout
            .get(&format!("{prefix}.linear1.weight"))
            .map(|e| e.shape[0])
            .ok_or_else(|| {
                Error::shape(
                    "training graph",
                    format!("the layout has no {prefix}.linear1"),
                )
            })?;
        let lin = |name: &str, shape, bias| {
            TrainLinear::load(engine, layout, &format!("{prefix}.{name}"), shape, bias)
        };
        let norm =
            |name: &str| TrainNorm::load(engine, layout, &format!("{prefix}.{name}"), d, 1e-5);
        Ok(Self {
            to_q: lin("self_attn.to_q", (d, d), false)?,
            to_k: lin("self_attn.to_k", (d, d), false)?,
            to_v: lin("self_attn.to_v", (d, d), false)?,
            to_out: lin("self_attn.to_out", (d, d), false)?,
            linear1: lin("linear1", (ffn, d), true)?,
            linear2: lin("linear2", (d, ffn), true)?,
            norm1: norm("norm1")?,
            norm3: norm("norm3")?,
            heads,
        })
    }

    pub(super) fn repack(&self, engine: &Engine, params: &[GpuTensor]) -> Result<Vec<Dispatch>> {
        let mut work = Vec::new();
        for l in [
            &self.to_q,
            &self.to_k,
            &self.to_v,
            &self.to_out,
            &self.linear1,
            &self.linear2,
        ] {
            work.extend(l.repack(engine, params)?);
        }
        work.extend(self.norm1.repack(engine, params)?);
        work.extend(self.norm3.repack(engine, params)?);
        Ok(work)
    }
}

/// The vocabulary encoder's activations.
pub(super) struct EncoderTape {
    x: GpuTensor,
    q: GpuTensor,
    k: GpuTensor,
    v: GpuTensor,
    attn: GpuTensor,
    proj: GpuTensor,
    x1: GpuTensor,
    hidden: GpuTensor,
    ff: GpuTensor,
}

impl VocabEncoder {
    pub(super) fn forward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        x: &GpuTensor,
        n: usize,
    ) -> Result<(Vec<Dispatch>, EncoderTape, GpuTensor)> {
        let d = self.to_q.out_features;
        let ffn = self.linear1.out_features;
        let mut t = |label: &str, w: usize| arena.tensor(label, &[n, w]);
        let (q, k, v) = (t("encoder q", d), t("encoder k", d), t("encoder v", d));
        let (attn, proj, x1) = (
            t("encoder attention", d),
            t("encoder projection", d),
            t("encoder x1", d),
        );
        let (hidden, ff, out) = (
            t("encoder hidden", ffn),
            t("encoder ffn out", d),
            t("encoder output", d),
        );
        // The official chunked softmax adds 1e-8 to each sum of exponentials, which are at
        // least 1 after the running maximum is taken out: below f32's resolution there.
        let attention = Attention::new(n, n, self.heads, d / self.heads);
        let work = vec![
            self.to_q.forward(engine, n, (x, &q), false)?,
            self.to_k.forward(engine, n, (x, &k), false)?,
            self.to_v.forward(engine, n, (x, &v), false)?,
            attention.build(
                engine,
                AttentionIo {
                    q: &q,
                    k: &k,
                    v: &v,
                    o: &attn,
                },
            )?,
            self.to_out.forward(engine, n, (&attn, &proj), false)?,
            self.norm1.forward(engine, n, (x, &proj, &x1))?,
            self.linear1.forward(engine, n, (&x1, &hidden), true)?,
            self.linear2.forward(engine, n, (&hidden, &ff), false)?,
            self.norm3.forward(engine, n, (&x1, &ff, &out))?,
        ];
        let tape = EncoderTape {
            x: x.clone(),
            q,
            k,
            v,
            attn,
            proj,
            x1,
            hidden,
            ff,
        };
        Ok((work, tape, out))
    }

    pub(super) fn backward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        grads: &[GpuTensor],
        t: &EncoderTape,
        d_out: &GpuTensor,
        n: usize,
    ) -> Result<(Vec<Dispatch>, GpuTensor)> {
        let d = self.to_q.out_features;
        let ffn = self.linear1.out_features;
        let mut work = Vec::new();
        let d_s3 = arena.tensor("encoder d ffn sum", &[n, d]);
        work.extend(
            self.norm3
                .backward(engine, arena, grads, n, (&t.x1, &t.ff, d_out, &d_s3))?,
        );
        let d_hidden = arena.tensor("encoder d hidden", &[n, ffn]);
        work.extend(self.linear2.backward(
            engine,
            arena,
            grads,
            n,
            (&t.hidden, &d_s3),
            Some((&d_hidden, None)),
        )?);
        work.push(ReluBackward { len: n * ffn }.build(engine, &t.hidden, &d_hidden)?);
        let d_x1 = arena.tensor("encoder d x1", &[n, d]);
        work.extend(self.linear1.backward(
            engine,
            arena,
            grads,
            n,
            (&t.x1, &d_hidden),
            Some((&d_x1, Some(&d_s3))),
        )?);
        let d_s1 = arena.tensor("encoder d attention sum", &[n, d]);
        work.extend(
            self.norm1
                .backward(engine, arena, grads, n, (&t.x, &t.proj, &d_x1, &d_s1))?,
        );
        let d_attn = arena.tensor("encoder d attention", &[n, d]);
        work.extend(self.to_out.backward(
            engine,
            arena,
            grads,
            n,
            (&t.attn, &d_s1),
            Some((&d_attn, None)),
        )?);
        let (d_q, d_k, d_v) = (
            arena.tensor("encoder d q", &[n, d]),
            arena.tensor("encoder d k", &[n, d]),
            arena.tensor("encoder d v", &[n, d]),
        );
        let stats = arena.tensor("encoder attention stats", &[self.heads * n * 2]);
        work.extend(
            AttentionBackward::packed(n, n, self.heads, d / self.heads, 1).build(
                engine,
                AttentionBackwardIo {
                    q: &t.q,
                    k: &t.k,
                    v: &t.v,
                    o: &t.attn,
                    d_o: &d_attn,
                    stats: &stats,
                    d_q: &d_q,
                    d_k: &d_k,
                    d_v: &d_v,
                },
            )?,
        );
        // dx = dq Wq + dk Wk + dv Wv + the residual's.
        let d_a = arena.tensor("encoder d x (q)", &[n, d]);
        work.extend(self.to_q.backward(
            engine,
            arena,
            grads,
            n,
            (&t.x, &d_q),
            Some((&d_a, Some(&d_s1))),
        )?);
        let d_b = arena.tensor("encoder d x (k)", &[n, d]);
        work.extend(self.to_k.backward(
            engine,
            arena,
            grads,
            n,
            (&t.x, &d_k),
            Some((&d_b, Some(&d_a))),
        )?);
        let d_x = arena.tensor("encoder d x", &[n, d]);
        work.extend(self.to_v.backward(
            engine,
            arena,
            grads,
            n,
            (&t.x, &d_v),
            Some((&d_x, Some(&d_b))),
        )?);
        Ok((work, d_x))
    }
}
