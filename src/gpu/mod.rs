//! The wgpu runtime: adapter choice, device and pipeline cache, tensors, the memory planner,
//! recorded dispatches and timestamp profiling. Nothing here knows about DriveSuprim.

mod adapter;
pub(crate) mod arena;
pub mod autotune;
mod dispatch;
mod engine;
mod label;
mod map_state;
mod pipeline;
mod pipeline_cache;
mod pool;
mod profile_table;
mod profiler;
mod progress;
pub mod shader;
mod software_vectors;
mod tensor;
mod transfer;
pub(crate) mod tuning;
pub mod uniform;

pub use adapter::{BackendChoice, EngineOptions, WORKGROUP_STORAGE_BYTES};
pub use arena::Liveness;
pub(crate) use arena::{Arena, MemoryPlan, Schedule, Step};
pub use autotune::{AttentionShape, AutotuneMode, GemmShape, TileChoice, TuneShape, TuneTable};
pub use dispatch::{encode, grid_2d, Dispatch, DispatchDesc, MAX_GROUPS_PER_DIM};
pub use engine::Engine;
pub(crate) use label::Label;
pub(crate) use map_state::MapState;
pub use pipeline::DeferGuard;
pub(crate) use pipeline::Pipeline;
pub use pipeline_cache::default_cache_dir;
pub(crate) use pool::BufferPool;
pub use profile_table::{format_table, group_by_stage, StageTime};
pub use profiler::{Profiler, Timing};
pub use progress::{LoadProgress, LoadStep};
pub use software_vectors::{
    choose_software_vectors, widen_by_default, SoftwareVectors, LLVMPIPE_WIDTH_VAR,
};
pub use tensor::{GpuTensor, Precision, TensorId};
pub use tuning::{AdapterClass, Tuning};

/// Locks `m`; a panic while it was held leaves data that is still consistent here.
pub(crate) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}
