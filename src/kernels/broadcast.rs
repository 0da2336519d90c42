//! Copies, repeats and row broadcasts into a packed tensor: parameters copied out of their
//! page, the vocabulary encoding and the keyval embedding repeated per batch item, the ego
//! status repeated per candidate. Their backward passes are column sums
//! ([`super::matmul::BiasGrad`]).

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const KERNEL: Kernel = Kernel {
    name: "broadcast",
    source: include_str!("../../shaders/broadcast.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<Params>(),
    host: &[],
    spec: &[],
};

const WG: usize = 64;

/// `out[i] = src[src_offset + (i / outer) * outer_stride + i % inner]` for `i < len`, every
/// count in floats and a multiple of 4.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Broadcast {
    /// Floats written.
    pub len: usize,
    /// Floats of `out` per step of the source's outer axis.
    pub outer: usize,
    /// Floats the source moves on per outer step (0 repeats one block).
    pub outer_stride: usize,
    /// Floats of the source read per outer step, repeated until the next one.
    pub inner: usize,
    /// Where the source starts.
    pub src_offset: usize,
}

impl Broadcast {
    /// `len` floats of `src` from `src_offset` on: a plain copy.
    pub fn copy(len: usize, src_offset: usize) -> Self {
        Self {
            len,
            outer: len,
            outer_stride: 0,
            inner: len,
            src_offset,
        }
    }

    /// `block` floats repeated `times` times.
    pub fn repeat(block: usize, times: usize) -> Self {
        Self {
            len: block * times,
            outer: block * times,
            outer_stride: 0,
            inner: block,
            src_offset: 0,
        }
    }

    /// Each of `rows` rows of `width` floats repeated `times` times in a row.
    pub fn repeat_rows(rows: usize, width: usize, times: usize) -> Self {
        Self {
            len: rows * width * times,
            outer: width * times,
            outer_stride: width,
            inner: width,
            src_offset: 0,
        }
    }

    /// Checks the counts and tensors and records the dispatch.
    pub fn build(&self, engine: &Engine, src: &GpuTensor, out: &GpuTensor) -> Result<Dispatch> {
        let what = "broadcast";
        let counts = [
            self.len,
            self.outer,
            self.outer_stride,
            self.inner,
            self.src_offset,
        ];
        require(
            counts.iter().all(|c| c.is_multiple_of(4))
                && self.len > 0
                && self.outer > 0
                && self.inner > 0,
            what,
            || format!("{self:?}: counts must be multiples of 4, the sizes positive"),
        )?;
        let last_outer = (self.len - 1) / self.outer;
        require_len(
            "broadcast source",
            src,
            self.src_offset + last_outer * self.outer_stride + self.inner.min(self.len),
        )?;
        require_len("broadcast output", out, self.len)?;
        let params = Params {
            len: to_u32(what, self.len / 4)?,
            outer: to_u32(what, self.outer / 4)?,
            outer_stride: to_u32(what, self.outer_stride / 4)?,
            inner: to_u32(what, self.inner / 4)?,
            src_offset: to_u32(what, self.src_offset / 4)?,
            _pad: [0; 3],
        };
        engine.dispatch(DispatchDesc {
            kernel: &KERNEL,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[src, out],
            groups: grid_2d(groups(what, self.len / 4, WG)?),
            flops: 0.0,
        })
    }
}

uniform! {
    struct Params {
        len: u32,
        outer: u32,
        outer_stride: u32,
        inner: u32,
        src_offset: u32,
        _pad: [u32; 3],
    }
}
