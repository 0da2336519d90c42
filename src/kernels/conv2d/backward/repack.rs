//! A convolution weight from its page in PyTorch's order into the kernels' layout, or flipped
//! into that of the input gradient.

use super::WG;
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};
use crate::kernels::{bit, groups, require, require_len, to_u32, with_flags};

pub(crate) const REPACK: Kernel = Kernel {
    name: "conv2d_repack",
    source: concat!(
        include_str!("../../../../shaders/conv2d_repack.wgsl"),
        include_str!("../../../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<RepackParams>(),
    host: &[("FLAG_FLIP", FLAG_FLIP)],
    spec: &[],
};

const FLAG_FLIP: u32 = 1;

/// Copies one convolution weight from float `offset` of a parameter page, where it is in
/// PyTorch's `[out_c, in_c, k, k]` order, into the `[k, k, in_c4, out_c4]` layout the
/// convolution kernels read (what [`super::to_channels_last`] makes on the CPU), or with `flip`
/// into the layout of the stride-1 convolution computing the input gradient:
/// `[k, k, out_c4, in_c4]`, taps mirrored.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ConvRepack {
    /// Output channels of the convolution.
    pub out_c: usize,
    /// Its input channels as PyTorch has them (3 for the stem).
    pub in_c: usize,
    /// Side of its square kernel.
    pub kernel: usize,
    /// Where the weight starts in the page.
    pub offset: usize,
    /// Write the input gradient's flipped weight instead.
    pub flip: bool,
}

impl ConvRepack {
    /// Floats of the repacked weight: `k² · in_c · out_c`, both rounded up to 4.
    pub fn len(&self) -> usize {
        self.kernel * self.kernel * self.in_c.next_multiple_of(4) * self.out_c.next_multiple_of(4)
    }

    /// Whether the weight holds nothing (never, for a valid convolution).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks the tensors and records the dispatch.
    pub fn build(&self, engine: &Engine, page: &GpuTensor, out: &GpuTensor) -> Result<Dispatch> {
        let what = "conv weight repack";
        require(
            self.out_c > 0 && self.in_c > 0 && self.kernel > 0,
            what,
            || format!("empty weight {}x{}x{}", self.out_c, self.in_c, self.kernel),
        )?;
        require_len(
            "conv weight in its page",
            page,
            self.offset + self.out_c * self.in_c * self.kernel * self.kernel,
        )?;
        require_len("repacked conv weight", out, self.len())?;
        let (in_cp, out_cp) = (
            self.in_c.next_multiple_of(4),
            self.out_c.next_multiple_of(4),
        );
        let (rows, cols) = if self.flip {
            (out_cp, in_cp)
        } else {
            (in_cp, out_cp)
        };
        let flags = bit(self.flip, FLAG_FLIP);
        let params = RepackParams {
            out_c: to_u32(what, self.out_c)?,
            in_c: to_u32(what, self.in_c)?,
            k: to_u32(what, self.kernel)?,
            offset: to_u32(what, self.offset)?,
            rows: to_u32(what, rows)?,
            cols: to_u32(what, cols)?,
            total: to_u32(what, self.len())?,
            flags,
        };
        engine.dispatch(DispatchDesc {
            kernel: &REPACK,
            spec: with_flags(engine, &REPACK, Spec::new(), flags),
            params: bytemuck::bytes_of(&params),
            tensors: &[page, out],
            groups: grid_2d(groups(what, self.len(), WG)?),
            flops: 0.0,
        })
    }
}

uniform! {
    struct RepackParams {
        out_c: u32,
        in_c: u32,
        k: u32,
        offset: u32,
        rows: u32,
        cols: u32,
        total: u32,
        flags: u32,
    }
}
