//! 3x3 / stride 1 / padding 1 convolution by Winograd F(m x m, 3x3): an input transform, one
//! independent GEMM per element of the transformed (m + 2) x (m + 2) tile (the texture matmul,
//! batched) and an output transform with the bias + residual + ReLU epilogue. F(4x4) does 4x
//! fewer multiply-adds than the direct convolution (36 per 4x4 outputs instead of 144), F(2x2)
//! 2.25x fewer (16 per 2x2 instead of 36) with transforms of additions only, so its rounding
//! stays close to the direct convolution's where F(4x4)'s multiples of up to 8 and weight
//! fractions of 1/24 do not.

use super::conv2d::{flag, ConvIo, EPILOGUE_HOST};
use super::matmul::{BLayout, Matmul, MatmulIo};
use super::{bit, groups, reads_storage, require, require_len, to_u32, with_flags};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Literal, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};
use crate::Size;

/// The output tile of a Winograd convolution.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum WinogradTile {
    /// F(2x2, 3x3): 4x4 transformed tiles, 16 GEMMs.
    F2x2,
    /// F(4x4, 3x3): 6x6 transformed tiles, 36 GEMMs.
    F4x4,
}

impl WinogradTile {
    /// Output pixels along one side of a tile.
    pub fn side(self) -> usize {
        match self {
            Self::F2x2 => 2,
            Self::F4x4 => 4,
        }
    }

    /// Elements of one transformed tile, which is also the number of GEMMs.
    pub fn products(self) -> usize {
        (self.side() + 2) * (self.side() + 2)
    }

    fn kernels(self) -> &'static TileKernels {
        match self {
            Self::F2x2 => &F2X2,
            Self::F4x4 => &F4X4,
        }
    }
}

/// One tile's transforms: each side reading mirrors or storage buffers.
struct TileKernels {
    input: &'static Kernel,
    input_storage: &'static Kernel,
    output: &'static Kernel,
    output_storage: &'static Kernel,
}

const F4X4: TileKernels = TileKernels {
    input: &INPUT,
    input_storage: &INPUT_STORAGE,
    output: &OUTPUT,
    output_storage: &OUTPUT_STORAGE,
};

const F2X2: TileKernels = TileKernels {
    input: &INPUT_F2,
    input_storage: &INPUT_STORAGE_F2,
    output: &OUTPUT_F2,
    output_storage: &OUTPUT_STORAGE_F2,
};

macro_rules! input_source {
    ($tile:literal) => {
        concat!(
            include_str!("../../shaders/winograd_in.wgsl"),
            include_str!(concat!("../../shaders/winograd_in_", $tile, ".wgsl"))
        )
    };
}

macro_rules! output_source {
    ($tile:literal) => {
        concat!(
            include_str!("../../shaders/winograd_out.wgsl"),
            include_str!(concat!("../../shaders/winograd_out_", $tile, ".wgsl")),
            include_str!("../../shaders/flags.wgsl")
        )
    };
}

pub(crate) const INPUT: Kernel = Kernel {
    name: "winograd_in",
    source: input_source!("f4"),
    entry: "main",
    bindings: &[Access::Uniform, Access::Texture, Access::ReadWrite],
    params: UniformLayout::of::<InputParams>(),
    host: &[],
    spec: &[("STORAGE", Literal::Bool(false))],
};

/// The input transform reading its input from its storage buffer (GPUs).
pub(crate) const INPUT_STORAGE: Kernel = Kernel {
    name: "winograd_in_storage",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    spec: &[("STORAGE", Literal::Bool(true))],
    ..INPUT
};

pub(crate) const OUTPUT: Kernel = Kernel {
    name: "winograd_out",
    source: output_source!("f4"),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Texture,
        Access::Read,
        Access::Texture,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<OutputParams>(),
    host: EPILOGUE_HOST,
    spec: &[("STORAGE", Literal::Bool(false))],
};

/// The output transform reading the products and the residual from storage buffers (GPUs).
pub(crate) const OUTPUT_STORAGE: Kernel = Kernel {
    name: "winograd_out_storage",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    spec: &[("STORAGE", Literal::Bool(true))],
    ..OUTPUT
};

pub(crate) const INPUT_F2: Kernel = Kernel {
    name: "winograd2_in",
    source: input_source!("f2"),
    ..INPUT
};

pub(crate) const INPUT_STORAGE_F2: Kernel = Kernel {
    name: "winograd2_in_storage",
    source: input_source!("f2"),
    ..INPUT_STORAGE
};

pub(crate) const OUTPUT_F2: Kernel = Kernel {
    name: "winograd2_out",
    source: output_source!("f2"),
    ..OUTPUT
};

pub(crate) const OUTPUT_STORAGE_F2: Kernel = Kernel {
    name: "winograd2_out_storage",
    source: output_source!("f2"),
    ..OUTPUT_STORAGE
};

const WG: usize = 64;

