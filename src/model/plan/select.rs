//! From stage 1 to the candidates: the nine heads over every query, the combined score, the
//! top-k, and the gathers of the chosen queries and vocabulary trajectories.

use super::Ctx;
use crate::error::Result;
use crate::gpu::{Dispatch, GpuTensor};
use crate::kernels::gather::{Gather, GatherIo};
use crate::kernels::topk::{SplitScratch, TopK, TopKIo};
use crate::model::heads::{Head, HeadRows};

pub(super) struct Selection {
    /// Stage-1 head logits `[batch, 9, n]` and scores `[batch, n]`.
    pub logits: GpuTensor,
    pub scores: GpuTensor,
    /// The top-k per frame (vocabulary indices, descending score), `[batch, k]`.
    pub top_idx: GpuTensor,
    pub top_val: GpuTensor,
    /// Their decoder rows `[batch * k, d]` and vocabulary trajectories `[batch * k, poses * 3]`.
    pub candidates: GpuTensor,
    pub trajectories: GpuTensor,
    pub work: Vec<Dispatch>,
}

pub(super) fn build(ctx: &mut Ctx<'_>, decoded: &GpuTensor) -> Result<Selection> {
    let (g, cfg, engine, b) = (ctx.graph, ctx.cfg, ctx.engine, ctx.batch);
    let (n, k, d, pc) = (cfg.vocab_size, cfg.top_k, cfg.d_model, cfg.pose_floats());
    let chunk = g.heads.chunk_rows(engine, n);
    let arena = &mut ctx.arena;
    let scratch = g.heads.scratch(engine, arena, chunk);
    let logits = arena.tensor("logits", &[b, Head::COUNT, n]);
    let scores = arena.tensor("scores", &[b, n]);
    let top_idx = arena.tensor("top-k indices", &[b, k]);
    let top_val = arena.tensor("top-k scores", &[b, k]);
    let candidates = arena.tensor("candidates", &[b * k, d]);
    let trajectories = arena.tensor("candidate trajectories", &[b * k, pc]);
    let heads = g.heads.build(
        engine,
        &scratch,
        HeadRows { batch: b, n, chunk },
        decoded,
        &logits,
    )?;
    let score = ctx.score(n, &logits, &scores)?;
    let selection = TopK {
        n,
        k,
        batch: b,
        in_batch: n,
    };
    let io = TopKIo {
        values: &scores,
        indices: &top_idx,
        top_values: &top_val,
    };
    // One workgroup per frame would leave a GPU nearly idle at batch 1: split each row.
    let parts = selection.parts();
    let top: Vec<Dispatch> = if parts > 1 {
        let scratch_idx = ctx.arena.tensor("top-k part winners", &[b * parts * k]);
        let scratch_val = ctx.arena.tensor("top-k part scores", &[b * parts * k]);
        let scratch = SplitScratch {
            indices: &scratch_idx,
            values: &scratch_val,
        };
        selection.build_split(engine, io, scratch)?.into()
    } else {
        vec![selection.build(engine, io)?]
    };
    let gather = |row_len, src_batch, src, dst| {
        Gather {
            rows: k,
            row_len,
            src_rows: n,
            batch: b,
            src_batch,
        }
        .build(
            engine,
            GatherIo {
                src,
                indices: &top_idx,
                dst,
            },
        )
    };
    let gathers = [
        gather(d, n * d, decoded, &candidates)?,
        gather(pc, 0, &g.vocab, &trajectories)?,
    ];
    let work = heads
        .into_iter()
        .map(|d| d.in_stage("stage1.heads"))
        .chain(std::iter::once(score.in_stage("stage1.score")))
        .chain(top.into_iter().chain(gathers).map(|d| d.in_stage("topk")))
        .collect();
    Ok(Selection {
        logits,
        scores,
        top_idx,
        top_val,
        candidates,
        trajectories,
        work,
    })
}
