//! A convolution's input gradient: the direct kernel at any stride, and the strided ones
//! through the forward's GEMM and a gather.

use super::{check_geometry, FLAG_ACCUMULATE, WG};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};
use crate::kernels::conv2d::Conv2d;
use crate::kernels::matmul::{BLayout, Matmul, MatmulIo};
use crate::kernels::{bit, groups, require, require_len, to_u32, with_flags};

pub(crate) const DATA_GRAD: Kernel = Kernel {
    name: "conv2d_data_grad",
    source: concat!(
        include_str!("../../../../shaders/conv2d_data_grad.wgsl"),
        include_str!("../../../../shaders/conv2d_taps.wgsl"),
        include_str!("../../../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<DataGradParams>(),
    host: &[("FLAG_ACCUMULATE", FLAG_ACCUMULATE)],
    spec: &[],
};

pub(crate) const COL2IM: Kernel = Kernel {
    name: "conv2d_col2im",
    source: concat!(
        include_str!("../../../../shaders/conv2d_col2im.wgsl"),
        include_str!("../../../../shaders/conv2d_taps.wgsl"),
        include_str!("../../../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    params: UniformLayout::of::<Col2imParams>(),
    host: &[("FLAG_ACCUMULATE", FLAG_ACCUMULATE)],
    spec: &[],
};

/// The input gradient of a convolution of any stride, `dx (+)= convᵀ(dy)`, from the weight in
/// the forward layout ([`ConvRepack`] without `flip`). `conv` gives the geometry (its `relu`,
/// tiles and staging are ignored); dy is `[batch, out_h, out_w, out_c]` with `out_c` a multiple
/// of 4, dx `[batch, in_h, in_w, in_c]`.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ConvDataGrad {
    /// The forward convolution.
    pub conv: Conv2d,
    /// Add to dx instead of replacing it.
    pub accumulate: bool,
}

impl ConvDataGrad {
    /// The checks both paths make: the geometry, the channels, the tensors' lengths.
    fn check(&self, what: &str, dy: &GpuTensor, weight: &GpuTensor, dx: &GpuTensor) -> Result<()> {
        let c = &self.conv;
        check_geometry(what, c)?;
        require(c.out_c.is_multiple_of(4), what, || {
            format!("output channels {} must be a multiple of 4", c.out_c)
        })?;
        require_len(
            "conv input gradient dy",
            dy,
            c.batch * c.out_size().pixels() * c.out_c,
        )?;
        require_len("conv input gradient weight", weight, c.weight_len())?;
        require_len(
            "conv input gradient dx",
            dx,
            c.batch * c.input.pixels() * c.in_c,
        )
    }

    /// Checks the geometry and tensors and records the dispatch.
    pub fn build(
        &self,
        engine: &Engine,
        dy: &GpuTensor,
        weight: &GpuTensor,
        dx: &GpuTensor,
    ) -> Result<Dispatch> {
        let what = "conv input gradient";
        let c = &self.conv;
        self.check(what, dy, weight, dx)?;
        let out = c.out_size();
        let elements = c.batch * c.input.pixels() * c.in_c;
        let flags = bit(self.accumulate, FLAG_ACCUMULATE);
        let params = DataGradParams {
            in_h: to_u32(what, c.input.height)?,
            in_w: to_u32(what, c.input.width)?,
            in_c4: to_u32(what, c.in_c / 4)?,
            out_h: to_u32(what, out.height)?,
            out_w: to_u32(what, out.width)?,
            out_c4: to_u32(what, c.out_c / 4)?,
            k: to_u32(what, c.kernel)?,
            stride: to_u32(what, c.stride)?,
            pad: to_u32(what, c.pad)?,
            batch: to_u32(what, c.batch)?,
            flags,
            _pad: 0,
        };
        engine.dispatch(DispatchDesc {
            kernel: &DATA_GRAD,
            spec: with_flags(engine, &DATA_GRAD, Spec::new(), flags),
            params: bytemuck::bytes_of(&params),
            tensors: &[dy, weight, dx],
            groups: grid_2d(groups(what, elements / 4, WG)?),
            flops: c.flops(),
        })
    }
}

/// Floats of columns one chunk of [`ConvDataGrad::build_as_gemm`] may hold (128 MiB, the
/// storage binding lavapipe allows).
const DATA_COLS_FLOATS: usize = 1 << 25;

impl ConvDataGrad {
    /// Floats of one image's columns: every tap's product for every output pixel.
    fn image_cols(&self) -> usize {
        let c = &self.conv;
        c.kernel * c.kernel * c.out_size().pixels() * c.in_c
    }

    /// Images per chunk of the GEMM path: as many as [`DATA_COLS_FLOATS`] of columns hold.
    pub fn gemm_images(&self) -> usize {
        (DATA_COLS_FLOATS / self.image_cols().max(1)).min(self.conv.batch)
    }

    /// Whether [`ConvDataGrad::build_as_gemm`] takes this gradient: a stride above 1 (stride 1
    /// runs as the forward convolution of the mirrored weight), one image's columns within a
    /// chunk, enough multiply-adds to pay for the columns' round trip.
    pub fn gemm_suits(&self) -> bool {
        let c = &self.conv;
        let macs = c.batch * c.out_size().pixels() * c.out_c * c.kernel * c.kernel * c.in_c;
        c.stride > 1 && self.gemm_fits() && macs >= 1 << 14
    }

    /// Whether the GEMM path can run this gradient at all (any stride, any size).
    fn gemm_fits(&self) -> bool {
        self.conv.out_c.is_multiple_of(4) && self.gemm_images() >= 1
    }

    /// Floats of the GEMM path's scratch: a chunk's columns.
    pub fn scratch_floats(&self) -> usize {
        self.gemm_images() * self.image_cols()
    }

    /// The input gradient through the forward's GEMM, [`ConvDataGrad::gemm_images`] images at a
    /// time: `dY · W'` per tap of the mirrored weight `flipped` ([`ConvRepack`] with `flip`),
    /// batched over the taps into `cols`, then each input pixel gathering the taps that reach
    /// it (`conv2d_col2im`). Runs any geometry whose image fits a chunk; pays where
    /// [`ConvDataGrad::gemm_suits`].
    pub fn build_as_gemm(
        &self,
        engine: &Engine,
        cols: &GpuTensor,
        dy: &GpuTensor,
        flipped: &GpuTensor,
        dx: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        self.build_as_gemm_chunked(engine, self.gemm_images(), cols, dy, flipped, dx)
    }

    /// [`ConvDataGrad::build_as_gemm`] with `images` images a chunk.
    pub fn build_as_gemm_chunked(
        &self,
        engine: &Engine,
        images: usize,
        cols: &GpuTensor,
        dy: &GpuTensor,
        flipped: &GpuTensor,
        dx: &GpuTensor,
    ) -> Result<Vec<Dispatch>> {
        let what = "conv input gradient";
        let c = &self.conv;
        self.check(what, dy, flipped, dx)?;
        require(self.gemm_fits(), what, || {
            format!("{c:?}: one image's columns exceed a chunk")
        })?;
        require(images >= 1 && images <= self.gemm_images(), what, || {
            format!("{images} images a chunk: 1 to {}", self.gemm_images())
        })?;
        require_len(
            "conv input gradient columns",
            cols,
            images * self.image_cols(),
        )?;
        let out = c.out_size();
        let taps = c.kernel * c.kernel;
        let flags = bit(self.accumulate, FLAG_ACCUMULATE);
        let mut work = Vec::new();
        for first in (0..c.batch).step_by(images) {
            let n = images.min(c.batch - first);
            let rows = n * out.pixels();
            work.push(
                Matmul::new(rows, c.in_c, c.out_c)
                    .b_layout(BLayout::RowMajor)
                    .a_view(c.out_c, first * out.pixels() * c.out_c)
                    .batched(taps, 0, c.out_c * c.in_c, rows * c.in_c)
                    .build(engine, MatmulIo::new(dy, flipped, cols))?,
            );
            let params = Col2imParams {
                in_h: to_u32(what, c.input.height)?,
                in_w: to_u32(what, c.input.width)?,
                in_c4: to_u32(what, c.in_c / 4)?,
                out_h: to_u32(what, out.height)?,
                out_w: to_u32(what, out.width)?,
                k: to_u32(what, c.kernel)?,
                stride: to_u32(what, c.stride)?,
                pad: to_u32(what, c.pad)?,
                first_image: to_u32(what, first)?,
                images: to_u32(what, n)?,
                flags,
                _pad: 0,
            };
            let elements = n * c.input.pixels() * c.in_c / 4;
            work.push(engine.dispatch(DispatchDesc {
                kernel: &COL2IM,
                spec: with_flags(engine, &COL2IM, Spec::new(), flags),
                params: bytemuck::bytes_of(&params),
                tensors: &[cols, dx],
                groups: grid_2d(groups(what, elements, WG)?),
                flops: (elements * 4) as f64,
            })?);
        }
        Ok(work)
    }
}

uniform! {
    struct Col2imParams {
        in_h: u32,
        in_w: u32,
        in_c4: u32,
        out_h: u32,
        out_w: u32,
        k: u32,
        stride: u32,
        pad: u32,
        first_image: u32,
        images: u32,
        flags: u32,
        _pad: u32,
    }
}

uniform! {
    struct DataGradParams {
        in_h: u32,
        in_w: u32,
        in_c4: u32,
        out_h: u32,
        out_w: u32,
        out_c4: u32,
        k: u32,
        stride: u32,
        pad: u32,
        batch: u32,
        flags: u32,
        _pad: u32,
    }
}