/// Geometry: input `[batch, size.height, size.width, in_c]`, output the same with `out_c`
/// channels, both channel counts multiples of 4; weights from [`transform_weights`].
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Winograd3x3 {
    /// The output tile, which sets the transforms and the number of GEMMs.
    pub tile: WinogradTile,
    /// Images in the input.
    pub batch: usize,
    /// Size of each image, input and output alike (stride 1, padding 1).
    pub size: Size,
    /// Input channels, a positive multiple of 4.
    pub in_c: usize,
    /// Output channels, a multiple of 4.
    pub out_c: usize,
    /// Applies a ReLU after the bias and the residual.
    pub relu: bool,
    /// At most this many images per pass (`None`: as many as fit one storage binding).
    pub max_images_per_pass: Option<usize>,
}

/// Scratch for the transformed input (`v`) and the GEMM results (`m`).
pub struct WinogradScratch {
    /// The transformed input of one pass: `[products, tiles, in_c]` floats.
    pub v: GpuTensor,
    /// The GEMMs' results for one pass: `[products, tiles, out_c]` floats.
    pub m: GpuTensor,
}

/// The convolution's tensors (`weight` from [`transform_weights`]) and the scratch.
#[derive(Copy, Clone)]
pub struct WinogradIo<'a> {
    /// Input, transformed weight, bias, optional residual and output of the convolution.
    pub conv: ConvIo<'a>,
    /// Scratch of at least [`Winograd3x3::scratch_len`] elements, reused by every pass.
    pub scratch: &'a WinogradScratch,
}

impl Winograd3x3 {
    fn tiles_per_image(&self) -> usize {
        let side = self.tile.side();
        self.size.height.div_ceil(side) * self.size.width.div_ceil(side)
    }

    /// Images transformed per pass: as many as keep the scratch within one storage binding
    /// (0 when not even one does).
    pub fn images_per_pass(&self, engine: &Engine) -> usize {
        let limit = engine.limits().max_storage_buffer_binding_size as usize;
        let per_image =
            4 * self.tile.products() * self.tiles_per_image() * self.in_c.max(self.out_c);
        (limit / per_image.max(1))
            .min(self.batch)
            .min(self.max_images_per_pass.unwrap_or(usize::MAX))
    }

    /// Elements of the scratch `(v, m)` for one pass.
    pub fn scratch_len(&self, engine: &Engine) -> (usize, usize) {
        let tiles = self.images_per_pass(engine).max(1) * self.tiles_per_image();
        let xi = self.tile.products();
        (xi * tiles * self.in_c, xi * tiles * self.out_c)
    }

