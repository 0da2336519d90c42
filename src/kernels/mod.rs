//! One thin wrapper per shader: its uniform layout, its checks and its grid. Wrappers build a
//! [`Dispatch`](crate::gpu::Dispatch) once; running it is the caller's business.

pub mod attention;
pub mod conv2d;
pub mod gather;
pub mod layernorm;
pub mod matmul;
pub mod partial_sums;
pub mod pool;
pub mod preprocess;
pub mod scoring;
pub mod space_to_depth;
pub mod topk;
pub mod winograd;

use crate::error::{Error, Result};
use crate::gpu::GpuTensor;

/// Every shader file, for validation without a GPU: `(file name, source)`.
pub const SHADERS: &[(&str, &str)] = &[
    (
        "attention.wgsl",
        include_str!("../../shaders/attention.wgsl"),
    ),
    ("conv2d.wgsl", include_str!("../../shaders/conv2d.wgsl")),
    ("gather.wgsl", include_str!("../../shaders/gather.wgsl")),
    (
        "layernorm.wgsl",
        include_str!("../../shaders/layernorm.wgsl"),
    ),
    ("matmul.wgsl", include_str!("../../shaders/matmul.wgsl")),
    (
        "matmul_tex.wgsl",
        include_str!("../../shaders/matmul_tex.wgsl"),
    ),
    (
        "matmul_scalar.wgsl",
        include_str!("../../shaders/matmul_scalar.wgsl"),
    ),
    (
        "partial_sums.wgsl",
        include_str!("../../shaders/partial_sums.wgsl"),
    ),
    ("pool.wgsl", include_str!("../../shaders/pool.wgsl")),
    (
        "space_to_depth.wgsl",
        include_str!("../../shaders/space_to_depth.wgsl"),
    ),
    (
        "preprocess.wgsl",
        include_str!("../../shaders/preprocess.wgsl"),
    ),
    ("scoring.wgsl", include_str!("../../shaders/scoring.wgsl")),
    ("topk.wgsl", include_str!("../../shaders/topk.wgsl")),
    (
        "winograd_in.wgsl",
        include_str!("../../shaders/winograd_in.wgsl"),
    ),
    (
        "winograd_out.wgsl",
        include_str!("../../shaders/winograd_out.wgsl"),
    ),
];

/// Fails unless `t` holds at least `needed` 32-bit elements.
pub(crate) fn require_len(what: &str, t: &GpuTensor, needed: usize) -> Result<()> {
    if t.len() < needed {
        return Err(Error::shape(
            what,
            format!(
                "needs {needed} elements, tensor {:?} has {}",
                t.shape(),
                t.len()
            ),
        ));
    }
    Ok(())
}

pub(crate) fn require(cond: bool, what: &str, detail: impl FnOnce() -> String) -> Result<()> {
    if cond {
        Ok(())
    } else {
        Err(Error::shape(what, detail()))
    }
}

pub(crate) fn to_u32(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(what, format!("{v} does not fit in 32 bits")))
}

pub(crate) fn groups(what: &str, n: usize, per_group: usize) -> Result<u32> {
    to_u32(what, n.div_ceil(per_group))
}
