//! Convolution over channels-last tensors with BatchNorm folded in and a fused
//! bias + residual + ReLU epilogue; its backward passes are in `backward`.

mod backward;

pub use backward::{ConvDataGrad, ConvRepack, ConvWeightGrad, ConvWeightGradScratch};
pub(crate) use backward::{COL2IM, DATA_GRAD, IM2COL, REPACK, WEIGHT_GRAD, WEIGHT_SCATTER};

use super::matmul::{BLayout, Staging, Tiles};
use super::{bit, groups, require, require_len, storage_bindable, to_u32, with_flags};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Literal};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{AdapterClass, Dispatch, DispatchDesc, Engine, GpuTensor};
use crate::Size;

/// Bits of `Params::flags` (shared with the Winograd output transform's epilogue).
pub(crate) mod flag {
    pub const RESIDUAL: u32 = 1 << 0;
    pub const RELU: u32 = 1 << 1;
}
pub(crate) const EPILOGUE_HOST: &[(&str, u32)] =
    &[("FLAG_RESIDUAL", flag::RESIDUAL), ("FLAG_RELU", flag::RELU)];

pub(crate) const KERNEL: Kernel = Kernel {
    name: "conv2d",
    source: concat!(
        include_str!("../../../shaders/conv2d.wgsl"),
        include_str!("../../../shaders/conv2d_epilogue.wgsl"),
        include_str!("../../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Texture,
        Access::Texture,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<Params>(),
    host: EPILOGUE_HOST,
    spec: &[("SHARED", Literal::Bool(false))],
};

/// The register-tile kernel with input pixels fetched once per subgroup and broadcast (SHARED = 1;
/// llvmpipe with SUBGROUP, tiles for which [`Tiles::subgroup_rows`] holds).
pub(crate) const SUBGROUP: Kernel = Kernel {
    name: "conv2d_sg",
    spec: &[("SHARED", Literal::Bool(true)), ("WG_Y", Literal::U32(1))],
    ..KERNEL
};

/// The implicit GEMM for GPUs: the input from its storage buffer, tiles through workgroup
/// memory.
pub(crate) const STAGED: Kernel = Kernel {
    name: "conv2d_staged",
    source: concat!(
        include_str!("../../../shaders/conv2d_staged.wgsl"),
        include_str!("../../../shaders/conv2d_epilogue.wgsl"),
        include_str!("../../../shaders/flags.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Texture,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<Params>(),
    host: EPILOGUE_HOST,
    spec: &[],
};

/// Geometry of one convolution. Input `[batch, input.height, input.width, in_c]`, weight
/// `[kernel, kernel, in_c, out_c rounded up to 4]` (what [`to_channels_last`] writes), output
/// `[batch, out_h, out_w, out_c]`; `in_c % 4 == 0`. Input and weight are read through texture
/// mirrors.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Conv2d {
    /// Images in the batch.
    pub batch: usize,
    /// Height and width of the input, in pixels.
    pub input: Size,
    /// Input channels, a positive multiple of 4.
    pub in_c: usize,
    /// Output channels.
    pub out_c: usize,
    /// Side of the square kernel, in pixels.
    pub kernel: usize,
    /// Input pixels between neighbouring output pixels, on both axes.
    pub stride: usize,
    /// Zero padding on each side of the input, in pixels.
    pub pad: usize,
    /// ReLU on the outputs, after bias and residual.
    pub relu: bool,
    /// Tiling to run with; `None` takes the GEMM policy, retuned for large convs on software
    /// adapters.
    pub tiles: Option<Tiles>,
    /// Register tiles over the input's mirror or workgroup-memory tiles; `Auto` follows the
    /// engine's tuning (f16 staging is the GEMMs' only).
    pub staging: Staging,
}

/// The tensors of one convolution; `residual`, when given, has the output's shape and is added
/// before the ReLU.
#[derive(Copy, Clone)]
pub struct ConvIo<'a> {
    /// `[batch, input.height, input.width, in_c]` input.
    pub input: &'a GpuTensor,
    /// [`Conv2d::weight_len`] floats as [`to_channels_last`] lays them out, BatchNorm folded in.
    pub weight: &'a GpuTensor,
    /// `[out_c]` bias, BatchNorm's shift folded in.
    pub bias: &'a GpuTensor,
    /// Optional tensor of the output's shape, added after the bias.
    pub residual: Option<&'a GpuTensor>,
    /// `[batch, out_h, out_w, out_c]` output.
    pub output: &'a GpuTensor,
}

impl Conv2d {
    /// Output width and height: `(x + 2·pad - kernel) / stride + 1` on each axis.
    pub fn out_size(&self) -> Size {
        let o = |x: usize| (x + 2 * self.pad - self.kernel) / self.stride + 1;
        Size::new(o(self.input.width), o(self.input.height))
    }

    /// Shape of the output: `[batch, out_h, out_w, out_c]`.
    pub fn output_shape(&self) -> [usize; 4] {
        let o = self.out_size();
        [self.batch, o.height, o.width, self.out_c]
    }

    /// Floats the weight holds: `kernel² · in_c · out_c`, with `out_c` rounded up to 4.
    pub fn weight_len(&self) -> usize {
        self.out_c.next_multiple_of(4) * self.kernel * self.kernel * self.in_c
    }

    /// Floating-point operations of the whole batch (two per multiply-add).
    pub fn flops(&self) -> f64 {
        2.0 * (self.batch * self.out_size().pixels() * self.out_c) as f64
            * (self.kernel * self.kernel * self.in_c) as f64
    }

    /// Overrides the tile policy.
    pub fn with_tiles(mut self, tiles: Tiles) -> Self {
        self.tiles = Some(tiles);
        self
    }

    /// Overrides the engine's choice between register and workgroup-memory tiles.
    pub fn with_staging(mut self, staging: Staging) -> Self {
        self.staging = staging;
        self
    }

    /// vec4s of input channels staged per step: `Auto` resolved by the tuning (`None` for
    /// register tiles), or the depth set, which must be possible.
    fn staged_depth(&self, engine: &Engine, io: &ConvIo<'_>, tiles: Tiles) -> Result<Option<u32>> {
        let possible = storage_bindable(engine, &[io.input]);
        match self.staging {
            Staging::Auto if engine.tuning().workgroup_memory && possible => {
                Ok(Some(Staging::depth_for(tiles).min((self.in_c / 4) as u32)))
            }
            Staging::Auto | Staging::Registers => Ok(None),
            Staging::Workgroup { bk4, f16 } => {
                require(possible && bk4 > 0 && !f16, "conv2d", || {
                    "workgroup staging needs the input in a storage buffer within the binding limit, a positive depth and f32".into()
                })?;
                Ok(Some(bk4))
            }
        }
    }

    /// Large convs on llvmpipe: with subgroups sharing the input fetches, convs with taps
    /// (and, with storage-texture mirror reads, 1x1 ones too) take 32 pixels, or two per lane,
    /// by 8 channels over one subgroup; everything else follows the GEMM policy
    /// ([`Tiles::for_problem`]). Measurements: docs/src/internals/kernels.md, "Convolution tiles".
    fn default_tiles(&self, engine: &Engine, pixels: usize) -> Tiles {
        let tiles = Tiles::for_problem(engine, BLayout::RowMajor, pixels, self.out_c.max(8));
        if engine.tuning().class != AdapterClass::Llvmpipe || pixels * self.out_c < 1 << 19 {
            return tiles;
        }
        let tuning = engine.tuning();
        let lanes = tuning.subgroup_operands;
        if lanes > 0 && (self.kernel > 1 || tuning.storage_mirrors) {
            // Two fetches per lane with storage-texture reads: 16 rows over 8 lanes, 32 over 16
            // (llvmpipe at 512 bits: V2-99's stem 411-444 -> 346-347 ms against 16 rows).
            let rows: u32 = if tuning.storage_mirrors {
                2 * lanes
            } else {
                32
            };
            return Tiles {
                tm: rows.max(lanes).next_multiple_of(lanes),
                tn: 8,
                wg_x: lanes,
                wg_y: 1,
            };
        }
        let strided = self.stride == 2 || self.kernel == 1;
        let (tm, tn) = if strided && self.out_c >= 128 {
            (16, 16)
        } else {
            (32, 8)
        };
        Tiles {
            tm,
            tn,
            wg_x: 8,
            wg_y: 4,
        }
    }

    /// Checks the geometry and tensor lengths and returns the dispatch writing `io.output`.
    pub fn build(&self, engine: &Engine, io: ConvIo<'_>) -> Result<Dispatch> {
        let what = "conv2d";
        let (in_h, in_w) = (self.input.height, self.input.width);
        require(self.in_c.is_multiple_of(4) && self.in_c > 0, what, || {
            format!(
                "input channels {} must be a positive multiple of 4",
                self.in_c
            )
        })?;
        require(
            self.kernel > 0
                && self.stride > 0
                && in_h + 2 * self.pad >= self.kernel
                && in_w + 2 * self.pad >= self.kernel,
            what,
            || {
                format!(
                    "kernel {} does not fit input {} with pad {}",
                    self.kernel, self.input, self.pad
                )
            },
        )?;
        let out = self.out_size();
        let out_len = self.batch * out.pixels() * self.out_c;
        require_len(
            "conv2d input",
            io.input,
            self.batch * self.input.pixels() * self.in_c,
        )?;
        require_len("conv2d weight", io.weight, self.weight_len())?;
        require_len("conv2d bias", io.bias, self.out_c)?;
        require_len("conv2d output", io.output, out_len)?;
        if let Some(r) = io.residual {
            require_len("conv2d residual", r, out_len)?;
        }
        let tiles = self
            .tiles
            .unwrap_or_else(|| self.default_tiles(engine, self.batch * out.pixels()));
        require(tiles.tn.is_multiple_of(4), what, || {
            format!("tile width {} must be a multiple of 4", tiles.tn)
        })?;
        let flags = bit(io.residual.is_some(), flag::RESIDUAL) | bit(self.relu, flag::RELU);
        let params = Params {
            in_h: to_u32(what, in_h)?,
            in_w: to_u32(what, in_w)?,
            in_c4: to_u32(what, self.in_c / 4)?,
            out_h: to_u32(what, out.height)?,
            out_w: to_u32(what, out.width)?,
            out_c: to_u32(what, self.out_c)?,
            kh: to_u32(what, self.kernel)?,
            kw: to_u32(what, self.kernel)?,
            stride: to_u32(what, self.stride)?,
            pad: to_u32(what, self.pad)?,
            batch: to_u32(what, self.batch)?,
            flags,
        };
        let (kernel, spec) = match self.staged_depth(engine, &io, tiles)? {
            Some(bk4) => (&STAGED, tiles.tex_spec().with("BK4", bk4)),
            None => {
                let lanes = tiles.subgroup_rows(engine);
                let kernel = if lanes.is_some() { &SUBGROUP } else { &KERNEL };
                (kernel, tiles.register_spec(lanes.unwrap_or(1)))
            }
        };
        let spec = with_flags(engine, kernel, spec, flags);
        let gx = groups(what, self.out_c, (tiles.tn * tiles.wg_x) as usize)?;
        let gy = groups(
            what,
            self.batch * out.pixels(),
            (tiles.tm * tiles.wg_y) as usize,
        )?;
        engine.dispatch(DispatchDesc {
            kernel,
            spec,
            params: bytemuck::bytes_of(&params),
            // Without a residual the binding still needs a buffer: the bias, unread.
            tensors: &[
                io.input,
                io.weight,
                io.bias,
                io.residual.unwrap_or(io.bias),
                io.output,
            ],
            groups: [gx, gy, 1],
            flops: self.flops(),
        })
    }
}

uniform! {
    struct Params {
        in_h: u32,
        in_w: u32,
        in_c4: u32,
        out_h: u32,
        out_w: u32,
        out_c: u32,
        kh: u32,
        kw: u32,
        stride: u32,
        pad: u32,
        batch: u32,
        flags: u32,
    }
}

/// Folds an eval-mode BatchNorm into the preceding bias-free conv: returns the scaled weight (in
/// the given layout, scaled per output channel) and the new bias.
pub fn fold_batch_norm(
    weight: &[f32],
    out_c: usize,
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f32,
) -> (Vec<f32>, Vec<f32>) {
    let per = weight.len() / out_c;
    let mut w = weight.to_vec();
    let mut bias = vec![0.0f32; out_c];
    for co in 0..out_c {
        let scale = gamma[co] / (var[co] + eps).sqrt();
        for v in &mut w[co * per..(co + 1) * per] {
            *v *= scale;
        }
        bias[co] = beta[co] - mean[co] * scale;
    }
    (w, bias)
}

/// `[out_c, in_c, kh, kw]` (PyTorch) to the kernel's `[kh, kw, in_c4, out_c4]`, where both
/// channel counts are rounded up to a multiple of 4 with zeros. Returns the weight and `in_c4`.
pub fn to_channels_last(weight: &[f32], out_c: usize, in_c: usize, k: usize) -> (Vec<f32>, usize) {
    let in_c4 = in_c.next_multiple_of(4);
    let out_c4 = out_c.next_multiple_of(4);
    let mut out = vec![0.0f32; out_c4 * k * k * in_c4];
    for co in 0..out_c {
        for ci in 0..in_c {
            for ky in 0..k {
                for kx in 0..k {
                    out[((ky * k + kx) * in_c4 + ci) * out_c4 + co] =
                        weight[((co * in_c + ci) * k + ky) * k + kx];
                }
            }
        }
    }
    (out, in_c4)
}
