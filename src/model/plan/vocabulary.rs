//! The vocabulary branch: what the decoder's queries are before any frame is seen. The
//! embedding of every vocabulary trajectory, its encoder, layer 0's self-attention block and
//! layer 0's cross-attention query projection depend only on the weights; the plan runs them
//! once at load (or, to check that cache, first in every frame).

use super::Ctx;
use crate::error::Result;
use crate::gpu::{Dispatch, GpuTensor};
use crate::model::layers::{DecoderScratch, Rows};

pub(super) struct Vocabulary {
    /// Layer 0's queries after its self-attention block, `[n, d]`.
    pub queries: GpuTensor,
    /// Their cross-attention query projection, `[n, d]`.
    pub cross_queries: GpuTensor,
    pub work: Vec<Dispatch>,
}

pub(super) fn build(ctx: &mut Ctx<'_>) -> Result<Vocabulary> {
    let (g, cfg, engine) = (ctx.graph, ctx.cfg, ctx.engine);
    let (n, d) = (cfg.vocab_size, cfg.d_model);
    let arena = &mut ctx.arena;
    let hidden = arena.tensor("vocabulary hidden", &[n, g.pos_embed0.out_features]);
    let embedded = arena.tensor("vocabulary embedding", &[n, d]);
    let x1 = arena.tensor("vocabulary encoder x1", &[n, d]);
    let encoded = arena.tensor("vocabulary encoded", &[n, d]);
    let queries = arena.tensor("layer-0 queries", &[n, d]);
    let cross_queries = arena.tensor("layer-0 cross queries", &[n, d]);
    let scratch = DecoderScratch::new(arena, n, 1, d, cfg.d_ffn);
    let rows = Rows {
        batch: 1,
        queries: n,
        heads: cfg.heads,
        eps: cfg.layer_norm_eps,
    };
    let embedding = vec![
        g.pos_embed0.apply(engine, n, &g.vocab, &hidden, true)?,
        g.pos_embed2.apply(engine, n, &hidden, &embedded, false)?,
    ];
    let mut encoder = g
        .encoder
        .self_attention()
        .build(engine, rows, &scratch, &embedded, &x1)?;
    encoder.extend(g.encoder.feed_forward().build(
        engine,
        rows,
        &scratch,
        (&x1, &encoded),
        None,
    )?);
    let layer0 = &g.decoder[0];
    let mut self_attention = layer0
        .self_attention()
        .build(engine, rows, &scratch, &encoded, &queries)?;
    self_attention.push(
        layer0
            .cross_q
            .apply(engine, n, &queries, &cross_queries, false)?,
    );
    let work = embedding
        .into_iter()
        .map(|d| d.in_stage("vocab_embedding"))
        .chain(encoder.into_iter().map(|d| d.in_stage("vocab_encoder")))
        .chain(
            self_attention
                .into_iter()
                .map(|d| d.in_stage("stage1.layer0").in_part("self_attention")),
        )
        .collect();
    Ok(Vocabulary {
        queries,
        cross_queries,
        work,
    })
}
