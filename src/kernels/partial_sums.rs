//! The last step of N -> 1 layers fused into the GEMM before them (see `Matmul::row_partials`):
//! adds each row's partial dot products per group of columns, plus the layer's bias.

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const KERNEL: Kernel = Kernel {
    name: "partial_sums",
    source: include_str!("../../shaders/partial_sums.wgsl"),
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

/// `out[out_offset + g * out_stride + row] = bias[g] + sum of partials[row, g * group ..][..group]`
/// for `rows` rows of `stride` partials and `bias.len()` groups.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct PartialSums {
    /// Rows of partials; each row gives one output per group.
    pub rows: usize,
    /// Partials per row, at least `groups * group`.
    pub stride: usize,
    /// Consecutive partials summed into one output.
    pub group: usize,
    /// Groups per row, along the grid's y axis; group `g` adds `bias[g]`.
    pub groups: usize,
    /// Floats between the outputs of consecutive groups.
    pub out_stride: usize,
    /// Float where the outputs of group 0 start.
    pub out_offset: usize,
}

#[derive(Copy, Clone)]
/// The tensors of one [`PartialSums`].
pub struct PartialSumsIo<'a> {
    /// `[rows, stride]` partials, as a GEMM with row partials writes them.
    pub partials: &'a GpuTensor,
    /// `[groups]` bias, one per group.
    pub bias: &'a GpuTensor,
    /// Output, row `row` of group `g` at `out_offset + g * out_stride + row`.
    pub out: &'a GpuTensor,
}

impl PartialSums {
    /// Checks the shape and tensor lengths and returns the dispatch writing `io.out`.
    pub fn build(&self, engine: &Engine, io: PartialSumsIo<'_>) -> Result<Dispatch> {
        let PartialSumsIo {
            partials,
            bias,
            out,
        } = io;
        let what = "partial_sums";
        require(
            self.rows > 0 && self.group > 0 && self.groups > 0,
            what,
            || format!("empty {self:?}"),
        )?;
        require(self.groups * self.group <= self.stride, what, || {
            format!(
                "{} groups of {} exceed a row of {}",
                self.groups, self.group, self.stride
            )
        })?;
        require_len("partial sums input", partials, self.rows * self.stride)?;
        require_len("partial sums bias", bias, self.groups)?;
        require_len(
            "partial sums output",
            out,
            self.out_offset + (self.groups - 1) * self.out_stride + self.rows,
        )?;
        let params = Params {
            rows: to_u32(what, self.rows)?,
            stride: to_u32(what, self.stride)?,
            group: to_u32(what, self.group)?,
            out_stride: to_u32(what, self.out_stride)?,
            out_offset: to_u32(what, self.out_offset)?,
            _pad: [0; 3],
        };
        engine.dispatch(DispatchDesc {
            kernel: &KERNEL,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[partials, bias, out],
            groups: [groups(what, self.rows, WG)?, to_u32(what, self.groups)?, 1],
            flops: (self.rows * self.groups * self.group) as f64,
        })
    }
}

uniform! {
    struct Params {
        rows: u32,
        stride: u32,
        group: u32,
        out_stride: u32,
        out_offset: u32,
        _pad: [u32; 3],
    }
}
