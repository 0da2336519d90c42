//! Camera bytes to the backbone input: crop, stitch, OpenCV INTER_LINEAR resize, /255.

use super::{groups, require, require_len, to_u32};
use crate::error::Result;
use crate::gpu::shader::{Access, Kernel, Spec};
use crate::gpu::uniform::{uniform, UniformLayout};
use crate::gpu::{grid_2d, Dispatch, DispatchDesc, Engine, GpuTensor};
use crate::Size;

pub(crate) const KERNEL: Kernel = Kernel {
    name: "preprocess",
    source: concat!(
        include_str!("../../shaders/stitch_resize.wgsl"),
        include_str!("../../shaders/preprocess.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::Read,
    ],
    params: UniformLayout::of::<Params>(),
    host: &[],
    spec: &[],
};

/// The same crop, stitch and resize reading an application's textures (one per segment). Its
/// dispatches are bound per call (see `camera::textures`), so the bindings here only shape the
/// layout.
pub(crate) const TEXTURES: Kernel = Kernel {
    name: "preprocess_textures",
    source: concat!(
        include_str!("../../shaders/stitch_resize.wgsl"),
        include_str!("../../shaders/preprocess_textures.wgsl")
    ),
    entry: "main",
    bindings: &[
        Access::Uniform,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::Sampled,
        Access::Sampled,
        Access::Sampled,
        Access::Sampled,
        Access::Sampled,
    ],
    params: UniformLayout::of::<Params>(),
    host: &[],
    spec: &[],
};
const WG: usize = 64;
/// Most cameras one layout can stitch (the uniform holds a fixed array of segments).
pub const MAX_SEGMENTS: usize = 5;

/// One camera's crop inside the packed pixel buffer (RGB, 3 bytes a pixel, rows packed).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Segment {
    /// Byte at which the camera's image starts in the pixel buffer.
    pub byte_offset: usize,
    /// Width of the whole camera image in pixels (its rows are `3 * image_width` bytes).
    pub image_width: usize,
    /// First image column of the crop.
    pub crop_x0: usize,
    /// Columns cropped: the segment's width in the strip.
    pub width: usize,
}

/// Crops placed side by side (all starting at row `crop_y0`, `height` rows), and the window of
/// that strip which is resized: columns `x_origin .. x_origin + window_width`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StitchLayout {
    /// The crops, left to right along the strip (1 to [`MAX_SEGMENTS`]).
    pub segments: Vec<Segment>,
    /// First image row of every crop.
    pub crop_y0: usize,
    /// Rows cropped from every image: the strip's height.
    pub height: usize,
    /// First strip column of the resized window.
    pub x_origin: usize,
    /// Columns of the window; `x_origin + window_width` must not pass the strip's width.
    pub window_width: usize,
}

impl StitchLayout {
    /// Side-by-side crops covering the whole strip.
    pub fn new(segments: Vec<Segment>, crop_y0: usize, height: usize) -> Self {
        let window_width = segments.iter().map(|s| s.width).sum();
        Self {
            segments,
            crop_y0,
            height,
            x_origin: 0,
            window_width,
        }
    }

    /// Width of the stitched strip in pixels: the segments' widths summed.
    pub fn strip_width(&self) -> usize {
        self.segments.iter().map(|s| s.width).sum()
    }
}

/// OpenCV's INTER_LINEAR source index and 11-bit fixed-point weights for each destination
/// column: coordinates in f64 then f32, `floor`, border clamping, weights rounded half to even
/// and saturated to i16, as `cv::resize` does for 8-bit images.
pub fn opencv_linear_coeffs(src: usize, dst: usize) -> (Vec<u32>, Vec<u32>, Vec<u32>) {
    let scale = 1.0 / (dst as f64 / src as f64);
    let mut index = Vec::with_capacity(dst);
    let mut w0 = Vec::with_capacity(dst);
    let mut w1 = Vec::with_capacity(dst);
    for d in 0..dst {
        let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
        let mut sx = f.floor() as i64;
        let mut frac = f - sx as f32;
        if sx < 0 {
            frac = 0.0;
            sx = 0;
        }
        if sx >= src as i64 - 1 {
            frac = 0.0;
            sx = src as i64 - 1;
        }
        let fixed = |c: f32| (c * 2048.0).round_ties_even().clamp(-32768.0, 32767.0) as u32;
        index.push(sx as u32);
        w0.push(fixed(1.0 - frac));
        w1.push(fixed(frac));
    }
    (index, w0, w1)
}

