//! Training DriveSuprim on the engine's own kernels. Everything a step updates shares one
//! layout ([`ParamLayout`]): the student's parameters, their gradients, Adam's two moments and
//! the EMA teacher are buffers of the same pages with the same offsets, so zeroing the
//! gradients, the Adam step, the EMA update and (across processes) the gradients' all-reduce
//! are each one pass per page, whatever the backbone.

pub mod blocks;
pub mod checkpoint;
pub mod config;
pub mod curve;
pub mod data;
pub mod decoder;
pub mod feed;
pub mod head;
pub mod init;
mod layout;
mod program;
pub mod resnet;
pub mod schedule;
pub mod step;

pub use blocks::Pages;
pub use layout::{Page, ParamEntry, ParamGroup, ParamLayout, ALIGN};
pub use program::Program;
