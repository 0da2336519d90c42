//! Files in and out: frame folders, ego status, plan writers, overlays.

pub mod frames;
pub(crate) mod glyphs;
pub mod jpeg;
pub mod npy;
pub mod output;
pub mod overlay;
pub mod prefetch;
pub mod sink;
