//! DriveSuprim trajectory planning as hand-written WGSL compute kernels on wgpu.
//!
//! Layers, bottom up: [`gpu`] (device, pipelines, dispatch recording), [`kernels`] (one wrapper
//! per shader under `shaders/`), [`model`] (DriveSuprim built from them: [`Planner`]).

pub mod augment;
pub mod error;
pub mod gpu;
pub mod io;
pub mod kernels;
pub mod model;

pub use error::{Error, Result};
pub use gpu::{BackendChoice, Engine, EngineOptions, GpuTensor, Precision};
pub use model::{EgoStatus, Frame, FrameImages, Plan, Planner, PlannerOptions, RgbImage};
