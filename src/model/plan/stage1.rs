//! Stage 1: the decoder over every vocabulary query of every frame, with cross-attention to the
//! frame's memory tokens. Layer 0 starts from the cached vocabulary branch; the last layer's
//! LayerNorm adds the status encoding through its per-frame beta.

use super::features::Features;
use super::vocabulary::Vocabulary;
use super::Ctx;
use crate::error::Result;
use crate::gpu::{Dispatch, GpuTensor};
use crate::model::layers::{decoder_layer, DecoderScratch, LayerIo, Rows};

pub(super) struct Stage1 {
    /// Decoder output plus status, `[batch * n, d]`.
    pub decoded: GpuTensor,
    pub work: Vec<Dispatch>,
}

pub(super) fn build(ctx: &mut Ctx<'_>, vocab: &Vocabulary, feats: &Features) -> Result<Stage1> {
    let (g, cfg, engine, b) = (ctx.graph, ctx.cfg, ctx.engine, ctx.batch);
    let (n, d, t) = (cfg.vocab_size, cfg.d_model, cfg.tokens());
    let arena = &mut ctx.arena;
    let scratch = DecoderScratch::new(arena, b * n, b * t, d, cfg.d_ffn);
    let between = [
        arena.tensor("stage-1 a", &[b * n, d]),
        arena.tensor("stage-1 b", &[b * n, d]),
    ];
    let decoded = arena.tensor("decoded", &[b * n, d]);
    let rows = Rows {
        batch: b,
        queries: n,
        heads: cfg.heads,
        eps: cfg.layer_norm_eps,
    };
    let layers = g.decoder.len();
    let mut work = Vec::new();
    for (i, layer) in g.decoder.iter().enumerate() {
        let last = i + 1 == layers;
        let io = LayerIo {
            rows,
            tokens: t,
            input: if i == 0 {
                &vocab.queries
            } else {
                &between[(i - 1) % 2]
            },
            memory: &feats.memory,
            output: if last { &decoded } else { &between[i % 2] },
            cached_self: (i == 0).then_some((&vocab.queries, &vocab.cross_queries)),
            norm3_beta: last.then_some(&feats.beta),
        };
        let stage = format!("stage1.layer{i}");
        let layer_work = decoder_layer(engine, layer, &scratch, &io)?;
        work.extend(layer_work.into_iter().map(|d| d.in_stage(stage.clone())));
    }
    Ok(Stage1 { decoded, work })
}
