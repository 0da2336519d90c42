//! One error type for the library; every variant says what was expected and where.
#![deny(missing_docs)]

use std::path::PathBuf;

/// Everything the library can fail with. Each message names the file, tensor, kernel or
/// texture concerned and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No adapter matched the request (backend, name) on this machine.
    #[error("no usable GPU adapter: {0}")]
    NoAdapter(String),

    #[error("adapter '{adapter}' cannot provide limit {limit}: needs {needed}, has {available}")]
    /// The adapter or device offers less of a limit than the kernels need.
    LimitTooLow {
        /// The adapter's description.
        adapter: String,
        /// The `wgpu::Limits` field.
        limit: &'static str,
        /// What the kernels need.
        needed: u64,
        /// What the adapter offers.
        available: u64,
    },

    /// wgpu refused the device request.
    #[error("could not create the GPU device: {0}")]
    RequestDevice(#[from] wgpu::RequestDeviceError),

    #[error("shader '{kernel}' failed to compile: {message}")]
    /// A kernel failed to specialise or compile.
    Shader {
        /// The kernel variant, e.g. `matmul_tex::main[TM=8u,...]`.
        kernel: String,
        /// The preprocessor's or the compiler's message.
        message: String,
    },

    /// wgpu reported a validation or out-of-memory error while the planner created or
    /// submitted work: `context` names what it was doing.
    #[error("GPU error in {context}: {message}")]
    Gpu {
        /// What the planner was doing.
        context: String,
        /// wgpu's message.
        message: String,
    },

    /// Mapping or polling for a readback failed (a lost device, an abandoned map).
    #[error("GPU readback failed: {0}")]
    Readback(String),

    #[error("invalid shape for {what}: {detail}")]
    /// A kernel was given tensors or sizes it cannot take.
    Shape {
        /// The kernel or tensor.
        what: String,
        /// What was wrong and what was expected.
        detail: String,
    },

    #[error("{kernel}: tensor '{tensor}' of {bytes} bytes exceeds the adapter's max_storage_buffer_binding_size of {limit}")]
    /// A tensor is larger than one storage binding may be on this adapter (a batch too large
    /// for it, typically).
    BindingTooLarge {
        /// The kernel variant.
        kernel: String,
        /// The tensor's label.
        tensor: String,
        /// Its size.
        bytes: u64,
        /// The adapter's `max_storage_buffer_binding_size`.
        limit: u64,
    },

    #[error("{path}: {detail}")]
    /// A file or folder could not be read, written or understood.
    File {
        /// The path as the user gave it.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },

    #[error("weights '{path}': {detail}")]
    /// A weight file is not a model this library can load.
    Weights {
        /// The weight file.
        path: PathBuf,
        /// What is wrong with it.
        detail: String,
    },

    #[error("tensor '{name}': {detail}")]
    /// A tensor of a weight file is missing, misshaped, of the wrong type or not finite.
    Tensor {
        /// Its official state_dict name.
        name: String,
        /// What was expected.
        detail: String,
    },

    /// An application texture the planner cannot read as the camera it stands for.
    #[error("texture '{name}': {detail}")]
    Texture {
        /// The camera it stands for (`CAM_F0`, ...).
        name: String,
        /// What is wrong and what was expected.
        detail: String,
    },

    /// A frame, option or call the planner cannot take, with the reason.
    #[error("invalid input: {0}")]
    Input(String),

    /// Reading or writing a stream that has no path (standard output, a pipe) failed: the
    /// system's error, not the input's fault.
    #[error("cannot {doing}: {source}")]
    Io {
        /// What was being done, e.g. "write the output".
        doing: String,
        /// The system's error.
        source: std::io::Error,
    },
}

/// The library's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn shape(what: impl Into<String>, detail: impl Into<String>) -> Self {
        Error::Shape {
            what: what.into(),
            detail: detail.into(),
        }
    }
}
