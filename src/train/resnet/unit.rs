//! A convolution and its BatchNorm in training mode: where their tensors sit in the pages, the
//! weight repacked for the kernels (and flipped for the input gradient), and a basic
//! block of them.

use crate::error::{Error, Result};
use crate::gpu::{Engine, GpuTensor};
use crate::kernels::batch_norm::BatchNormTrain;
use crate::kernels::conv2d::{Conv2d, ConvRepack};
use crate::kernels::matmul::Staging;
use crate::train::blocks::Place;
use crate::train::layout::ParamLayout;
use crate::Size;

/// A convolution and the BatchNorm after it.
pub(super) struct ConvBnUnit {
    /// The weight's input channels (3 for the stem, whose input stores 4).
    pub(super) in_c: usize,
    pub(super) out_c: usize,
    pub(super) kernel: usize,
    pub(super) stride: usize,
    pub(super) pad: usize,
    pub(super) weight: Place,
    /// gamma; beta follows on the same page.
    pub(super) gamma: Place,
    pub(super) beta: Place,
    pub(super) mean: Place,
    pub(super) var: Place,
    /// The weight in the convolution kernels' layout, refreshed by [`ResNetTrain::repack`].
    pub(super) packed: GpuTensor,
    /// The flipped weight of the input gradient (all but the stem, whose input is the image):
    /// at stride 1 its forward convolution is the gradient (the fast kernels); a strided one
    /// multiplies dY by each of its taps on the forward's GEMM where that pays
    /// (`ConvDataGrad::gemm_suits`), else the general input-gradient kernel runs.
    pub(super) flipped: Option<GpuTensor>,
}

impl ConvBnUnit {
    pub(super) fn new(
        engine: &Engine,
        layout: &ParamLayout,
        (conv, bn): (&str, &str),
        (out_c, in_c, kernel): (usize, usize, usize),
        (stride, pad): (usize, usize),
    ) -> Result<Self> {
        let place = |n: &str, shape: &[usize]| Place::of(layout, n, shape);
        let repack = ConvRepack {
            out_c,
            in_c,
            kernel,
            offset: 0,
            flip: false,
        };
        Ok(Self {
            in_c,
            out_c,
            kernel,
            stride,
            pad,
            weight: place(&format!("{conv}.weight"), &[out_c, in_c, kernel, kernel])?,
            gamma: place(&format!("{bn}.weight"), &[out_c])?,
            beta: place(&format!("{bn}.bias"), &[out_c])?,
            mean: place(&format!("{bn}.running_mean"), &[out_c])?,
            var: place(&format!("{bn}.running_var"), &[out_c])?,
            packed: engine.tensor(&format!("{conv} packed"), &[repack.len()])?,
            flipped: in_c
                .is_multiple_of(4)
                .then(|| engine.tensor(&format!("{conv} flipped"), &[repack.len()]))
                .transpose()?,
        })
    }

    pub(super) fn conv(&self, batch: usize, input: Size) -> Conv2d {
        Conv2d {
            batch,
            input,
            in_c: self.in_c.next_multiple_of(4),
            out_c: self.out_c,
            kernel: self.kernel,
            stride: self.stride,
            pad: self.pad,
            relu: false,
            tiles: None,
            staging: Staging::Auto,
        }
    }

    pub(super) fn batch_norm(&self, rows: usize) -> Result<BatchNormTrain> {
        if self.gamma.page != self.beta.page || self.mean.page != self.var.page {
            return Err(Error::shape(
                "resnet training",
                "a BatchNorm's weight and bias (or its statistics) sit on different pages",
            ));
        }
        Ok(BatchNormTrain {
            gamma_offset: self.gamma.offset,
            beta_offset: self.beta.offset,
            mean_offset: self.mean.offset,
            var_offset: self.var.offset,
            ..BatchNormTrain::new(rows, self.out_c)
        })
    }
}

pub(super) struct Block {
    pub(super) conv1: ConvBnUnit,
    pub(super) conv2: ConvBnUnit,
    pub(super) downsample: Option<ConvBnUnit>,
}
