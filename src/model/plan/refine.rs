//! Refinement: the second decoder over the k candidates of each frame, its heads and score,
//! and the argmax that picks the plan.

use super::select::Selection;
use super::Ctx;
use crate::error::Result;
use crate::gpu::{Dispatch, GpuTensor};
use crate::kernels::gather::{Gather, GatherIo};
use crate::kernels::topk::{TopK, TopKIo};
use crate::model::heads::{Head, HeadRows};
use crate::model::layers::{decoder_layer, DecoderScratch, LayerIo, Rows};

pub(super) struct Refinement {
    /// Head logits of the last layer `[batch, 9, k]`, and of the earlier ones when asked for.
    pub logits: GpuTensor,
    pub layer_logits: Vec<GpuTensor>,
    pub scores: GpuTensor,
    /// Per frame: the best candidate's position among the k, its score and trajectory.
    pub best_idx: GpuTensor,
    pub best_val: GpuTensor,
    pub best_traj: GpuTensor,
    pub work: Vec<Dispatch>,
}

/// `all_layers` also runs the heads after every layer but the last (the official training-time
/// deep supervision), for inspection.
pub(super) fn build(
    ctx: &mut Ctx<'_>,
    sel: &Selection,
    memory: &GpuTensor,
    all_layers: bool,
) -> Result<Refinement> {
    let (g, cfg, engine, b) = (ctx.graph, ctx.cfg, ctx.engine, ctx.batch);
    let (k, d, t, pc) = (cfg.top_k, cfg.d_model, cfg.tokens(), cfg.pose_floats());
    let layers = g.refine_decoder.len();
    let arena = &mut ctx.arena;
    let scratch = DecoderScratch::new(arena, b * k, b * t, d, cfg.d_ffn);
    let between = [
        arena.tensor("refine a", &[b * k, d]),
        arena.tensor("refine b", &[b * k, d]),
    ];
    let head_scratch = g.refine_heads.scratch(engine, arena, k);
    let logits = arena.tensor("refinement logits", &[b, Head::COUNT, k]);
    let layer_logits: Vec<GpuTensor> = (0..if all_layers { layers - 1 } else { 0 })
        .map(|_| arena.tensor("refinement layer logits", &[b, Head::COUNT, k]))
        .collect();
    let scores = arena.tensor("refinement scores", &[b, k]);
    let best_idx = arena.tensor("best", &[b]);
    let best_val = arena.tensor("best score", &[b]);
    let best_traj = arena.tensor("best trajectory", &[b, pc]);
    let rows = Rows {
        batch: b,
        queries: k,
        heads: cfg.heads,
        eps: cfg.layer_norm_eps,
    };
    let head_rows = HeadRows {
        batch: b,
        n: k,
        chunk: k,
    };
    let mut work = Vec::new();
    for (i, layer) in g.refine_decoder.iter().enumerate() {
        let io = LayerIo {
            rows,
            tokens: t,
            input: if i == 0 {
                &sel.candidates
            } else {
                &between[(i - 1) % 2]
            },
            memory,
            output: &between[i % 2],
            cached_self: None,
            norm3_beta: None,
        };
        let stage = format!("refine.layer{i}");
        let layer_work = decoder_layer(engine, layer, &scratch, &io)?;
        work.extend(layer_work.into_iter().map(|d| d.in_stage(stage.clone())));
        if let Some(out) = layer_logits.get(i) {
            let heads =
                g.refine_heads
                    .build(engine, &head_scratch, head_rows, &between[i % 2], out)?;
            let stage = format!("refine.layer{i}.heads");
            work.extend(heads.into_iter().map(|d| d.in_stage(stage.clone())));
        }
    }
    let refined = &between[(layers - 1) % 2];
    let heads = g
        .refine_heads
        .build(engine, &head_scratch, head_rows, refined, &logits)?;
    work.extend(heads.into_iter().map(|d| d.in_stage("refine.heads")));
    let score = ctx.score(k, &logits, &scores)?;
    let argmax = TopK {
        n: k,
        k: 1,
        batch: b,
        in_batch: k,
    }
    .build(
        engine,
        TopKIo {
            values: &scores,
            indices: &best_idx,
            top_values: &best_val,
        },
    )?;
    let pick = Gather {
        rows: 1,
        row_len: pc,
        src_rows: k,
        batch: b,
        src_batch: k * pc,
    }
    .build(
        engine,
        GatherIo {
            src: &sel.trajectories,
            indices: &best_idx,
            dst: &best_traj,
        },
    )?;
    work.extend([score, argmax, pick].map(|d| d.in_stage("refine.score")));
    Ok(Refinement {
        logits,
        layer_logits,
        scores,
        best_idx,
        best_val,
        best_traj,
        work,
    })
}
