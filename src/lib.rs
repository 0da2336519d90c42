//! DriveSuprim trajectory planning as hand-written WGSL compute kernels on wgpu.
//!
//! Layers, bottom up: [`gpu`] (device, pipelines, dispatch recording), [`kernels`] (one wrapper
//! per shader under `shaders/`).

pub mod error;
pub mod gpu;
pub mod kernels;

pub use error::{Error, Result};
pub use gpu::{BackendChoice, Engine, EngineOptions, GpuTensor};
