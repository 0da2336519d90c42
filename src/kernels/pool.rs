//! Max pooling (the ResNet stem) and adaptive average pooling (to the anchor grid).

use bytemuck::{Pod, Zeroable};

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};
use crate::Size;

const SOURCE: &str = include_str!("../../shaders/pool.wgsl");
const BINDINGS: &[Access] = &[Access::Uniform, Access::Texture, Access::ReadWrite];
pub(crate) const MAX: Kernel = Kernel {
    name: "pool",
    source: SOURCE,
    entry: "max_pool",
    bindings: BINDINGS,
    params_bytes: std::mem::size_of::<Params>(),
    host: &[],
};
pub(crate) const ADAPTIVE: Kernel = Kernel {
    name: "pool",
    source: SOURCE,
    entry: "adaptive_avg",
    bindings: BINDINGS,
    params_bytes: std::mem::size_of::<Params>(),
    host: &[],
};
const WG: usize = 64;

#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum PoolOp {
    Max {
        kernel: usize,
        stride: usize,
        pad: usize,
    },
    AdaptiveAvg {
        out: Size,
    },
}

impl PoolOp {
    /// The ResNet stem's 3x3 / stride-2 / pad-1 max pool.
    pub const STEM: PoolOp = PoolOp::Max {
        kernel: 3,
        stride: 2,
        pad: 1,
    };

    pub fn out_size(&self, input: Size) -> Size {
        match *self {
            PoolOp::Max {
                kernel,
                stride,
                pad,
            } => {
                let o = |x: usize| (x + 2 * pad - kernel) / stride + 1;
                Size::new(o(input.width), o(input.height))
            }
            PoolOp::AdaptiveAvg { out } => out,
        }
    }
}

/// `op` over `batch` channels-last images of `input` size with `channels % 4 == 0`.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Pool {
    pub op: PoolOp,
    pub batch: usize,
    pub input: Size,
    pub channels: usize,
}

#[derive(Copy, Clone)]
pub struct PoolIo<'a> {
    pub input: &'a GpuTensor,
    pub output: &'a GpuTensor,
}

impl Pool {
    pub fn out_size(&self) -> Size {
        self.op.out_size(self.input)
    }

    pub fn build(&self, engine: &Engine, io: PoolIo<'_>) -> Result<Dispatch> {
        let what = "pool";
        let (c, input) = (self.channels, self.input);
        require(c.is_multiple_of(4) && c > 0, what, || {
            format!("channels {c} must be a positive multiple of 4")
        })?;
        let (kernel, stride, pad, k) = match self.op {
            PoolOp::Max {
                kernel,
                stride,
                pad,
            } => {
                require(
                    pad < kernel
                        && input.height + 2 * pad >= kernel
                        && input.width + 2 * pad >= kernel,
                    what,
                    || format!("window {kernel} pad {pad} does not fit {input}"),
                )?;
                (kernel, stride, pad, &MAX)
            }
            PoolOp::AdaptiveAvg { out } => {
                require(out.pixels() > 0, what, || "empty output grid".into())?;
                (0, 1, 0, &ADAPTIVE)
            }
        };
        let out = self.out_size();
        require_len("pool input", io.input, self.batch * input.pixels() * c)?;
        let total = self.batch * out.pixels() * c / 4;
        require_len("pool output", io.output, total * 4)?;
        let params = Params {
            in_h: to_u32(what, input.height)?,
            in_w: to_u32(what, input.width)?,
            c4: to_u32(what, c / 4)?,
            out_h: to_u32(what, out.height)?,
            out_w: to_u32(what, out.width)?,
            batch: to_u32(what, self.batch)?,
            kernel: to_u32(what, kernel)?,
            stride: to_u32(what, stride)?,
            pad: to_u32(what, pad)?,
            _pad: [0; 3],
        };
        let flops = match self.op {
            PoolOp::Max { kernel, .. } => (total * 4 * kernel * kernel) as f64,
            PoolOp::AdaptiveAvg { .. } => (self.batch * input.pixels() * c) as f64,
        };
        engine.dispatch(DispatchDesc {
            kernel: k,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[io.input, io.output],
            groups: grid_2d(groups(what, total, WG)?),
            flops,
        })
    }
}

#[repr(C)]
#[derive(Copy, Clone, Pod, Zeroable)]
struct Params {
    in_h: u32,
    in_w: u32,
    c4: u32,
    out_h: u32,
    out_w: u32,
    batch: u32,
    kernel: u32,
    stride: u32,
    pad: u32,
    _pad: [u32; 3],
}
