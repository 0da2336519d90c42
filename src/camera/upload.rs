//! Camera bytes onto the GPU and into the model input: one upload buffer per batch slot and
//! input kind, and the preprocess dispatch (crop, stitch, OpenCV resize, /255) that reads it.

use super::{
    panorama_layout, stitched_layout, three_camera_layout, CAMERA_SIZE, CENTRED_WINDOW,
    FRONT_CAMERAS, PANORAMA_CAMERAS,
};
use crate::error::{Error, Result};
use crate::gpu::{Dispatch, Engine, GpuTensor};
use crate::kernels::preprocess::{Preprocess, PreprocessIo};
use crate::Size;

/// Which images a frame brings.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum InputKind {
    /// [`FRONT_CAMERAS`] as recorded, cropped and stitched as the official feature builder does.
    Cameras,
    /// One image already at the model's input size.
    Stitched,
    /// [`PANORAMA_CAMERAS`] as recorded, seen through the shifted window of a rotated view.
    Panorama,
}

impl InputKind {
    /// Every input kind, in the order of [`InputKind::index`].
    pub const ALL: [InputKind; 3] = [InputKind::Cameras, InputKind::Stitched, InputKind::Panorama];

    /// The position of the kind in [`InputKind::ALL`].
    pub fn index(self) -> usize {
        match self {
            InputKind::Cameras => 0,
            InputKind::Stitched => 1,
            InputKind::Panorama => 2,
        }
    }

    /// The images' names, in upload order.
    pub fn names(self) -> &'static [&'static str] {
        match self {
            InputKind::Cameras => &FRONT_CAMERAS,
            InputKind::Stitched => &["stitched image"],
            InputKind::Panorama => &PANORAMA_CAMERAS,
        }
    }

    /// The size every image of this kind must have, for a model taking `model` input.
    pub fn image_size(self, model: Size) -> Size {
        match self {
            InputKind::Stitched => model,
            InputKind::Cameras | InputKind::Panorama => CAMERA_SIZE,
        }
    }

    /// A short name for messages and profiles.
    pub(crate) fn label(self) -> &'static str {
        match self {
            InputKind::Cameras => "cameras",
            InputKind::Stitched => "stitched",
            InputKind::Panorama => "panorama",
        }
    }
}

/// The upload buffer and preprocess dispatch of one input kind for one batch slot.
pub struct CameraUpload {
    kind: InputKind,
    image: Size,
    pixels: GpuTensor,
    pre: Preprocess,
    dispatch: Dispatch,
}

impl CameraUpload {
    /// The upload buffer's shape (32-bit words of packed RGB) for `kind`'s images.
    pub fn pixels_shape(kind: InputKind, model: Size) -> [usize; 1] {
        let bytes = kind.names().len() * kind.image_size(model).pixels() * 3;
        [bytes.div_ceil(4)]
    }

    /// Writes the model input (`model` pixels) of batch slot `slot` into `input`
    /// (`[batch, h, w, 4]`), from a new upload buffer. A panorama starts with the unrotated
    /// window.
    pub fn new(
        engine: &Engine,
        kind: InputKind,
        model: Size,
        input: &GpuTensor,
        slot: usize,
    ) -> Result<Self> {
        let label = format!("{} pixels", kind.label());
        let pixels = engine.tensor(&label, &Self::pixels_shape(kind, model))?;
        Self::with_pixels(engine, kind, model, (pixels, input), slot)
    }

    /// As [`CameraUpload::new`], into `pixels` (of [`CameraUpload::pixels_shape`]).
    pub fn with_pixels(
        engine: &Engine,
        kind: InputKind,
        model: Size,
        (pixels, input): (GpuTensor, &GpuTensor),
        slot: usize,
    ) -> Result<Self> {
        let image = kind.image_size(model);
        let layout = match kind {
            InputKind::Cameras => three_camera_layout(),
            InputKind::Stitched => stitched_layout(model),
            InputKind::Panorama => panorama_layout(CENTRED_WINDOW),
        };
        let pre = Preprocess::new(engine, layout, model, slot * model.pixels())?;
        let dispatch = pre
            .build(
                engine,
                PreprocessIo {
                    pixels: &pixels,
                    out: input,
                },
            )?
            .in_stage("preprocess")
            .in_part(kind.label());
        Ok(Self {
            kind,
            image,
            pixels,
            pre,
            dispatch,
        })
    }

    /// The input kind this upload was built for.
    pub fn kind(&self) -> InputKind {
        self.kind
    }

    /// Queues the images (packed RGB rows, in [`InputKind::names`] order) for the next submit.
    pub fn upload(&self, engine: &Engine, images: &[&[u8]]) -> Result<()> {
        let names = self.kind.names();
        if images.len() != names.len() {
            return Err(Error::CameraCount {
                input: self.kind.label().to_string(),
                given: images.len(),
                expected: names.len(),
            });
        }
        let each = self.image.pixels() * 3;
        for (i, (name, img)) in names.iter().zip(images).enumerate() {
            if img.len() != each {
                return Err(Error::Image {
                    camera: name.to_string(),
                    detail: format!("{} bytes; a {} RGB image has {each}", img.len(), self.image),
                });
            }
            let offset = (i * each) as u64;
            if img.len().is_multiple_of(4) {
                engine.write(&self.pixels, offset, img)?;
            } else {
                // Buffer writes are whole 32-bit words; only odd-sized stitched views get here.
                let mut padded = img.to_vec();
                padded.resize(img.len().next_multiple_of(4), 0);
                engine.write(&self.pixels, offset, &padded)?;
            }
        }
        Ok(())
    }

    /// Moves a panorama's window to start at panorama column `window_start`.
    pub fn shift(&mut self, engine: &Engine, window_start: usize) -> Result<()> {
        if self.kind != InputKind::Panorama {
            return Err(Error::Usage(format!(
                "only a panorama input has a window to shift, not the {} input",
                self.kind.label()
            )));
        }
        self.pre.shift(engine, &self.dispatch, window_start)
    }

    /// The preprocess dispatch writing this slot's model input.
    pub fn dispatch(&self) -> &Dispatch {
        &self.dispatch
    }
}
