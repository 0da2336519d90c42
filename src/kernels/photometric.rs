//! The student's photometric augmentation, as the official feature builder composes
//! torchvision's transforms on the float image: colour jitter (brightness 0.4, contrast 0.4,
//! saturation 0.2, hue 0.1, in a random order; probability 0.8), greyscale (0.2), a 9-tap
//! Gaussian blur with sigma in [0.1, 2] (0.9 for the original view, 0.5 for the rotated ones:
//! the official wrapper inverts its argument) and, for the original view only, solarize at 0.5
//! (0.2). Each image's draw is made on the host ([`PhotoDraw::sample`]) and read by the kernels
//! from a small buffer; four passes over a batch of `[h, w, 4]` images, in place. No gradient
//! flows through it (it is data, as in the official code).

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};

pub(crate) const MEAN: Kernel = Kernel {
    name: "photometric_mean",
    source: concat!(
        include_str!("../../shaders/photometric_mean.wgsl"),
        include_str!("../../shaders/photometric_ops.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<ColourParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const COLOUR: Kernel = Kernel {
    name: "photometric_colour",
    source: concat!(
        include_str!("../../shaders/photometric_colour.wgsl"),
        include_str!("../../shaders/photometric_ops.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<ColourParams>(),
    host: &[],
    spec: &[],
};

pub(crate) const BLUR: Kernel = Kernel {
    name: "photometric_blur",
    source: concat!(
        include_str!("../../shaders/photometric_blur.wgsl"),
        include_str!("../../shaders/photometric_ops.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
    params: UniformLayout::of::<BlurParams>(),
    host: &[],
    spec: &[],
};

/// Words of one image's draw in the draws buffer.
pub const DRAW_WORDS: usize = 32;
/// Slices of an image summed by separate workgroups for the contrast's mean.
pub const MEAN_CHUNKS: usize = 64;
/// The blur's taps (torchvision's kernel size 9).
pub const TAPS: usize = 9;
const WG: usize = 64;

/// One image's random choices.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct PhotoDraw {
    /// The colour jitter is applied (else none of its operations).
    pub jitter: bool,
    /// The jitter's operations in order: 0 brightness, 1 contrast, 2 saturation, 3 hue.
    pub order: [u32; 4],
    /// Brightness, contrast and saturation factors, and the hue shift.
    pub factors: [f32; 4],
    /// Greyscale.
    pub grey: bool,
    /// The blur's sigma, when blurred.
    pub blur_sigma: Option<f32>,
    /// Solarize at 0.5.
    pub solarize: bool,
}

impl PhotoDraw {
    /// No change at all.
    pub const IDENTITY: Self = Self {
        jitter: false,
        order: [0, 1, 2, 3],
        factors: [1.0, 1.0, 1.0, 0.0],
        grey: false,
        blur_sigma: None,
        solarize: false,
    };

    /// A draw with the official probabilities, from `unit` (uniform in [0, 1)): the original
    /// view's (blur 0.9, solarize 0.2) or a rotated view's (blur 0.5, no solarize).
    pub fn sample(mut unit: impl FnMut() -> f64, original: bool) -> Self {
        let jitter = unit() < 0.8;
        let mut order = [0u32, 1, 2, 3];
        for i in (1..4).rev() {
            let j = ((unit() * (i + 1) as f64) as usize).min(i);
            order.swap(i, j);
        }
        let ranges = [(0.6, 1.4), (0.6, 1.4), (0.8, 1.2), (-0.1, 0.1)];
        let factors = ranges.map(|(lo, hi): (f64, f64)| (lo + (hi - lo) * unit()) as f32);
        let grey = unit() < 0.2;
        let blur = unit() < if original { 0.9 } else { 0.5 };
        let sigma = (0.1 + 1.9 * unit()) as f32;
        let solarize = original && unit() < 0.2;
        Self {
            jitter,
            order,
            factors,
            grey,
            blur_sigma: blur.then_some(sigma),
            solarize,
        }
    }

    /// The blur's taps as torchvision computes them in float32 (the pdf of -4..4 over sigma,
    /// normalised by its sum); without blur the identity taps.
    pub fn taps(&self) -> [f32; TAPS] {
        let Some(sigma) = self.blur_sigma else {
            let mut id = [0.0; TAPS];
            id[TAPS / 2] = 1.0;
            return id;
        };
        let half = (TAPS / 2) as f32;
        let pdf: [f32; TAPS] = std::array::from_fn(|i| {
            let x = (i as f32 - half) / sigma;
            (-0.5 * (x * x)).exp()
        });
        let sum: f32 = pdf.iter().sum();
        pdf.map(|v| v / sum)
    }

    /// The words the kernels read (see `shaders/photometric_ops.wgsl`).
    pub fn words(&self) -> [f32; DRAW_WORDS] {
        let mut w = [0f32; DRAW_WORDS];
        let flag = |b: bool| f32::from_bits(u32::from(b));
        w[0] = flag(self.jitter);
        for (k, op) in self.order.iter().enumerate() {
            w[1 + k] = f32::from_bits(*op);
        }
        w[5] = flag(self.grey);
        w[6] = flag(self.solarize);
        w[8..12].copy_from_slice(&self.factors);
        w[12..12 + TAPS].copy_from_slice(&self.taps());
        w
    }
}

/// The augmentation of `images` images of `width` x `height`.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Photometric {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Images of the batch.
    pub images: usize,
}

/// The tensors of [`Photometric::build`].
pub struct PhotometricIo<'a> {
    /// The draws, [`DRAW_WORDS`] per image; the batch's start at image `draw_offset`.
    pub draws: &'a GpuTensor,
    /// The first draw of this batch.
    pub draw_offset: usize,
    /// `[images, h, w, 4]`, augmented in place.
    pub images: &'a GpuTensor,
    /// Two scratch tensors of the images' size.
    pub scratch: [&'a GpuTensor; 2],
    /// `images * MEAN_CHUNKS` floats of scratch.
    pub partials: &'a GpuTensor,
}

impl Photometric {
    /// Floats of the batch.
    pub fn floats(&self) -> usize {
        self.images * self.height * self.width * 4
    }

    /// The four passes: the contrast's means, the colour, the blur along rows, the blur along
    /// columns with the solarize.
    pub fn build(&self, engine: &Engine, io: PhotometricIo<'_>) -> Result<Vec<Dispatch>> {
        let what = "photometric augmentation";
        require(
            self.width > TAPS / 2 && self.height > TAPS / 2 && self.images > 0,
            what,
            || {
                format!(
                    "{self:?}: the blur's reflection needs images of more than {} pixels a side",
                    TAPS / 2
                )
            },
        )?;
        require_len(
            "photometric draws",
            io.draws,
            (io.draw_offset + self.images) * DRAW_WORDS,
        )?;
        for t in [io.images, io.scratch[0], io.scratch[1]] {
            require_len("photometric image", t, self.floats())?;
        }
        require_len(
            "photometric partials",
            io.partials,
            self.images * MEAN_CHUNKS,
        )?;
        let pixels = self.images * self.width * self.height;
        let colour = ColourParams {
            width: to_u32(what, self.width)?,
            height: to_u32(what, self.height)?,
            images: to_u32(what, self.images)?,
            draw_offset: to_u32(what, io.draw_offset)?,
            chunks: MEAN_CHUNKS as u32,
            _pad: [0; 3],
        };
        let blur = |axis: u32, solarize: u32| -> Result<BlurParams> {
            Ok(BlurParams {
                width: colour.width,
                height: colour.height,
                images: colour.images,
                draw_offset: colour.draw_offset,
                axis,
                solarize,
                _pad: [0; 2],
            })
        };
        let per_pixel = grid_2d(groups(what, pixels, WG)?);
        let mean = engine.dispatch(DispatchDesc {
            kernel: &MEAN,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&colour),
            tensors: &[io.draws, io.images, io.partials],
            groups: [MEAN_CHUNKS as u32, colour.images, 1],
            flops: (pixels * 5) as f64,
        })?;
        let colour_pass = engine.dispatch(DispatchDesc {
            kernel: &COLOUR,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&colour),
            tensors: &[io.draws, io.images, io.partials, io.scratch[0]],
            groups: per_pixel,
            flops: (pixels * 40) as f64,
        })?;
        let rows = engine.dispatch(DispatchDesc {
            kernel: &BLUR,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&blur(0, 0)?),
            tensors: &[io.draws, io.scratch[0], io.scratch[1]],
            groups: per_pixel,
            flops: (pixels * TAPS * 6) as f64,
        })?;
        let columns = engine.dispatch(DispatchDesc {
            kernel: &BLUR,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&blur(1, 1)?),
            tensors: &[io.draws, io.scratch[1], io.images],
            groups: per_pixel,
            flops: (pixels * TAPS * 6) as f64,
        })?;
        Ok(vec![mean, colour_pass, rows, columns])
    }
}

uniform! {
    struct ColourParams {
        width: u32,
        height: u32,
        images: u32,
        draw_offset: u32,
        chunks: u32,
        _pad: [u32; 3],
    }
}

uniform! {
    struct BlurParams {
        width: u32,
        height: u32,
        images: u32,
        draw_offset: u32,
        axis: u32,
        solarize: u32,
        _pad: [u32; 2],
    }
}
