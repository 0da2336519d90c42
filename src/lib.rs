//! DriveSuprim trajectory planning as hand-written WGSL compute kernels on wgpu.
//!
//! Layers, bottom up: [`gpu`] (device, pipelines, tensors, the memory planner, dispatch
//! recording), [`kernels`] (one wrapper per shader under `shaders/`), [`camera`] (the camera
//! rig and the upload into the model input), [`model`] (DriveSuprim built from them:
//! [`Planner`]), [`augment`] (the rotation augmentation) and [`io`] (frame folders, outputs,
//! overlays). See ARCHITECTURE.md.

pub mod augment;
pub mod camera;
pub mod error;
pub mod files;
pub mod gpu;
pub mod io;
pub mod kernels;
pub mod model;
mod size;

pub use error::{Error, Result};
pub use gpu::{BackendChoice, Engine, EngineOptions, GpuTensor, Precision};
pub use model::{EgoStatus, Frame, FrameImages, Plan, Planner, PlannerOptions, RgbImage};
pub use size::Size;
