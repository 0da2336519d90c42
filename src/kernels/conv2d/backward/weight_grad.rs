//! A convolution's weight gradient in PyTorch's order at its place in a gradient page: the
//! direct kernel, and the large ones as the forward's GEMM over im2col chunks.

use super::{check_geometry, FLAG_ACCUMULATE, WG};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};
use crate::kernels::conv2d::Conv2d;
use crate::kernels::matmul::{transpose, BLayout, Matmul, MatmulIo};
use crate::kernels::{bit, groups, require, require_len, row_chunks, to_u32, with_flags};

pub(crate) const IM2COL: Kernel = Kernel {
    name: "conv2d_im2col",
    source: include_str!("../../../../shaders/conv2d_im2col.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<Im2colParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const WEIGHT_SCATTER: Kernel = Kernel {
    name: "conv2d_weight_scatter",
    source: include_str!("../../../../shaders/conv2d_weight_scatter.wgsl"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<ScatterParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const WEIGHT_GRAD: Kernel = Kernel {
    name: "conv2d_weight_grad",
    source: concat!(
        include_str!("../../../../shaders/conv2d_weight_grad.wgsl"),
        include_str!("../../../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<WeightGradParams>(),
    host: &[("FLAG_ACCUMULATE", FLAG_ACCUMULATE)],
    spec: &[],
};

const WG_X: usize = 16;
const WG_Y: usize = 4;
const CHANNELS_PER_INVOCATION: usize = 4;

/// The weight gradient of a convolution, `dw (+)= dyᵀ · im2col(x)`, written in PyTorch's
/// `[out_c, in_c, k, k]` order at float `offset` of a gradient buffer. `conv.in_c` is the
/// input's stored channels (a multiple of 4); `in_c` those the weight has (3 for the stem,
/// whose input carries a fourth, zero channel).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ConvWeightGrad {
    /// The forward convolution.
    pub conv: Conv2d,
    /// The weight's input channels, at most `conv.in_c`.
    pub in_c: usize,
    /// Where the gradient starts in its buffer.
    pub offset: usize,
    /// Add to the buffer instead of replacing.
    pub accumulate: bool,
}

impl ConvWeightGrad {
    /// Checks the geometry and tensors and records the dispatches (one per
    /// [`ROWS_PER_DISPATCH`](crate::kernels::ROWS_PER_DISPATCH) output pixels).
    pub fn build(
        &self,
        engine: &Engine,
        dy: &GpuTensor,
        x: &GpuTensor,
        grads: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let what = "conv weight gradient";
        self.check(what, dy, x, grads)?;
        let c = &self.conv;
        let out = c.out_size();
        let pixels = c.batch * out.pixels();
        let taps = c.kernel * c.kernel;
        let grid = [
            groups(what, taps * c.in_c / 4, WG_X)?,
            groups(what, c.out_c.div_ceil(CHANNELS_PER_INVOCATION), WG_Y)?,
            1,
        ];
        row_chunks(pixels, self.accumulate)
            .map(|(start, len, accumulate)| {
                let flags = bit(accumulate, FLAG_ACCUMULATE);
                let params = WeightGradParams {
                    in_h: to_u32(what, c.input.height)?,
                    in_w: to_u32(what, c.input.width)?,
                    in_c4: to_u32(what, c.in_c / 4)?,
                    in_c: to_u32(what, self.in_c)?,
                    out_h: to_u32(what, out.height)?,
                    out_w: to_u32(what, out.width)?,
                    out_c: to_u32(what, c.out_c)?,
                    k: to_u32(what, c.kernel)?,
                    stride: to_u32(what, c.stride)?,
                    pad: to_u32(what, c.pad)?,
                    q_start: to_u32(what, start)?,
                    q_len: to_u32(what, len)?,
                    offset: to_u32(what, self.offset)?,
                    flags,
                    _pad: [0; 2],
                };
                engine.dispatch(DispatchDesc {
                    kernel: &WEIGHT_GRAD,
                    spec: with_flags(engine, &WEIGHT_GRAD, Spec::new(), flags),
                    params: bytemuck::bytes_of(&params),
                    tensors: &[dy, x, grads],
                    groups: grid,
                    flops: 2.0 * (len * c.out_c * taps * c.in_c) as f64,
                })
            })
            .collect()
    }
}

/// Floats of im2col a chunk of [`ConvWeightGrad::build_as_gemm`] may hold (16 MiB).
const IM2COL_FLOATS: usize = 1 << 22;

/// Scratch of [`ConvWeightGrad::build_as_gemm`], of [`ConvWeightGrad::scratch_floats`]: a
/// chunk's im2col matrix, its dY turned into columns, and the chunk's product.
#[derive(Copy, Clone)]
pub struct ConvWeightGradScratch<'a> {
    /// `[chunk, taps * in_c4 * 4]`.
    pub cols: &'a GpuTensor,
    /// `[out_c, chunk]`.
    pub transposed: &'a GpuTensor,
    /// `[out_c, taps * in_c4 * 4]`.
    pub product: &'a GpuTensor,
}

impl ConvWeightGrad {
    /// The checks both paths make: the geometry, the weight's channels, the tensors' lengths.
    fn check(&self, what: &str, dy: &GpuTensor, x: &GpuTensor, grads: &GpuTensor) -> Result<()> {
        let c = &self.conv;
        check_geometry(what, c)?;
        require(self.in_c > 0 && self.in_c <= c.in_c, what, || {
            format!(
                "weight channels {} outside 1..={} stored",
                self.in_c, c.in_c
            )
        })?;
        let pixels = c.batch * c.out_size().pixels();
        require_len("conv weight gradient dy", dy, pixels * c.out_c)?;
        require_len(
            "conv weight gradient x",
            x,
            c.batch * c.input.pixels() * c.in_c,
        )?;
        require_len(
            "conv weight gradient",
            grads,
            self.offset + c.out_c * self.in_c * c.kernel * c.kernel,
        )
    }

    /// Output pixels per chunk of the GEMM path: as many as an im2col of [`IM2COL_FLOATS`]
    /// holds, at most the GEMM's inner limit, a whole number of vec4s.
    pub fn gemm_chunk(&self) -> usize {
        let c = &self.conv;
        let width = c.kernel * c.kernel * c.in_c;
        let pixels = c.batch * c.out_size().pixels();
        let chunk = (IM2COL_FLOATS / width.max(1))
            .min(crate::kernels::matmul::GEMM_ROWS)
            .min(pixels.next_multiple_of(4));
        chunk / 4 * 4
    }

    /// Whether [`ConvWeightGrad::build_as_gemm`] takes this gradient: enough multiply-adds
    /// for the im2col and transposes to pay, whole vec4 chunks.
    pub fn gemm_suits(&self) -> bool {
        let c = &self.conv;
        let macs = c.batch * c.out_size().pixels() * c.out_c * c.kernel * c.kernel * c.in_c;
        self.gemm_chunk() >= 4 && macs >= 1 << 20
    }

    /// Floats of each scratch tensor: (cols, transposed, product).
    pub fn scratch_floats(&self) -> (usize, usize, usize) {
        let c = &self.conv;
        let width = c.kernel * c.kernel * c.in_c;
        let chunk = self.gemm_chunk();
        (chunk * width, c.out_c * chunk, c.out_c * width)
    }

    /// The gradient through the forward's GEMM, a chunk of output pixels at a time: the
    /// chunk's im2col matrix (`conv2d_im2col`), its dY turned into columns (`transpose`),
    /// `dYᵀ · cols` on the forward tiles, then the product added into the page in PyTorch's
    /// order (`conv2d_weight_scatter`). Needs [`ConvWeightGrad::gemm_suits`].
    pub fn build_as_gemm(
        &self,
        engine: &Engine,
        scratch: ConvWeightGradScratch<'_>,
        dy: &GpuTensor,
        x: &GpuTensor,
        grads: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let what = "conv weight gradient";
        self.check(what, dy, x, grads)?;
        let c = &self.conv;
        require(self.gemm_suits(), what, || {
            format!("{c:?} does not suit the GEMM path")
        })?;
        let out = c.out_size();
        let pixels = c.batch * out.pixels();
        let taps = c.kernel * c.kernel;
        let width = taps * c.in_c;
        let (cols_len, transposed_len, product_len) = self.scratch_floats();
        require_len("conv weight gradient im2col", scratch.cols, cols_len)?;
        require_len(
            "conv weight gradient transposed dy",
            scratch.transposed,
            transposed_len,
        )?;
        require_len("conv weight gradient product", scratch.product, product_len)?;
        let chunk = self.gemm_chunk();
        let mut work = Vec::new();
        for (n, start) in (0..pixels).step_by(chunk).enumerate() {
            let rows = chunk.min(pixels - start);
            let padded = rows.next_multiple_of(4);
            let im2col = Im2colParams {
                in_h: to_u32(what, c.input.height)?,
                in_w: to_u32(what, c.input.width)?,
                in_c4: to_u32(what, c.in_c / 4)?,
                out_h: to_u32(what, out.height)?,
                out_w: to_u32(what, out.width)?,
                k: to_u32(what, c.kernel)?,
                stride: to_u32(what, c.stride)?,
                pad: to_u32(what, c.pad)?,
                q_start: to_u32(what, start)?,
                rows: to_u32(what, rows)?,
                out_rows: to_u32(what, padded)?,
                _pad: 0,
            };
            work.push(engine.dispatch(DispatchDesc {
                kernel: &IM2COL,
                spec: Spec::new(),
                params: bytemuck::bytes_of(&im2col),
                tensors: &[x, scratch.cols],
                groups: grid_2d(groups(what, padded * width / 4, WG)?),
                flops: 0.0,
            })?);
            work.push(transpose(
                engine,
                (dy, scratch.transposed),
                (rows, c.out_c, c.out_c),
                start * c.out_c,
                padded,
            )?);
            work.push(
                Matmul::new(c.out_c, width, padded)
                    .b_layout(BLayout::RowMajor)
                    .b_stride(width)
                    .build(
                        engine,
                        MatmulIo::new(scratch.transposed, scratch.cols, scratch.product),
                    )?,
            );
            let scatter = ScatterParams {
                out_c: to_u32(what, c.out_c)?,
                in_c: to_u32(what, self.in_c)?,
                in_c4: to_u32(what, c.in_c / 4)?,
                taps: to_u32(what, taps)?,
                offset: to_u32(what, self.offset)?,
                replace: u32::from(n == 0 && !self.accumulate),
                _pad: [0; 2],
            };
            let elements = c.out_c * self.in_c * taps;
            work.push(engine.dispatch(DispatchDesc {
                kernel: &WEIGHT_SCATTER,
                spec: Spec::new(),
                params: bytemuck::bytes_of(&scatter),
                tensors: &[scratch.product, grads],
                groups: grid_2d(groups(what, elements, WG)?),
                flops: elements as f64,
            })?);
        }
        Ok(work)
    }
}

uniform! {
    struct Im2colParams {
        in_h: u32,
        in_w: u32,
        in_c4: u32,
        out_h: u32,
        out_w: u32,
        k: u32,
        stride: u32,
        pad: u32,
        q_start: u32,
        rows: u32,
        out_rows: u32,
        _pad: u32,
    }
}

uniform! {
    struct ScatterParams {
        out_c: u32,
        in_c: u32,
        in_c4: u32,
        taps: u32,
        offset: u32,
        replace: u32,
        _pad: [u32; 2],
    }
}

uniform! {
    struct WeightGradParams {
        in_h: u32,
        in_w: u32,
        in_c4: u32,
        in_c: u32,
        out_h: u32,
        out_w: u32,
        out_c: u32,
        k: u32,
        stride: u32,
        pad: u32,
        q_start: u32,
        q_len: u32,
        offset: u32,
        flags: u32,
        _pad: [u32; 2],
    }
}
