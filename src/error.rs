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

    /// A batch larger than the planner or this adapter can take.
    #[error(
        "a batch of {requested} frames does not fit: {reason}; the largest that does is {largest}"
    )]
    BatchTooLarge {
        /// The batch asked for.
        requested: usize,
        /// The largest batch that fits (its memory not counted).
        largest: usize,
        /// Which limit it exceeds.
        reason: String,
    },

    /// More frames (or none) handed to one batch than the planner was built for.
    #[error("{given} frames given; this planner's batch takes 1 to {batch}")]
    FrameCount {
        /// Frames handed over.
        given: usize,
        /// The planner's batch.
        batch: usize,
    },

    /// One frame of several cannot be planned. The message holds the cause's, so the cause
    /// is not also its `source()` (a report walking the chain would print it twice).
    #[error("frame {index}: {cause}")]
    Frame {
        /// Its position among the frames handed over.
        index: usize,
        /// Why.
        cause: Box<Error>,
    },

    /// A frame's batch failed as a whole (the GPU, not the frame): every frame of it gets this,
    /// shown as the cause itself.
    #[error(transparent)]
    Batch(std::sync::Arc<Error>),

    /// An ego status the planner refuses.
    #[error(transparent)]
    Status(#[from] StatusError),

    /// A camera image of the wrong size or byte count.
    #[error("{camera}: {detail}")]
    Image {
        /// The camera (`CAM_F0`, ...) or `image`.
        camera: String,
        /// Its size and what was expected.
        detail: String,
    },

    /// A frame with another number of camera images than its input takes.
    #[error("{given} camera images given; the {input} input takes {expected}")]
    CameraCount {
        /// The input kind (`three cameras`, `panorama`, ...).
        input: String,
        /// Images handed over.
        given: usize,
        /// Images it takes.
        expected: usize,
    },

    /// A panoramic rotation beyond the panorama.
    #[error("rotation {angle_deg} deg moves the window outside the panorama; |angle| must be at most {max_deg:.2} deg")]
    RotationOutOfRange {
        /// The angle asked for.
        angle_deg: f64,
        /// The largest the panorama allows.
        max_deg: f64,
    },

    /// A name (backend, adapter class, size) that is not one of those accepted.
    #[error("'{value}' is not a valid {what}: expected {expected}")]
    UnknownName {
        /// What was being named.
        what: &'static str,
        /// What was given.
        value: String,
        /// What is accepted.
        expected: &'static str,
    },

    /// The adapter lacks a feature the call needs.
    #[error("the adapter has no {0}")]
    MissingFeature(&'static str),

    /// A call the planner or engine cannot take in its state or configuration (the caller's
    /// mistake, not the input's), with the reason.
    #[error("{0}")]
    Usage(String),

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

/// Why an ego status is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatusError {
    /// A value is NaN or infinite.
    #[error("ego status has a non-finite value: {0}")]
    NonFinite(String),
    /// The driving command is not one-hot.
    #[error("driving command {command:?} is not one-hot (one of [left, straight, right, unknown] is 1, the rest 0); --allow-any-command plans it anyway")]
    CommandNotOneHot {
        /// The command given.
        command: [f32; 4],
    },
    /// The speed is beyond the plausible.
    #[error("velocity {velocity:?} is {speed:.1} m/s, beyond {max} m/s; --no-status-check plans it anyway")]
    Speed {
        /// The velocity given.
        velocity: [f32; 2],
        /// Its norm.
        speed: f32,
        /// The largest accepted.
        max: f32,
    },
    /// The acceleration is beyond the plausible.
    #[error("acceleration {acceleration:?} is {norm:.1} m/s², beyond {max} m/s²; --no-status-check plans it anyway")]
    Acceleration {
        /// The acceleration given.
        acceleration: [f32; 2],
        /// Its norm.
        norm: f32,
        /// The largest accepted.
        max: f32,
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
