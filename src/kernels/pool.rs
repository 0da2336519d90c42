//! Max pooling (the ResNet stem) and adaptive average pooling (to the anchor grid).

use bytemuck::{Pod, Zeroable};

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

const SOURCE: &str = include_str!("../../shaders/pool.wgsl");
const BINDINGS: &[Access] = &[Access::Uniform, Access::Texture, Access::ReadWrite];
const MAX: Kernel = Kernel {
    name: "pool",
    source: SOURCE,
    entry: "max_pool",
    bindings: BINDINGS,
};
const ADAPTIVE: Kernel = Kernel {
    name: "pool",
    source: SOURCE,
    entry: "adaptive_avg",
    bindings: BINDINGS,
};
const WG: usize = 64;

#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Pool {
    Max {
        kernel: usize,
        stride: usize,
        pad: usize,
    },
    AdaptiveAvg {
        out_h: usize,
        out_w: usize,
    },
}

impl Pool {
    pub fn out_hw(&self, in_h: usize, in_w: usize) -> (usize, usize) {
        match *self {
            Pool::Max {
                kernel,
                stride,
                pad,
            } => {
                let o = |x: usize| (x + 2 * pad - kernel) / stride + 1;
                (o(in_h), o(in_w))
            }
            Pool::AdaptiveAvg { out_h, out_w } => (out_h, out_w),
        }
    }

    /// Input `[batch, in_h, in_w, c]` channels-last, `c % 4 == 0`.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        &self,
        engine: &Engine,
        batch: usize,
        in_h: usize,
        in_w: usize,
        c: usize,
        input: &GpuTensor,
        output: &GpuTensor,
    ) -> Result<Dispatch> {
        let what = "pool";
        require(c.is_multiple_of(4) && c > 0, what, || {
            format!("channels {c} must be a positive multiple of 4")
        })?;
        let (kernel, stride, pad, k) = match *self {
            Pool::Max {
                kernel,
                stride,
                pad,
            } => {
                require(
                    pad < kernel && in_h + 2 * pad >= kernel && in_w + 2 * pad >= kernel,
                    what,
                    || format!("window {kernel} pad {pad} does not fit {in_h}x{in_w}"),
                )?;
                (kernel, stride, pad, &MAX)
            }
            Pool::AdaptiveAvg { out_h, out_w } => {
                require(out_h > 0 && out_w > 0, what, || "empty output grid".into())?;
                (0, 1, 0, &ADAPTIVE)
            }
        };
        let (oh, ow) = self.out_hw(in_h, in_w);
        require_len("pool input", input, batch * in_h * in_w * c)?;
        let total = batch * oh * ow * c / 4;
        require_len("pool output", output, total * 4)?;
        let params = Params {
            in_h: to_u32(what, in_h)?,
            in_w: to_u32(what, in_w)?,
            c4: to_u32(what, c / 4)?,
            out_h: to_u32(what, oh)?,
            out_w: to_u32(what, ow)?,
            batch: to_u32(what, batch)?,
            kernel: to_u32(what, kernel)?,
            stride: to_u32(what, stride)?,
            pad: to_u32(what, pad)?,
            _pad: [0; 3],
        };
        let flops = match *self {
            Pool::Max { kernel, .. } => (total * 4 * kernel * kernel) as f64,
            Pool::AdaptiveAvg { .. } => (batch * in_h * in_w * c) as f64,
        };
        engine.dispatch(DispatchDesc {
            kernel: k,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[input, output],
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
