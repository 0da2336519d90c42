//! DriveSuprim's rotation augmentation: the panoramic crop-and-shift of the camera strip and the
//! matching rotation of trajectories.

pub mod robustness;
pub mod rotation;
