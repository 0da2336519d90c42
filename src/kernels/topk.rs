//! Top-k selection per batch row (descending, ties to the lower index, NaN last).

use bytemuck::{Pod, Zeroable};

use super::{require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::{Dispatch, DispatchDesc, Engine, GpuTensor};

const KERNEL: Kernel = Kernel {
    name: "topk",
    source: include_str!("../../shaders/topk.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
};

/// Largest k the kernel sorts in workgroup memory.
pub const MAX_K: usize = 1024;

/// Selects the `k` largest of `n` values in each of `batch` rows (`values` row `b` at
/// `b * in_batch`); writes `k` indices (u32) and values per row at `b * k`.
#[allow(clippy::too_many_arguments)]
pub fn top_k(
    engine: &Engine,
    n: usize,
    k: usize,
    batch: usize,
    values: &GpuTensor,
    in_batch: usize,
    out_indices: &GpuTensor,
    out_values: &GpuTensor,
) -> Result<Dispatch> {
    let what = "topk";
    require(k > 0 && k <= n && k <= MAX_K, what, || {
        format!("k = {k} must be in 1..=min(n = {n}, {MAX_K})")
    })?;
    require(batch > 0 && in_batch >= n, what, || {
        format!("row stride {in_batch} shorter than n = {n}")
    })?;
    require_len("topk values", values, (batch - 1) * in_batch + n)?;
    require_len("topk indices", out_indices, batch * k)?;
    require_len("topk output values", out_values, batch * k)?;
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
        tensors: &[values, out_indices, out_values],
        groups: [to_u32(what, batch)?, 1, 1],
        flops: (batch * n * 5) as f64,
    })
}

#[repr(C)]
#[derive(Copy, Clone, Pod, Zeroable)]
struct Params {
    n: u32,
    k: u32,
    in_batch: u32,
    out_batch: u32,
}
