//! Rotated views rendered on the GPU: the same crop-and-shift upload the planner's panorama
//! input uses, read back as 8-bit images (what `dsup-wgpu augment` writes for training).

use crate::augment::rotation::window_start;
use crate::camera::{CameraUpload, InputKind};
use crate::error::{Error, Result};
use crate::gpu::{Engine, GpuTensor};
use crate::model::RgbImage;
use crate::Size;

/// Renders rotated panorama views of five recorded cameras on the GPU, reusing one upload and
/// one output tensor for every view.
pub struct RotatedViews {
    engine: Engine,
    upload: CameraUpload,
    view: GpuTensor,
    size: Size,
}

impl RotatedViews {
    /// Views of `size` pixels (the model's input size).
    pub fn new(engine: &Engine, size: Size) -> Result<Self> {
        let view = engine.tensor("rotated view", &[size.height, size.width, 4])?;
        let upload = CameraUpload::new(engine, InputKind::Panorama, size, &view, 0)?;
        Ok(Self {
            engine: engine.clone(),
            upload,
            view,
            size,
        })
    }

    /// The view rotated by `theta_deg` (positive: the ego turns left) of the five recorded
    /// cameras, in `camera::PANORAMA_CAMERAS` order.
    pub fn render(&mut self, cameras: &[&RgbImage; 5], theta_deg: f64) -> Result<RgbImage> {
        let bytes: Vec<&[u8]> = cameras.iter().map(|c| c.data.as_slice()).collect();
        self.upload.upload(&self.engine, &bytes)?;
        self.upload.shift(&self.engine, window_start(theta_deg)?)?;
        self.engine.run(&[self.upload.dispatch()])?;
        let view = self.engine.read_f32(&self.view)?;
        // The preprocess writes v / 255 for 8-bit v, so rounding recovers the byte exactly.
        let rgb: Vec<u8> = view
            .chunks_exact(4)
            .flat_map(|p| p[..3].iter().map(|v| (v * 255.0).round() as u8))
            .collect();
        RgbImage::new(self.size.width, self.size.height, rgb)
            .map_err(|e| Error::Usage(format!("rotated view: {e}")))
    }
}
