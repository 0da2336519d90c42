//! One error type for the library; every variant says what was expected and where.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("no usable GPU adapter: {0}")]
    NoAdapter(String),

    #[error("adapter '{adapter}' cannot provide limit {limit}: needs {needed}, has {available}")]
    LimitTooLow {
        adapter: String,
        limit: &'static str,
        needed: u64,
        available: u64,
    },

    #[error("could not create the GPU device: {0}")]
    RequestDevice(#[from] wgpu::RequestDeviceError),

    #[error("shader '{kernel}' failed to compile: {message}")]
    Shader { kernel: String, message: String },

    /// wgpu reported a validation or out-of-memory error while the planner created or
    /// submitted work: `context` names what it was doing.
    #[error("GPU error in {context}: {message}")]
    Gpu { context: String, message: String },

    #[error("GPU readback failed: {0}")]
    Readback(String),

    #[error("invalid shape for {what}: {detail}")]
    Shape { what: String, detail: String },

    #[error("{kernel}: tensor '{tensor}' of {bytes} bytes exceeds the adapter's max_storage_buffer_binding_size of {limit}")]
    BindingTooLarge {
        kernel: String,
        tensor: String,
        bytes: u64,
        limit: u64,
    },

    #[error("{path}: {detail}")]
    File { path: PathBuf, detail: String },

    #[error("weights '{path}': {detail}")]
    Weights { path: PathBuf, detail: String },

    #[error("tensor '{name}': {detail}")]
    Tensor { name: String, detail: String },

    /// An application texture the planner cannot read as the camera it stands for.
    #[error("texture '{name}': {detail}")]
    Texture { name: String, detail: String },

    #[error("invalid input: {0}")]
    Input(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn shape(what: impl Into<String>, detail: impl Into<String>) -> Self {
        Error::Shape {
            what: what.into(),
            detail: detail.into(),
        }
    }
}
