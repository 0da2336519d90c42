//! VoVNet's effective squeeze-excitation: the global average pool before its 1x1 conv, and the
//! hard-sigmoid gating (with the OSA block's residual) after it.

use super::{bit, groups, reads_storage, require, require_len, to_u32, with_flags};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Literal, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

const FLAG_RESIDUAL: u32 = 1;
const SOURCE: &str = concat!(
    include_str!("../../shaders/squeeze_excite.wgsl"),
    include_str!("../../shaders/flags.wgsl")
);
const BINDINGS: &[Access] = &[
    Access::Uniform,
    Access::Texture,
    Access::Read,
    Access::Texture,
    Access::ReadWrite,
];
const HOST: &[(&str, u32)] = &[("FLAG_RESIDUAL", FLAG_RESIDUAL)];
pub(crate) const MEAN: Kernel = Kernel {
    name: "squeeze_excite",
    source: SOURCE,
    entry: "channel_mean",
    bindings: BINDINGS,
    params: UniformLayout::of::<Params>(),
    host: HOST,
    spec: &[("STORAGE", Literal::Bool(false))],
};
pub(crate) const EXCITE: Kernel = Kernel {
    entry: "excite",
    ..MEAN
};
const STORAGE_BINDINGS: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
];
/// The pool and the gating reading the maps from their storage buffers (GPUs).
pub(crate) const MEAN_STORAGE: Kernel = Kernel {
    name: "squeeze_excite_storage",
    bindings: STORAGE_BINDINGS,
    spec: &[("STORAGE", Literal::Bool(true))],
    ..MEAN
};
pub(crate) const EXCITE_STORAGE: Kernel = Kernel {
    entry: "excite",
    ..MEAN_STORAGE
};
const WG: usize = 64;

/// `batch` channels-last images of `pixels` pixels and `channels` (a multiple of 4) channels.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct SqueezeExcite {
    /// Images.
    pub batch: usize,
    /// Pixels per image (height times width).
    pub pixels: usize,
    /// Channels per pixel, a positive multiple of 4.
    pub channels: usize,
}

/// The global average pool: `mean` is `[batch, channels]`.
#[derive(Copy, Clone)]
pub struct ChannelMeanIo<'a> {
    /// `[batch, pixels, channels]` floats.
    pub input: &'a GpuTensor,
    /// Receives each image's per-channel mean.
    pub mean: &'a GpuTensor,
}

/// The gating: `out = input * relu6(scale + 3) / 6 (+ residual)`, `scale` `[batch, channels]`
/// (the 1x1 conv's output), `residual` shaped as `input`.
#[derive(Copy, Clone)]
pub struct ExciteIo<'a> {
    /// `[batch, pixels, channels]` floats to gate.
    pub input: &'a GpuTensor,
    /// The gate's pre-activation, one value per image and channel.
    pub scale: &'a GpuTensor,
    /// Added after the gating when given (the OSA block's identity path).
    pub residual: Option<&'a GpuTensor>,
    /// Receives the gated images, shaped as `input`.
    pub output: &'a GpuTensor,
}

impl SqueezeExcite {
    fn check(&self, what: &str, input: &GpuTensor) -> Result<Params> {
        require(
            self.channels.is_multiple_of(4) && self.channels > 0,
            what,
            || {
                format!(
                    "channels {} must be a positive multiple of 4",
                    self.channels
                )
            },
        )?;
        require(self.batch > 0 && self.pixels > 0, what, || {
            "empty image".into()
        })?;
        require_len(what, input, self.len())?;
        Ok(Params {
            pixels: to_u32(what, self.pixels)?,
            c4: to_u32(what, self.channels / 4)?,
            batch: to_u32(what, self.batch)?,
            flags: 0,
        })
    }

    fn len(&self) -> usize {
        self.batch * self.pixels * self.channels
    }

    /// Checks the sizes and records the global average pool of every image.
    pub fn mean(&self, engine: &Engine, io: ChannelMeanIo<'_>) -> Result<Dispatch> {
        let what = "channel mean";
        let params = self.check(what, io.input)?;
        require_len("channel mean output", io.mean, self.batch * self.channels)?;
        let unused = engine.unused_storage()?;
        let kernel = if reads_storage(engine, &[io.input]) {
            &MEAN_STORAGE
        } else {
            &MEAN
        };
        engine.dispatch(DispatchDesc {
            kernel,
            // It shares the excitation's source, flags included, and reads none of them.
            spec: with_flags(engine, kernel, Spec::new(), params.flags),
            params: bytemuck::bytes_of(&params),
            tensors: &[io.input, &unused, &unused, io.mean],
            groups: [
                to_u32(what, self.channels / 4)?,
                to_u32(what, self.batch)?,
                1,
            ],
            flops: self.len() as f64,
        })
    }

    /// Checks the sizes and records the hard-sigmoid gating (and the residual, when given).
    pub fn excite(&self, engine: &Engine, io: ExciteIo<'_>) -> Result<Dispatch> {
        let what = "excite";
        let mut params = self.check(what, io.input)?;
        params.flags = bit(io.residual.is_some(), FLAG_RESIDUAL);
        require_len("excite scale", io.scale, self.batch * self.channels)?;
        if let Some(r) = io.residual {
            require_len("excite residual", r, self.len())?;
        }
        require_len("excite output", io.output, self.len())?;
        let unused = engine.unused_storage()?;
        let maps: Vec<&GpuTensor> = std::iter::once(io.input).chain(io.residual).collect();
        let kernel = if reads_storage(engine, &maps) {
            &EXCITE_STORAGE
        } else {
            &EXCITE
        };
        engine.dispatch(DispatchDesc {
            kernel,
            spec: with_flags(engine, kernel, Spec::new(), params.flags),
            params: bytemuck::bytes_of(&params),
            tensors: &[
                io.input,
                io.scale,
                io.residual.unwrap_or(&unused),
                io.output,
            ],
            groups: grid_2d(groups(what, self.len() / 4, WG)?),
            flops: 2.0 * self.len() as f64,
        })
    }
}

uniform! {
    struct Params {
        pixels: u32,
        c4: u32,
        batch: u32,
        flags: u32,
    }
}
