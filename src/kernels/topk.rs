//! Top-k selection per batch row (descending, ties to the lower index, NaN last): one workgroup
//! per row, or split over parts of each row and merged, so a single frame's selection spreads
//! over the GPU.

use super::{require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const KERNEL: Kernel = Kernel {
    name: "topk",
    source: include_str!("../../shaders/topk.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
        Access::Read,
    ],
    params: UniformLayout::of::<Params>(),
    host: &[("KMAX", MAX_K as u32)],
    spec: &[],
};

/// Largest k the kernel sorts in workgroup memory.
pub const MAX_K: usize = 1024;

/// The `k` largest of `n` values in each of `batch` rows (row `b` at `b * in_batch`).
#[derive(Copy, Clone, Debug)]
pub struct TopK {
    /// Values per row.
    pub n: usize,
    /// Values kept per row, 1 to `min(n, MAX_K)`.
    pub k: usize,
    /// Rows, each selected from independently.
    pub batch: usize,
    /// Floats between rows of the input (at least `n`).
    pub in_batch: usize,
}

/// `indices` (u32) and `top_values` get `k` entries per row, at `b * k`.
#[derive(Copy, Clone)]
pub struct TopKIo<'a> {
    /// The rows to select from.
    pub values: &'a GpuTensor,
    /// Receives the positions (within the row) of each row's `k` largest values, largest first.
    pub indices: &'a GpuTensor,
    /// Receives those values, in the same order.
    pub top_values: &'a GpuTensor,
}

/// The split selection's intermediate winners, `[batch * parts * k]` each
/// (see [`TopK::parts`]).
#[derive(Copy, Clone)]
pub struct SplitScratch<'a> {
    /// Winner positions within their part.
    pub indices: &'a GpuTensor,
    /// Winner values.
    pub values: &'a GpuTensor,
}

impl TopK {
    /// Most parts a row is split into.
    pub const MAX_PARTS: usize = 16;

    fn check(&self, io: &TopKIo<'_>) -> Result<()> {
        let what = "topk";
        let TopK {
            n,
            k,
            batch,
            in_batch,
        } = *self;
        require(k > 0 && k <= n && k <= MAX_K, what, || {
            format!("k = {k} must be in 1..=min(n = {n}, {MAX_K})")
        })?;
        require(batch > 0 && in_batch >= n, what, || {
            format!("row stride {in_batch} shorter than n = {n}")
        })?;
        require_len("topk values", io.values, (batch - 1) * in_batch + n)?;
        require_len("topk indices", io.indices, batch * k)?;
        require_len("topk output values", io.top_values, batch * k)
    }

    fn dispatch(
        &self,
        engine: &Engine,
        io: TopKIo<'_>,
        index_map: &GpuTensor,
        params: Params,
        groups: usize,
    ) -> Result<Dispatch> {
        let what = "topk";
        let parallel = engine.tuning().parallel_scans;
        engine.dispatch(DispatchDesc {
            kernel: &KERNEL,
            spec: Spec::new().with("PARALLEL_SCAN", parallel),
            params: bytemuck::bytes_of(&params),
            tensors: &[io.values, io.indices, io.top_values, index_map],
            groups: [to_u32(what, groups)?, 1, 1],
            flops: (groups * params.n as usize / params.chunks as usize * 5) as f64,
        })
    }

    /// Checks `k` against `n` and [`MAX_K`] and the tensors' lengths, and records one workgroup
    /// per row.
    pub fn build(&self, engine: &Engine, io: TopKIo<'_>) -> Result<Dispatch> {
        self.check(&io)?;
        let what = "topk";
        let params = Params {
            n: to_u32(what, self.n)?,
            k: to_u32(what, self.k)?,
            in_batch: to_u32(what, self.in_batch)?,
            out_batch: to_u32(what, self.k)?,
            chunks: 1,
            chunk_len: to_u32(what, self.n)?,
            map_k: 0,
            map_chunk_len: 0,
        };
        self.dispatch(engine, io, io.values, params, self.batch)
    }

    /// How many parts [`TopK::build_split`] cuts each row into: as many as leave every part
    /// four times `k` long, at most [`TopK::MAX_PARTS`]; 1 means splitting would not help.
    pub fn parts(&self) -> usize {
        (self.n / (4 * self.k.max(1))).clamp(1, Self::MAX_PARTS)
    }

    /// The same selection as [`TopK::build`] in two dispatches: the top-k of each of
    /// [`TopK::parts`] parts of every row (one workgroup each) into `scratch`, then the top-k
    /// of those winners. The result is identical, ties and NaN included.
    pub fn build_split(
        &self,
        engine: &Engine,
        io: TopKIo<'_>,
        scratch: SplitScratch<'_>,
    ) -> Result<[Dispatch; 2]> {
        self.check(&io)?;
        let what = "topk";
        let (parts, k) = (self.parts(), self.k);
        let winners = self.batch * parts * k;
        require_len("topk split indices", scratch.indices, winners)?;
        require_len("topk split values", scratch.values, winners)?;
        let chunk_len = self.n / parts;
        let first = Params {
            n: to_u32(what, self.n)?,
            k: to_u32(what, k)?,
            in_batch: to_u32(what, self.in_batch)?,
            out_batch: to_u32(what, k)?,
            chunks: to_u32(what, parts)?,
            chunk_len: to_u32(what, chunk_len)?,
            map_k: 0,
            map_chunk_len: 0,
        };
        let per_part = TopKIo {
            values: io.values,
            indices: scratch.indices,
            top_values: scratch.values,
        };
        let pass1 = self.dispatch(engine, per_part, io.values, first, self.batch * parts)?;
        let second = Params {
            n: to_u32(what, parts * k)?,
            k: first.k,
            in_batch: to_u32(what, parts * k)?,
            out_batch: first.k,
            chunks: 1,
            chunk_len: to_u32(what, parts * k)?,
            map_k: first.k,
            map_chunk_len: first.chunk_len,
        };
        let merge = TopKIo {
            values: scratch.values,
            indices: io.indices,
            top_values: io.top_values,
        };
        let pass2 = self.dispatch(engine, merge, scratch.indices, second, self.batch)?;
        Ok([pass1, pass2])
    }
}

uniform! {
    struct Params {
        n: u32,
        k: u32,
        in_batch: u32,
        out_batch: u32,
        chunks: u32,
        chunk_len: u32,
        map_k: u32,
        map_chunk_len: u32,
    }
}