fn check_window(layout: &StitchLayout) -> Result<()> {
    require(
        layout.window_width > 0
            && layout.height > 0
            && layout.x_origin + layout.window_width <= layout.strip_width(),
        "preprocess",
        || {
            format!(
                "window {}..{} lies outside the {}-pixel strip",
                layout.x_origin,
                layout.x_origin + layout.window_width,
                layout.strip_width()
            )
        },
    )
}

/// Resizes the layout's window to `out` pixels, written from pixel `out_offset` of the output
/// (a batch slot); building it uploads the coefficient tables.
pub struct Preprocess {
    layout: StitchLayout,
    out: Size,
    out_offset: usize,
    coeffs: GpuTensor,
    to_unit: GpuTensor,
}

/// `pixels`: the packed RGB bytes the layout's segments point into; `out`: `[.., h, w, 4]`
/// floats.
#[derive(Copy, Clone)]
pub struct PreprocessIo<'a> {
    /// The packed camera bytes, four to a little-endian word (see [`pack_bytes`]).
    pub pixels: &'a GpuTensor,
    /// Receives the resized RGB in `[0, 1]`, the fourth lane 0.
    pub out: &'a GpuTensor,
}

impl Preprocess {
    /// Checks the layout (1 to [`MAX_SEGMENTS`] segments, each crop inside its image, the window
    /// inside the strip, a non-empty output) and uploads the resize and byte-to-unit tables.
    pub fn new(
        engine: &Engine,
        layout: StitchLayout,
        out: Size,
        out_offset: usize,
    ) -> Result<Self> {
        let what = "preprocess";
        require(
            !layout.segments.is_empty() && layout.segments.len() <= MAX_SEGMENTS,
            what,
            || {
                format!(
                    "{} segments; 1 to {MAX_SEGMENTS} supported",
                    layout.segments.len()
                )
            },
        )?;
        check_window(&layout)?;
        for s in &layout.segments {
            require(s.crop_x0 + s.width <= s.image_width, what, || {
                format!(
                    "crop {}..{} exceeds image width {}",
                    s.crop_x0,
                    s.crop_x0 + s.width,
                    s.image_width
                )
            })?;
        }
        require(out.pixels() > 0, what, || "empty output".into())?;
        let (xi, x0, x1) = opencv_linear_coeffs(layout.window_width, out.width);
        let (yi, y0, y1) = opencv_linear_coeffs(layout.height, out.height);
        let table: Vec<u32> = [xi, x0, x1, yi, y0, y1].concat();
        let coeffs = engine.upload_u32("resize coefficients", &table, &[table.len()])?;
        let unit: Vec<f32> = (0..256).map(|v| v as f32 / 255.0).collect();
        let to_unit = engine.upload_f32("u8 to unit", &unit, &[256])?;
        Ok(Self {
            layout,
            out,
            out_offset,
            coeffs,
            to_unit,
        })
    }

    /// Size of the resized image.
    pub fn out_size(&self) -> Size {
        self.out
    }

    /// The layout, with the window where [`Preprocess::shift`] last put it.
    pub fn layout(&self) -> &StitchLayout {
        &self.layout
    }

    /// Moves the window to start at `x_origin` in a dispatch built by [`Preprocess::build`]
    /// (the panoramic crop-and-shift), without rebuilding it.
    pub fn shift(&mut self, engine: &Engine, d: &Dispatch, x_origin: usize) -> Result<()> {
        let mut moved = self.layout.clone();
        moved.x_origin = x_origin;
        check_window(&moved)?;
        self.layout = moved;
        engine.update_params(d, bytemuck::bytes_of(&self.params()?))
    }

