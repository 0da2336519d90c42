//! The image side of a frame: the backbone, the pool to the anchor grid, and the memory tokens
//! both decoders attend to; and the status encoding, folded into the last stage-1 LayerNorm.

use super::Ctx;
use crate::error::Result;
use crate::gpu::{Dispatch, GpuTensor};
use crate::kernels::pool::{Pool, PoolIo, PoolOp};

pub(super) struct Features {
    /// The feature map on the anchor grid, `[batch, rows, cols, channels]` (when no pooling is
    /// needed, a backbone buffer that may be longer).
    pub features: GpuTensor,
    /// Stage-1 memory (keyval embedding added) and the refinement's, `[batch * tokens, d]`.
    pub memory: GpuTensor,
    pub refine_memory: GpuTensor,
    /// The last stage-1 LayerNorm's beta with the status encoding added, `[batch, d]`.
    pub beta: GpuTensor,
    pub work: Vec<Dispatch>,
}

pub(super) fn build(ctx: &mut Ctx<'_>, input: &GpuTensor, status: &GpuTensor) -> Result<Features> {
    let (g, cfg, engine, b) = (ctx.graph, ctx.cfg, ctx.engine, ctx.batch);
    let (d, t, c) = (cfg.d_model, cfg.tokens(), g.backbone.out_channels());
    let size = cfg.image_size();
    let (mut backbone, map) = g.backbone.build(engine, &mut ctx.arena, (b, size), input)?;
    let grid = cfg.anchor_grid();
    let features = if map.size == grid && map.is_packed() {
        map.tensor
    } else {
        let pooled = ctx
            .arena
            .tensor("pooled features", &[b, grid.height, grid.width, c]);
        let pool = Pool::new(PoolOp::AdaptiveAvg { out: grid }, b, map.size, c)
            .reading(map.offset, map.image_stride);
        backbone.push(pool.build(
            engine,
            PoolIo {
                input: &map.tensor,
                output: &pooled,
            },
        )?);
        pooled
    };
    let memory = ctx.arena.tensor("memory", &[b * t, d]);
    let refine_memory = ctx.arena.tensor("refinement memory", &[b * t, d]);
    let beta = ctx.arena.tensor("status beta", &[b, d]);
    let projections = [
        g.downscale
            .product(t)
            .batched(b, t * c, 0, t * d)
            .build(engine, g.downscale.io(&features, &memory).addend(&g.keyval))?,
        g.refine_downscale
            .apply(engine, b * t, &features, &refine_memory, false)?,
        g.status.apply(engine, b, status, &beta, false)?,
    ];
    let work = backbone
        .into_iter()
        .map(|d| d.in_stage("backbone"))
        .chain(projections.into_iter().map(|d| d.in_stage("memory")))
        .collect();
    Ok(Features {
        features,
        memory,
        refine_memory,
        beta,
        work,
    })
}
