//! A convolution's backward pass beside its forward: the weight repacked from a parameter page
//! (PyTorch's order) into the kernels' layout, the input gradient, and the weight gradient
//! written back in PyTorch's order at its place in a gradient page.

mod data_grad;
mod repack;
mod weight_grad;

pub use data_grad::ConvDataGrad;
pub(crate) use data_grad::{COL2IM, DATA_GRAD};
pub use repack::ConvRepack;
pub(crate) use repack::REPACK;
pub use weight_grad::{ConvWeightGrad, ConvWeightGradScratch};
pub(crate) use weight_grad::{IM2COL, WEIGHT_GRAD, WEIGHT_SCATTER};

use super::Conv2d;
use crate::error::Result;
use crate::kernels::require;

const FLAG_ACCUMULATE: u32 = 1;
const WG: usize = 64;

/// The checks the forward makes of a geometry, for its backward passes.
pub(super) fn check_geometry(what: &str, c: &Conv2d) -> Result<()> {
    require(
        c.batch > 0 && c.out_c > 0 && c.in_c > 0 && c.in_c.is_multiple_of(4),
        what,
        || {
            format!(
                "batch {}, {} output channels, {} input channels (a positive multiple of 4)",
                c.batch, c.out_c, c.in_c
            )
        },
    )?;
    require(
        c.kernel > 0
            && c.stride > 0
            && c.input.height + 2 * c.pad >= c.kernel
            && c.input.width + 2 * c.pad >= c.kernel,
        what,
        || {
            format!(
                "kernel {} does not fit input {} with pad {}",
                c.kernel, c.input, c.pad
            )
        },
    )
}
