//! DriveSuprim's rotation augmentation: the panoramic crop-and-shift of the camera strip, the
//! matching rotation of trajectories, and how far plans move under it.

pub mod robustness;
pub mod rotation;
mod views;

pub use views::RotatedViews;
