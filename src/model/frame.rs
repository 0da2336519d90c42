//! What the planner takes and returns.
#![deny(missing_docs)]

use crate::camera::InputKind;
use crate::error::{Error, Result, StatusError};

/// An 8-bit RGB image, rows packed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width * height * 3` bytes, R, G, B per pixel, rows top to bottom.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// An image of `width x height` over `data`, which must hold exactly its bytes.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        if data.len() != width * height * 3 {
            return Err(Error::Image {
                camera: "image".into(),
                detail: format!(
                    "{width}x{height} needs {} bytes of RGB, got {}",
                    width * height * 3,
                    data.len()
                ),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }
}

/// The camera input of one frame.
#[derive(Clone, Debug)]
pub enum FrameImages {
    /// CAM_L0, CAM_F0, CAM_R0 as recorded (1920x1080), cropped and stitched as the official
    /// feature builder does.
    Cameras {
        /// CAM_L0.
        left: RgbImage,
        /// CAM_F0.
        front: RgbImage,
        /// CAM_R0.
        right: RgbImage,
    },
    /// An image already at the model's input size.
    Stitched(RgbImage),
    /// CAM_L1, CAM_L0, CAM_F0, CAM_R0, CAM_R1 as recorded (1920x1080), seen through the
    /// panoramic crop-and-shift for a view rotated by `angle_deg` (positive: turning left).
    Panorama {
        /// In [`InputKind::names`] order.
        cameras: Box<[RgbImage; 5]>,
        /// The rotation, within the range the panorama covers.
        angle_deg: f64,
    },
}

impl FrameImages {
    /// Which input kind these images are.
    pub fn kind(&self) -> InputKind {
        match self {
            FrameImages::Cameras { .. } => InputKind::Cameras,
            FrameImages::Stitched(_) => InputKind::Stitched,
            FrameImages::Panorama { .. } => InputKind::Panorama,
        }
    }

    /// The images in upload order ([`InputKind::names`]).
    pub fn images(&self) -> Vec<&RgbImage> {
        match self {
            FrameImages::Cameras { left, front, right } => vec![left, front, right],
            FrameImages::Stitched(img) => vec![img],
            FrameImages::Panorama { cameras, .. } => cameras.iter().collect(),
        }
    }
}

/// Ego status: driving command one-hot `[left, straight, right, unknown]`, velocity and
/// acceleration `(x, y)` in the ego frame.
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct EgoStatus {
    /// `[left, straight, right, unknown]`, one of them 1.
    pub driving_command: [f32; 4],
    /// m/s, `(x, y)` in the ego frame (x forward, y left).
    pub velocity: [f32; 2],
    /// m/s², `(x, y)` in the ego frame.
    pub acceleration: [f32; 2],
}

impl EgoStatus {
    /// Values the status encoding takes: the command's four, then velocity and acceleration.
    pub const FEATURES: usize = 8;

    /// The status as the model's status encoding reads it.
    pub fn to_features(&self) -> [f32; Self::FEATURES] {
        let c = self.driving_command;
        [
            c[0],
            c[1],
            c[2],
            c[3],
            self.velocity[0],
            self.velocity[1],
            self.acceleration[0],
            self.acceleration[1],
        ]
    }

    /// Fastest plausible ego speed (m/s, 252 km/h) and strongest plausible acceleration (m/s²)
    /// under [`StatusCheck::physical`].
    pub const MAX_SPEED: f32 = 70.0;
    /// See [`EgoStatus::MAX_SPEED`].
    pub const MAX_ACCELERATION: f32 = 30.0;

    /// Checks the values are finite, and what `check` asks for.
    pub fn validate(&self, check: StatusCheck) -> Result<()> {
        if self.to_features().iter().any(|v| !v.is_finite()) {
            return Err(StatusError::NonFinite(format!("{self:?}")).into());
        }
        let c = self.driving_command;
        let one_hot =
            c.iter().filter(|&&v| v == 1.0).count() == 1 && c.iter().all(|&v| v == 0.0 || v == 1.0);
        if check.one_hot && !one_hot {
            return Err(StatusError::CommandNotOneHot { command: c }.into());
        }
        let norm = |v: [f32; 2]| v[0].hypot(v[1]);
        if check.physical && norm(self.velocity) > Self::MAX_SPEED {
            return Err(StatusError::Speed {
                velocity: self.velocity,
                speed: norm(self.velocity),
                max: Self::MAX_SPEED,
            }
            .into());
        }
        if check.physical && norm(self.acceleration) > Self::MAX_ACCELERATION {
            return Err(StatusError::Acceleration {
                acceleration: self.acceleration,
                norm: norm(self.acceleration),
                max: Self::MAX_ACCELERATION,
            }
            .into());
        }
        Ok(())
    }
}

/// Which sanity checks an ego status must pass besides being finite.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct StatusCheck {
    /// The driving command has exactly one 1 and three 0s.
    pub one_hot: bool,
    /// Speed and acceleration within [`EgoStatus::MAX_SPEED`] and
    /// [`EgoStatus::MAX_ACCELERATION`].
    pub physical: bool,
}

impl Default for StatusCheck {
    fn default() -> Self {
        Self {
            one_hot: true,
            physical: true,
        }
    }
}

/// One frame to plan: its camera images and the ego status.
#[derive(Clone, Debug)]
pub struct Frame {
    /// The camera input.
    pub images: FrameImages,
    /// The ego status at the frame.
    pub status: EgoStatus,
}

/// One of the top-k candidates.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Candidate {
    /// Its index in the trajectory vocabulary.
    pub vocab_index: usize,
    /// Its combined score after the first decoder, which chose it.
    pub stage1_score: f32,
    /// Its combined score after the refinement decoder, which decides.
    pub refinement_score: f32,
}

/// The planner's answer for one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// The selected trajectory's index in the vocabulary.
    pub vocab_index: usize,
    /// The refinement score of the chosen candidate.
    pub score: f32,
    /// `(x, y, heading)` at 0.1 s .. 4.0 s in the ego frame.
    pub trajectory: Vec<[f32; 3]>,
    /// The top-k candidates in stage-1 order (descending stage-1 score).
    pub top_k: Vec<Candidate>,
}

impl Plan {
    /// Why this plan is not one to drive by, if its score or trajectory is not finite (NaN
    /// weights, or every candidate vetoed by the official two-step logarithms); `None` for a
    /// usable plan. `dsup-wgpu infer` reports such a frame as failed with this message.
    pub fn unusable(&self) -> Option<String> {
        if !self.score.is_finite() {
            return Some(format!(
                "the selected candidate's score is {}: the model cannot tell the candidates apart \
                 (non-finite weights, or every candidate vetoed)",
                self.score
            ));
        }
        if self.trajectory.iter().flatten().any(|v| !v.is_finite()) {
            return Some("the selected trajectory has a non-finite pose".into());
        }
        None
    }
}
