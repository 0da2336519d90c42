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
        Access::Texture,
        Access::Texture,
        Access::Texture,
        Access::Texture,
        Access::ReadWrite,
    ],
};
const WG: usize = 64;

/// Rows of x reused cyclically and rows of beta per block of rows (both default to "one").
#[derive(Copy, Clone, Debug, Default)]
pub struct Broadcast {
    /// `x` holds this many rows, reused for every block of that size (0: `x` has all rows).
    pub x_period: usize,
    /// Each row of beta serves this many rows (0: one beta for all rows).
    pub beta_period: usize,
}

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
    layer_norm_broadcast(
        engine,
        rows,
        width,
        eps,
        x,
        y,
        gamma,
        beta,
        out,
        Broadcast::default(),
    )
}

/// [`layer_norm`] with `x` and `beta` broadcast as `b` says.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_broadcast(
    engine: &Engine,
    rows: usize,
    width: usize,
    eps: f32,
    x: &GpuTensor,
    y: Option<&GpuTensor>,
    gamma: &GpuTensor,
    beta: &GpuTensor,
    out: &GpuTensor,
    b: Broadcast,
) -> Result<Dispatch> {
    let x_period = if b.x_period == 0 { rows } else { b.x_period };
    let beta_period = if b.beta_period == 0 {
        rows
    } else {
        b.beta_period
    };
    let what = "layernorm";
    require(width.is_multiple_of(4) && width > 0, what, || {
        format!("width {width} must be a positive multiple of 4")
    })?;
    require(x_period > 0 && beta_period > 0, what, || {
        "empty rows".into()
    })?;
    require_len("layernorm x", x, x_period.min(rows) * width)?;
    if let Some(y) = y {
        require_len("layernorm y", y, rows * width)?;
    }
    require_len("layernorm gamma", gamma, width)?;
    require_len("layernorm beta", beta, rows.div_ceil(beta_period) * width)?;
    require_len("layernorm out", out, rows * width)?;
    let params = Params {
        rows: to_u32(what, rows)?,
        c4: to_u32(what, width / 4)?,
        flags: u32::from(y.is_some()),
        eps,
        x_period: to_u32(what, x_period)?,
        beta_period: to_u32(what, beta_period)?,
        _pad: [0; 2],
    };
    engine.dispatch(DispatchDesc {
        kernel: &KERNEL,
        // The row is unrolled: one pipeline per width.
        spec: Spec::new().with("C4", to_u32(what, width / 4)?),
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
    x_period: u32,
    beta_period: u32,
    _pad: [u32; 2],
}
