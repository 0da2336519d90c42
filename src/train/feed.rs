//! A batch of training samples from disk into a [`Trainer`]'s inputs: each sample's five
//! cameras decoded on the CPU, uploaded once, and cut into the teacher's view and the student's
//! four views by the GPU's crop-and-shift preprocess (the original view is the unrotated
//! window, which is the plain three-camera input); the ego status, each view's labels and its
//! ground truth (rotated by -angle for the rotated views) written beside them.

use crate::camera::panorama::window_start;
use crate::camera::{CameraUpload, InputKind};
use crate::error::{Error, Result};
use crate::gpu::{Dispatch, Engine};
use crate::io::frames::{load_panorama, read_ego, FrameEntry};
use crate::model::frame::{EgoStatus, FrameImages};
use crate::train::data::{read_scores, Sample, GROUND_TRUTH_POSES};
use crate::train::head::METRICS;
use crate::train::step::{Trainer, VIEWS};

/// One sample read from disk, ready to upload.
pub struct HostSample {
    /// The five cameras' packed RGB bytes, left to right.
    pub cameras: Vec<Vec<u8>>,
    /// The ego status as the model reads it.
    pub status: [f32; EgoStatus::FEATURES],
    /// Per view (the original first): the rotation in degrees, `[8, n]` labels and the poses.
    pub views: Vec<HostView>,
}

/// One view of a sample.
pub struct HostView {
    /// Degrees the view is rotated by (0 for the original).
    pub degrees: f64,
    /// `[8, n]`: every vocabulary entry's label per metric.
    pub labels: Vec<f32>,
    /// The ground truth in the view's frame.
    pub ground_truth: Vec<[f32; 3]>,
}

/// Reads `sample` (validated) for a vocabulary of `n`.
pub fn read_sample(sample: &Sample, n: usize) -> Result<HostSample> {
    if sample.rotations.len() != VIEWS - 1 {
        return Err(Error::File {
            path: sample.dir.join("rotations.json"),
            detail: format!(
                "{} rotated views, a step takes {}",
                sample.rotations.len(),
                VIEWS - 1
            ),
        });
    }
    let entry = FrameEntry {
        id: sample.dir.display().to_string(),
        dir: sample.dir.clone(),
    };
    let frame = load_panorama(&entry, 0.0)?;
    let FrameImages::Panorama { cameras, .. } = frame.images else {
        return Err(Error::Usage("a panorama frame without five cameras".into()));
    };
    let status = read_ego(&sample.dir.join("ego.json"))?.to_features();
    let mut views = Vec::with_capacity(VIEWS);
    views.push(HostView {
        degrees: 0.0,
        labels: read_scores(&sample.dir.join("scores.safetensors"), n)?,
        ground_truth: sample.ground_truth()?,
    });
    for (r, rotation) in sample.rotations.iter().enumerate() {
        views.push(HostView {
            degrees: rotation.degrees,
            labels: read_scores(&rotation.scores, n)?,
            ground_truth: sample.rotated_ground_truth(r)?,
        });
    }
    Ok(HostSample {
        cameras: cameras.into_iter().map(|c| c.data).collect(),
        status,
        views,
    })
}

/// The uploads of a trainer's inputs: one camera buffer, and per batch slot the teacher's and
/// the student's views cut from it.
pub struct StepFeed {
    /// Per slot: the teacher's upload, then the student's views.
    slots: Vec<Vec<CameraUpload>>,
    batch: usize,
    vocab: usize,
}

impl StepFeed {
    /// The uploads writing `trainer`'s image inputs.
    pub fn new(engine: &Engine, trainer: &Trainer) -> Result<Self> {
        let size = trainer.image_size();
        let inputs = trainer.inputs();
        let batch = trainer.config().batch;
        let kind = InputKind::Panorama;
        let pixels = engine.tensor(
            "training camera pixels",
            &CameraUpload::pixels_shape(kind, size),
        )?;
        let mut slots = Vec::with_capacity(batch);
        for slot in 0..batch {
            let targets = std::iter::once(&inputs.teacher_image).chain(&inputs.images);
            let uploads = targets
                .map(|target| {
                    CameraUpload::with_pixels(engine, kind, size, (pixels.clone(), target), slot)
                })
                .collect::<Result<Vec<_>>>()?;
            slots.push(uploads);
        }
        Ok(Self {
            slots,
            batch,
            vocab: trainer.config().model.vocab_size,
        })
    }

    /// Writes `samples` (one per slot) into the trainer's inputs: each slot's cameras are
    /// uploaded and cut into its views before the next slot's replace them.
    pub fn write(
        &mut self,
        engine: &Engine,
        trainer: &Trainer,
        samples: &[HostSample],
    ) -> Result<()> {
        if samples.len() != self.batch {
            return Err(Error::shape(
                "training batch",
                format!("{} samples for a batch of {}", samples.len(), self.batch),
            ));
        }
        let (b, n) = (self.batch, self.vocab);
        let mut status = Vec::with_capacity(b * EgoStatus::FEATURES);
        let mut labels = vec![vec![0f32; METRICS * b * n]; VIEWS];
        let mut truths: Vec<Vec<f32>> = (0..VIEWS)
            .map(|_| Vec::with_capacity(b * GROUND_TRUTH_POSES * 3))
            .collect();
        for (slot, (sample, uploads)) in samples.iter().zip(&mut self.slots).enumerate() {
            let images: Vec<&[u8]> = sample.cameras.iter().map(Vec::as_slice).collect();
            uploads[0].upload(engine, &images)?;
            for (view, upload) in sample.views.iter().zip(&mut uploads[1..]) {
                upload.shift(engine, window_start(view.degrees)?)?;
            }
            let work: Vec<&Dispatch> = uploads.iter().map(CameraUpload::dispatch).collect();
            engine.run(&work)?;
            status.extend_from_slice(&sample.status);
            for (v, view) in sample.views.iter().enumerate() {
                // `[8, n]` per sample into `[8, batch, n]`.
                for m in 0..METRICS {
                    labels[v][(m * b + slot) * n..][..n]
                        .copy_from_slice(&view.labels[m * n..][..n]);
                }
                truths[v].extend(view.ground_truth.iter().flatten());
            }
        }
        let inputs = trainer.inputs();
        engine.write(&inputs.status, 0, bytemuck::cast_slice(&status))?;
        for v in 0..VIEWS {
            engine.write(&inputs.labels[v], 0, bytemuck::cast_slice(&labels[v]))?;
            engine.write(&inputs.ground_truth[v], 0, bytemuck::cast_slice(&truths[v]))?;
        }
        Ok(())
    }
}
