//! DriveSuprim: weights, configuration and the graph, built once at load from the kernels.

pub mod backbone;
pub mod config;
pub mod frame;
pub mod graph;
pub mod heads;
pub mod layers;
pub mod planner;
pub mod weights;

pub use config::{ModelConfig, Overrides};
pub use frame::{Candidate, EgoStatus, Frame, FrameImages, Plan, RgbImage};
pub use planner::{Intermediate, Planner, PlannerOptions};
