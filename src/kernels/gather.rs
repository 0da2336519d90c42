//! Row gather by index: the top-k queries and trajectories; and its backward, the scatter-add
//! of the gathered rows' gradient into the source's. Also [`Take`], scalars by index.

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const KERNEL: Kernel = Kernel {
    name: "gather",
    source: include_str!("../../shaders/gather.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<Params>(),
    host: &[],
    spec: &[],
};
pub(crate) const BACKWARD: Kernel = Kernel {
    name: "gather_backward",
    source: include_str!("../../shaders/gather_backward.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<Params>(),
    host: &[],
    spec: &[],
};
const WG: usize = 64;

/// Source rows and destination layout of a gather. Row lengths are in floats (multiple of 4).
#[derive(Copy, Clone, Debug)]
pub struct Gather {
    /// Rows gathered per batch row, one index each.
    pub rows: usize,
    /// Floats per row, source and destination alike.
    pub row_len: usize,
    /// Rows in each batch row's source; larger indices read its last row.
    pub src_rows: usize,
    /// Batch rows, each with its own indices.
    pub batch: usize,
    /// Floats between batch rows of the source; 0 when all batch rows share one source.
    pub src_batch: usize,
}

/// `dst[b, i] = src[b, indices[b * rows + i]]`, with `dst` rows packed.
#[derive(Copy, Clone)]
pub struct GatherIo<'a> {
    /// The rows to gather from.
    pub src: &'a GpuTensor,
    /// `[batch, rows]` source row indices (u32).
    pub indices: &'a GpuTensor,
    /// Receives `[batch, rows, row_len]` floats.
    pub dst: &'a GpuTensor,
}

impl Gather {
    /// Checks the row layout and the tensors' lengths, and records the dispatch.
    pub fn build(&self, engine: &Engine, io: GatherIo<'_>) -> Result<Dispatch> {
        self.record(engine, true, [io.src, io.indices, io.dst], 0.0)
    }

    /// Checks the layout as [`Gather::build`] does and records the scatter-add.
    pub fn build_backward(&self, engine: &Engine, io: GatherBackwardIo<'_>) -> Result<Dispatch> {
        // A source shared by the batch would take several rows' adds at once.
        require(
            self.batch == 1 || self.src_batch > 0,
            "gather backward",
            || "each batch row needs its own source rows (a multiple of 4 apart)".into(),
        )?;
        let flops = (self.batch * self.rows * self.row_len) as f64;
        self.record(engine, false, [io.d_src, io.indices, io.d_dst], flops)
    }

    /// The forward's and the backward's shared checks and dispatch over `[source side, indices,
    /// gathered side]`: the forward reads the source, the backward adds into it.
    fn record(
        &self,
        engine: &Engine,
        forward: bool,
        [source, idx, gathered]: [&GpuTensor; 3],
        flops: f64,
    ) -> Result<Dispatch> {
        let what = if forward { "gather" } else { "gather backward" };
        require(
            self.row_len.is_multiple_of(4) && self.row_len > 0,
            what,
            || {
                format!(
                    "row length {} must be a positive multiple of 4",
                    self.row_len
                )
            },
        )?;
        require(
            self.rows > 0 && self.src_rows > 0 && self.batch > 0,
            what,
            || "empty gather".into(),
        )?;
        require(self.src_batch.is_multiple_of(4), what, || {
            "source batch stride must be a multiple of 4".into()
        })?;
        require_len(
            &format!("{what} source"),
            source,
            (self.batch - 1) * self.src_batch + self.src_rows * self.row_len,
        )?;
        require_len(&format!("{what} indices"), idx, self.batch * self.rows)?;
        require_len(
            &format!("{what} destination"),
            gathered,
            self.batch * self.rows * self.row_len,
        )?;
        let params = Params {
            rows: to_u32(what, self.rows)?,
            row4: to_u32(what, self.row_len / 4)?,
            src_rows: to_u32(what, self.src_rows)?,
            idx_batch: to_u32(what, self.rows)?,
            src_batch: to_u32(what, self.src_batch / 4)?,
            dst_batch: to_u32(what, self.rows * self.row_len / 4)?,
            _pad: [0; 2],
        };
        let mut grid = grid_2d(groups(what, self.rows * self.row_len / 4, WG)?);
        grid[2] = to_u32(what, self.batch)?;
        let (kernel, tensors) = if forward {
            (&KERNEL, [source, idx, gathered])
        } else {
            (&BACKWARD, [gathered, idx, source])
        };
        engine.dispatch(DispatchDesc {
            kernel,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &tensors,
            groups: grid,
            flops,
        })
    }
}

/// The backward of a [`Gather`]: `d_src[b, indices[b, i]] += d_dst[b, i]`. The indices of one
/// batch row must be distinct (top-k's are); an index past the source adds nothing.
#[derive(Copy, Clone)]
pub struct GatherBackwardIo<'a> {
    /// `[batch, rows, row_len]`: the gathered rows' gradient.
    pub d_dst: &'a GpuTensor,
    /// `[batch, rows]` source row indices (u32), as the forward took them.
    pub indices: &'a GpuTensor,
    /// The source's gradient, added to.
    pub d_src: &'a GpuTensor,
}

uniform! {
    struct Params {
        rows: u32,
        row4: u32,
        src_rows: u32,
        idx_batch: u32,
        src_batch: u32,
        dst_batch: u32,
        _pad: [u32; 2],
    }
}

pub(crate) const TAKE: Kernel = Kernel {
    name: "take",
    source: include_str!("../../shaders/take.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<TakeParams>(),
    host: &[],
    spec: &[],
};

/// Scalars picked by index for several rows of values at once (the labels of each batch item's
/// top-k candidates, every metric together): `out[(h * batch + b) * k + i] = src[(h * batch +
/// b) * n + indices[b * k + i]]`; an index past `n` reads 0. No gradient flows through it.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Take {
    /// Values per source row.
    pub n: usize,
    /// Indices per batch item.
    pub k: usize,
    /// Batch items, each with its own indices.
    pub batch: usize,
    /// Rows of values per batch item (the metrics), sharing the indices.
    pub heads: usize,
}

impl Take {
    /// Checks the tensors and records the dispatch.
    pub fn build(
        &self,
        engine: &Engine,
        src: &GpuTensor,
        indices: &GpuTensor,
        out: &GpuTensor,
    ) -> Result<Dispatch> {
        let what = "take";
        let total = self.heads * self.batch * self.k;
        require(total > 0 && self.n > 0, what, || format!("empty {self:?}"))?;
        require_len("take source", src, self.heads * self.batch * self.n)?;
        require_len("take indices", indices, self.batch * self.k)?;
        require_len("take output", out, total)?;
        let params = TakeParams {
            n: to_u32(what, self.n)?,
            k: to_u32(what, self.k)?,
            batch: to_u32(what, self.batch)?,
            heads: to_u32(what, self.heads)?,
        };
        engine.dispatch(DispatchDesc {
            kernel: &TAKE,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[src, indices, out],
            groups: grid_2d(groups(what, total, 64)?),
            flops: 0.0,
        })
    }
}

uniform! {
    struct TakeParams {
        n: u32,
        k: u32,
        batch: u32,
        heads: u32,
    }
}