    /// Writes `[out.height, out.width, 4]` floats starting at pixel `out_offset` of `io.out`.
    pub fn build(&self, engine: &Engine, io: PreprocessIo<'_>) -> Result<Dispatch> {
        let what = "preprocess";
        let l = &self.layout;
        let needed_bytes = l
            .segments
            .iter()
            .map(|s| s.byte_offset + (l.crop_y0 + l.height) * s.image_width * 3)
            .max()
            .unwrap_or(0);
        require_len("preprocess pixels", io.pixels, needed_bytes.div_ceil(4))?;
        let pixels_out = self.out.pixels();
        require_len(
            "preprocess output",
            io.out,
            (self.out_offset + pixels_out) * 4,
        )?;
        let params = self.params()?;
        engine.dispatch(DispatchDesc {
            kernel: &KERNEL,
            spec: Spec::new(),
            params: bytemuck::bytes_of(&params),
            tensors: &[&self.coeffs, &self.to_unit, io.out, io.pixels],
            groups: grid_2d(groups(what, pixels_out, WG)?),
            flops: (pixels_out * 30) as f64,
        })
    }

    /// The texture variant's uniform for this layout with its window at `x_origin`, written
    /// from pixel `out_offset`; `srgb[i]` says whether segment `i`'s texture view decodes sRGB.
    pub(crate) fn texture_params(
        &self,
        x_origin: usize,
        out_offset: usize,
        srgb: &[bool],
    ) -> Result<Vec<u8>> {
        let mut moved = self.layout.clone();
        moved.x_origin = x_origin;
        check_window(&moved)?;
        let mut params = self.params_for(&moved, out_offset)?;
        for (seg, &s) in params.seg.iter_mut().zip(srgb) {
            seg.source = u32::from(s);
        }
        Ok(bytemuck::bytes_of(&params).to_vec())
    }

    /// The resize coefficients and the byte-to-unit table the kernel reads.
    pub(crate) fn tables(&self) -> (&GpuTensor, &GpuTensor) {
        (&self.coeffs, &self.to_unit)
    }

    /// The grid of one dispatch.
    pub(crate) fn grid(&self) -> Result<[u32; 3]> {
        Ok(grid_2d(groups("preprocess", self.out.pixels(), WG)?))
    }

    fn params(&self) -> Result<Params> {
        self.params_for(&self.layout, self.out_offset)
    }

    /// The uniform for `l` (this kernel's layout, its window possibly moved), written from
    /// pixel `out_offset`.
    fn params_for(&self, l: &StitchLayout, out_offset: usize) -> Result<Params> {
        let what = "preprocess";
        let mut seg = [bytemuck::Zeroable::zeroed(); MAX_SEGMENTS];
        for (dst, s) in seg.iter_mut().zip(&l.segments) {
            *dst = SegmentParams {
                source: to_u32(what, s.byte_offset)?,
                image_width: to_u32(what, s.image_width)?,
                crop_x0: to_u32(what, s.crop_x0)?,
                width: to_u32(what, s.width)?,
            };
        }
        Ok(Params {
            out_w: to_u32(what, self.out.width)?,
            out_h: to_u32(what, self.out.height)?,
            src_w: to_u32(what, l.window_width)?,
            src_h: to_u32(what, l.height)?,
            segments: to_u32(what, l.segments.len())?,
            crop_y0: to_u32(what, l.crop_y0)?,
            x_origin: to_u32(what, l.x_origin)?,
            out_offset: to_u32(what, out_offset)?,
            seg,
        })
    }
}

uniform! {
    struct SegmentParams {
        source: u32,
        image_width: u32,
        crop_x0: u32,
        width: u32,
    }
}

uniform! {
    struct Params {
        out_w: u32,
        out_h: u32,
        src_w: u32,
        src_h: u32,
        segments: u32,
        crop_y0: u32,
        x_origin: u32,
        out_offset: u32,
        seg: [SegmentParams; MAX_SEGMENTS],
    }
}

/// Packs RGB bytes into little-endian words, zero-padding the last one.
pub fn pack_bytes(bytes: &[u8]) -> Vec<u32> {
    bytes
        .chunks(4)
        .map(|c| {
            let mut w = [0u8; 4];
            w[..c.len()].copy_from_slice(c);
            u32::from_le_bytes(w)
        })
        .collect()
}