    /// The steps writing `output` from `input` (three per pass): `residual` (the output's
    /// shape) is added before the ReLU.
    pub fn build(&self, engine: &Engine, io: WinogradIo<'_>) -> Result<Vec<Dispatch>> {
        let what = "winograd conv";
        let ConvIo {
            input,
            weight: u,
            bias,
            residual,
            output,
        } = io.conv;
        let (h, w) = (self.size.height, self.size.width);
        require(
            self.in_c.is_multiple_of(4) && self.out_c.is_multiple_of(4) && self.in_c > 0,
            what,
            || {
                format!(
                    "channels {} -> {} must be positive multiples of 4",
                    self.in_c, self.out_c
                )
            },
        )?;
        require(h > 0 && w > 0 && self.batch > 0, what, || {
            "empty input".into()
        })?;
        let pixels = self.batch * self.size.pixels();
        let per_pass = self.images_per_pass(engine);
        require(per_pass > 0, what, || {
            format!(
                "the transformed {} image with {} channels exceeds one storage binding",
                self.size,
                self.in_c.max(self.out_c)
            )
        })?;
        let (v_len, m_len) = self.scratch_len(engine);
        let xi = self.tile.products();
        let kernels = self.tile.kernels();
        require_len("winograd input", input, pixels * self.in_c)?;
        require_len("winograd weights", u, xi * self.in_c * self.out_c)?;
        require_len("winograd bias", bias, self.out_c)?;
        require_len("winograd output", output, pixels * self.out_c)?;
        require_len("winograd scratch v", &io.scratch.v, v_len)?;
        require_len("winograd scratch m", &io.scratch.m, m_len)?;
        let scratch = io.scratch;
        if let Some(r) = residual {
            require_len("winograd residual", r, pixels * self.out_c)?;
        }
        // Products that exist only as textures (llvmpipe) are stored into and read as textures:
        // the GEMM and the output transform must then read through mirrors. The transformed
        // input always has a buffer, which its transform stores into.
        require(!scratch.v.is_texture_only(), what, || {
            "the transformed input needs a buffer (a texture-only V is not stored into)".into()
        })?;
        require(
            !scratch.m.is_texture_only() || !reads_storage(engine, &[input]),
            what,
            || {
                "texture-only products need the transforms reading mirrors (not this tuning's storage reads)".into()
            },
        )?;
        let tiles_w = w.div_ceil(self.tile.side());
        let per_image = self.tiles_per_image();
        let mut work = Vec::new();
        for first in (0..self.batch).step_by(per_pass) {
            let images = per_pass.min(self.batch - first);
            let tiles = images * per_image;
            // The scratch may be sized for a larger conv or pass: views of this pass's extent
            // keep the mirror refreshes to what it reads.
            let scratch = &WinogradScratch {
                v: scratch.v.leading(&[xi * tiles * self.in_c])?,
                m: scratch.m.leading(&[xi * tiles * self.out_c])?,
            };
            let input_params = InputParams {
                h: to_u32(what, h)?,
                w: to_u32(what, w)?,
                c4: to_u32(what, self.in_c / 4)?,
                tiles_w: to_u32(what, tiles_w)?,
                tiles_per_image: to_u32(what, per_image)?,
                tiles: to_u32(what, tiles)?,
                first_image: to_u32(what, first)?,
                _pad: 0,
            };
            let storage_in = reads_storage(engine, &[input]);
            let kernel = if storage_in {
                kernels.input_storage
            } else {
                kernels.input
            };
            work.push(engine.dispatch(DispatchDesc {
                kernel,
                spec: Spec::new(),
                params: bytemuck::bytes_of(&input_params),
                tensors: &[input, &scratch.v],
                groups: grid_2d(groups(what, tiles * self.in_c / 4, WG)?),
                flops: 0.0,
            })?);
            work.push(
                Matmul::new(tiles, self.out_c, self.in_c)
                    .b_layout(BLayout::RowMajor)
                    .batched(
                        xi,
                        tiles * self.in_c,
                        self.in_c * self.out_c,
                        tiles * self.out_c,
                    )
                    .build(engine, MatmulIo::new(&scratch.v, u, &scratch.m))?,
            );
            let output_params = OutputParams {
                h: to_u32(what, h)?,
                w: to_u32(what, w)?,
                out_c: to_u32(what, self.out_c)?,
                out_c4: to_u32(what, self.out_c / 4)?,
                tiles_w: to_u32(what, tiles_w)?,
                tiles_per_image: to_u32(what, per_image)?,
                tiles: to_u32(what, tiles)?,
                flags: bit(residual.is_some(), flag::RESIDUAL) | bit(self.relu, flag::RELU),
                first_image: to_u32(what, first)?,
                _pad: [0; 3],
            };
            let storage_out = reads_storage(engine, &[&scratch.m, residual.unwrap_or(&scratch.m)]);
            let output_kernel = if storage_out {
                kernels.output_storage
            } else {
                kernels.output
            };
            work.push(engine.dispatch(DispatchDesc {
                kernel: output_kernel,
                spec: with_flags(engine, output_kernel, Spec::new(), output_params.flags),
                params: bytemuck::bytes_of(&output_params),
                // Without a residual the binding still needs a texture: m's, already fresh.
                tensors: &[&scratch.m, bias, residual.unwrap_or(&scratch.m), output],
                groups: grid_2d(groups(what, tiles * self.out_c / 4, WG)?),
                flops: 0.0,
            })?);
        }
        Ok(work)
    }
}

/// PyTorch's `[out_c, in_c, 3, 3]` weight to `U = G g Gᵀ` for every (out, in) pair, laid out
/// `[products, in_c4, out_c]` (`in_c4` = `in_c` rounded up to 4, zero rows), computed in f64.
pub fn transform_weights(
    tile: WinogradTile,
    weight: &[f32],
    out_c: usize,
    in_c: usize,
) -> Vec<f32> {
    const G4: [[f64; 3]; 6] = [
        [1.0 / 4.0, 0.0, 0.0],
        [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
        [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
        [0.0, 0.0, 1.0],
    ];
    const G2: [[f64; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    let g_rows: &[[f64; 3]] = match tile {
        WinogradTile::F2x2 => &G2,
        WinogradTile::F4x4 => &G4,
    };
    let n = g_rows.len();
    let in_c4 = in_c.next_multiple_of(4);
    let mut u = vec![0.0f32; n * n * in_c4 * out_c];
    for co in 0..out_c {
        for ci in 0..in_c {
            let g = &weight[(co * in_c + ci) * 9..(co * in_c + ci + 1) * 9];
            for (r, gr) in g_rows.iter().enumerate() {
                for (s, gs) in g_rows.iter().enumerate() {
                    let mut acc = 0.0f64;
                    for a in 0..3 {
                        for b in 0..3 {
                            acc += gr[a] * f64::from(g[a * 3 + b]) * gs[b];
                        }
                    }
                    u[((r * n + s) * in_c4 + ci) * out_c + co] = acc as f32;
                }
            }
        }
    }
    u
}

uniform! {
    struct InputParams {
        h: u32,
        w: u32,
        c4: u32,
        tiles_w: u32,
        tiles_per_image: u32,
        tiles: u32,
        first_image: u32,
        _pad: u32,
    }
}

uniform! {
    struct OutputParams {
        h: u32,
        w: u32,
        out_c: u32,
        out_c4: u32,
        tiles_w: u32,
        tiles_per_image: u32,
        tiles: u32,
        flags: u32,
        first_image: u32,
        _pad: [u32; 3],
    }
}
