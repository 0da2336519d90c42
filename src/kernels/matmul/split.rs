//! Products whose A is split along K into three tensors that are never concatenated (VoVNet's
//! OSA projection over its block input and its convs' outputs): one K loop per part inside one
//! dispatch, instead of one product per part that reads and rewrites C.

use super::{BLayout, Matmul, MatmulIo};
use crate::error::Result;
use crate::gpu::GpuTensor;
use crate::kernels::{require, require_len, to_u32};

/// Where a split A's second and third parts start along K, and their row strides (in vec4).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub(super) struct SplitWords {
    pub k1_start: u32,
    pub k2_start: u32,
    pub a1_stride: u32,
    pub a2_stride: u32,
}

impl Matmul {
    /// A's columns `[0, starts[0])` come from `MatmulIo::a`, `[starts[0], starts[1])` and
    /// `[starts[1], k)` from the two tensors of [`MatmulIo::rest_of_a`], each packed rows of
    /// its own width (the first's row stride becomes its width; [`Matmul::a_view`] after this
    /// sets another). Every part is a non-empty multiple of 4 wide; the product is one problem
    /// with a row-major B, without row partials.
    pub fn split_a(mut self, starts: [usize; 2]) -> Self {
        self.a_split = Some(starts);
        self.a_stride = starts[0];
        self
    }

    /// Columns of A read from `MatmulIo::a`: all of K, or the first part of a split A.
    pub(super) fn first_part_k(&self) -> usize {
        self.a_split.map_or(self.k, |[first_end, _]| first_end)
    }

    /// Checks a split A against `io` and returns its uniform words (all zero when A is whole).
    pub(super) fn split_words(&self, io: &MatmulIo<'_>) -> Result<SplitWords> {
        let what = "matmul";
        let (starts, rest) = match (self.a_split, io.a_rest) {
            (None, None) => return Ok(SplitWords::default()),
            (Some(starts), Some(rest)) => (starts, rest),
            _ => {
                return Err(crate::error::Error::shape(
                    what,
                    "a split A needs both Matmul::split_a and MatmulIo::rest_of_a",
                ))
            }
        };
        let [s1, s2] = starts;
        require(
            0 < s1 && s1 < s2 && s2 < self.k && [s1, s2, self.k].iter().all(|v| v % 4 == 0),
            what,
            || {
                format!(
                    "split A at {s1} and {s2} of K={}: each part must be a non-empty multiple of 4",
                    self.k
                )
            },
        )?;
        require(
            self.vectorised()
                && self.b_layout == BLayout::RowMajor
                && self.batch == 1
                && io.row_partials.is_none()
                && !io.c.is_texture_only(),
            what,
            || {
                "a split A needs vec4-aligned A and K, a row-major B, one problem, no row partials and C in a buffer".into()
            },
        )?;
        let widths = [s2 - s1, self.k - s2];
        for (part, width) in rest.iter().zip(widths) {
            require_len("matmul A part", part, self.m * width)?;
        }
        Ok(SplitWords {
            k1_start: to_u32(what, s1)?,
            k2_start: to_u32(what, s2)?,
            a1_stride: to_u32(what, widths[0] / 4)?,
            a2_stride: to_u32(what, widths[1] / 4)?,
        })
    }
}

impl<'a> MatmulIo<'a> {
    /// The second and third parts of a split A (see [`Matmul::split_a`]).
    pub fn rest_of_a(mut self, parts: [&'a GpuTensor; 2]) -> Self {
        self.a_rest = Some(parts);
        self
    }
}
