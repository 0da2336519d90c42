//! DriveSuprim: configuration, strict weight loading, the graph's weights on the GPU, and the
//! planner built once at load from the kernels.

pub mod backbone;
pub mod config;
pub(crate) mod frame;
pub(crate) mod graph;
pub(crate) mod heads;
pub(crate) mod layers;
pub(crate) mod plan;
pub mod weights;

pub use config::{ModelConfig, Overrides, ScoreWeights};
pub use frame::{Candidate, EgoStatus, Frame, FrameImages, Plan, RgbImage, StatusCheck};
pub use heads::Head;
pub use plan::{
    Intermediate, PendingPlans, PlanLayout, Planner, PlannerOptions, RecordedPlans, TextureFrame,
    IN_FLIGHT,
};
