//! `LN(x + y)` over rows, the post-norm residual step of every transformer layer.

use bytemuck::{Pod, Zeroable};

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

const KERNEL: Kernel = Kernel {
    name: "layernorm",
    source: include_str!("../../shaders/layernorm.wgsl"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
};
const WG: usize = 64;

/// `rows` rows of `width` channels (`width % 4 == 0`); `y`, when given, is added first.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm(
    engine: &Engine,
    rows: usize,
    width: usize,
    eps: f32,
    x: &GpuTensor,
    y: Option<&GpuTensor>,
    gamma: &GpuTensor,
    beta: &GpuTensor,
    out: &GpuTensor,
) -> Result<Dispatch> {
    let what = "layernorm";
    require(width.is_multiple_of(4) && width > 0, what, || {
        format!("width {width} must be a positive multiple of 4")
    })?;
    require_len("layernorm x", x, rows * width)?;
    if let Some(y) = y {
        require_len("layernorm y", y, rows * width)?;
    }
    require_len("layernorm gamma", gamma, width)?;
    require_len("layernorm beta", beta, width)?;
    require_len("layernorm out", out, rows * width)?;
    let params = Params {
        rows: to_u32(what, rows)?,
        c4: to_u32(what, width / 4)?,
        flags: u32::from(y.is_some()),
        eps,
    };
    engine.dispatch(DispatchDesc {
        kernel: &KERNEL,
        spec: Spec::new(),
        params: bytemuck::bytes_of(&params),
        tensors: &[x, y.unwrap_or(x), gamma, beta, out],
        groups: grid_2d(groups(what, rows, WG)?),
        flops: (rows * width * 8) as f64,
    })
}

#[repr(C)]
#[derive(Copy, Clone, Pod, Zeroable)]
struct Params {
    rows: u32,
    c4: u32,
    flags: u32,
    eps: f32,
}
