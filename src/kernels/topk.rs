//! Top-k selection per batch row (descending, ties to the lower index, NaN last).

use bytemuck::{Pod, Zeroable};

use super::{require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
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
    ],
    params_bytes: std::mem::size_of::<Params>(),
    host: &[("KMAX", MAX_K as u32)],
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

impl TopK {
    /// Checks `k` against `n` and [`MAX_K`] and the tensors' lengths, and records one workgroup
    /// per row.
    pub fn build(&self, engine: &Engine, io: TopKIo<'_>) -> Result<Dispatch> {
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
        require_len("topk output values", io.top_values, batch * k)?;
        let params = Params {
            n: to_u32(what, n)?,
            k: to_u32(what, k)?,
            in_batch: to_u32(what, in_batch)?,
            out_batch: to_u32(what, k)?,
        };
        engine.dispatch(DispatchDesc {
            kernel: &KERNEL,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[io.values, io.indices, io.top_values],
            groups: [to_u32(what, batch)?, 1, 1],
            flops: (batch * n * 5) as f64,
        })
    }
}

#[repr(C)]
#[derive(Copy, Clone, Pod, Zeroable)]
struct Params {
    n: u32,
    k: u32,
    in_batch: u32,
    out_batch: u32,
}
