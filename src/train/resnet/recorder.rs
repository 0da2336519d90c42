//! Recording one view through the backbone: each unit's forward with what its backward keeps
//! (the tapes), and the backward of a unit and of a basic block.

use super::unit::{Block, ConvBnUnit};
use crate::error::Result;
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::batch_norm::{
    BatchNormBackwardIo, BatchNormForwardIo, BatchNormGrads, BatchNormTrain,
};
use crate::kernels::conv2d::{Conv2d, ConvDataGrad, ConvIo, ConvWeightGrad, ConvWeightGradScratch};
use crate::kernels::matmul::ReluBackward;
use crate::train::blocks::{page, Pages};
use crate::Size;

/// What a convolution unit's forward saved for its backward.
pub(super) struct UnitTape<'u> {
    pub(super) unit: &'u ConvBnUnit,
    pub(super) input: GpuTensor,
    pub(super) conv: Conv2d,
    pub(super) conv_out: GpuTensor,
    pub(super) stats: GpuTensor,
    pub(super) bn: BatchNormTrain,
}

/// What a basic block's forward saved: conv1's output after the ReLU, its output, and each
/// unit's tape.
pub(super) struct BlockTape<'u> {
    pub(super) block: &'u Block,
    pub(super) hidden: GpuTensor,
    pub(super) output: GpuTensor,
    pub(super) conv1: UnitTape<'u>,
    pub(super) conv2: UnitTape<'u>,
    pub(super) downsample: Option<UnitTape<'u>>,
}

/// Records one view: the engine, the pages, the arena and the dispatches so far.
pub(super) struct Recorder<'a> {
    pub(super) engine: &'a Engine,
    pub(super) arena: &'a mut Arena,
    pub(super) pages: Pages<'a>,
    pub(super) zero_bias: &'a GpuTensor,
    pub(super) batch: usize,
    /// Evaluation mode (the EMA teacher): BatchNorm by its running statistics, left unmoved.
    pub(super) evaluation: bool,
    pub(super) forward: Vec<Dispatch>,
    pub(super) backward: Vec<Dispatch>,
}

impl<'a> Recorder<'a> {
    /// Convolution, BatchNorm in training mode, the residual and the ReLU: the unit's output
    /// and size, and its tape.
    pub(super) fn unit<'u>(
        &mut self,
        u: &'u ConvBnUnit,
        x: &GpuTensor,
        size: Size,
        residual: Option<&GpuTensor>,
        relu: bool,
    ) -> Result<(GpuTensor, Size, UnitTape<'u>)> {
        let conv = u.conv(self.batch, size);
        let shape = conv.output_shape();
        let out = conv.out_size();
        let conv_out = self.arena.tensor("resnet conv out", &shape);
        self.forward.push(conv.build(
            self.engine,
            ConvIo {
                input: x,
                weight: &u.packed,
                bias: self.zero_bias,
                residual: None,
                output: &conv_out,
            },
        )?);
        let bn = u.batch_norm(self.batch * out.pixels())?;
        let stats = self.arena.tensor("resnet bn stats", &[bn.stats_len()]);
        let partials = self
            .arena
            .tensor("resnet bn partials", &[bn.partials_len()]);
        let y = self.arena.tensor("resnet bn out", &shape);
        let io = BatchNormForwardIo {
            x: &conv_out,
            residual,
            params: page(self.pages.params, u.gamma.page)?,
            running: page(self.pages.params, u.mean.page)?,
            stats: &stats,
            partials: &partials,
            y: &y,
        };
        self.forward.extend(if self.evaluation {
            bn.build_evaluation(self.engine, io, relu)?
        } else if relu {
            bn.build_forward_relu(self.engine, io)?
        } else {
            bn.build_forward(self.engine, io)?
        });
        let tape = UnitTape {
            unit: u,
            input: x.clone(),
            conv,
            conv_out,
            stats,
            bn,
        };
        Ok((y, out, tape))
    }

    /// The gradient of a unit's convolution output from that of its BatchNorm's output
    /// (`d_y`), adding the unit's parameter gradients.
    pub(super) fn unit_backward(&mut self, t: &UnitTape<'_>, d_y: &GpuTensor) -> Result<GpuTensor> {
        let u = t.unit;
        let d_conv = self.arena.tensor("resnet d conv out", t.conv_out.shape());
        let partials = self
            .arena
            .tensor("resnet bn partials", &[t.bn.partials_len()]);
        let grads = BatchNormGrads {
            gamma_offset: u.gamma.offset,
            beta_offset: u.beta.offset,
            accumulate: true,
        };
        self.backward.extend(t.bn.build_backward(
            self.engine,
            grads,
            BatchNormBackwardIo {
                x: &t.conv_out,
                dy: d_y,
                params: page(self.pages.params, u.gamma.page)?,
                stats: &t.stats,
                partials: &partials,
                grads: page(self.pages.grads, u.gamma.page)?,
                dx: &d_conv,
            },
        )?);
        let weight_grad = ConvWeightGrad {
            conv: t.conv,
            in_c: u.in_c,
            offset: u.weight.offset,
            accumulate: true,
        };
        let grads = page(self.pages.grads, u.weight.page)?;
        // Large gradients run as the forward's GEMM over im2col chunks; the direct kernel
        // keeps the small ones.
        let work = if weight_grad.gemm_suits() {
            let (cols, transposed, product) = weight_grad.scratch_floats();
            let cols = self.arena.tensor("resnet weight grad im2col", &[cols]);
            let transposed = self
                .arena
                .tensor("resnet weight grad dy columns", &[transposed]);
            let product = self.arena.tensor("resnet weight grad product", &[product]);
            let scratch = ConvWeightGradScratch {
                cols: &cols,
                transposed: &transposed,
                product: &product,
            };
            weight_grad.build_as_gemm(self.engine, scratch, &d_conv, &t.input, grads)?
        } else {
            weight_grad.build(self.engine, &d_conv, &t.input, grads)?
        };
        self.backward.extend(work);
        Ok(d_conv)
    }

    /// The gradient of a unit's input from that of its convolution's output, plus `onto` when
    /// given (the shortcut's share): the tensor holding it.
    pub(super) fn data_grad(
        &mut self,
        t: &UnitTape<'_>,
        d_conv: &GpuTensor,
        onto: Option<&GpuTensor>,
    ) -> Result<GpuTensor> {
        let c = t.conv;
        let direct = ConvDataGrad {
            conv: c,
            accumulate: onto.is_some(),
        };
        match &t.unit.flipped {
            // Stride 1: the forward convolution of the flipped weight, padded k - 1 - pad, on
            // the fast kernels; the shortcut's share comes in as its residual.
            Some(flipped) if c.stride == 1 => {
                let d_in = self.arena.tensor("resnet d conv in", t.input.shape());
                let transposed = Conv2d {
                    input: c.out_size(),
                    in_c: c.out_c,
                    out_c: c.in_c,
                    pad: c.kernel - 1 - c.pad,
                    ..c
                };
                self.backward.push(transposed.build(
                    self.engine,
                    ConvIo {
                        input: d_conv,
                        weight: flipped,
                        bias: self.zero_bias,
                        residual: onto,
                        output: &d_in,
                    },
                )?);
                Ok(d_in)
            }
            // Strided, large enough: dY times each tap of the flipped weight on the forward's
            // GEMM, then each input pixel gathering its taps.
            Some(flipped) if direct.gemm_suits() => {
                let d_in = self.strided_grad_into(onto, t.input.shape());
                let cols = self
                    .arena
                    .tensor("resnet d conv columns", &[direct.scratch_floats()]);
                let work = direct.build_as_gemm(self.engine, &cols, d_conv, flipped, &d_in)?;
                self.backward.extend(work);
                Ok(d_in)
            }
            _ => {
                let d_in = self.strided_grad_into(onto, t.input.shape());
                self.backward
                    .push(direct.build(self.engine, d_conv, &t.unit.packed, &d_in)?);
                Ok(d_in)
            }
        }
    }

    /// Where a strided input gradient goes: onto the shortcut's share when there is one (the
    /// gradient adds to it), else a tensor of its own.
    fn strided_grad_into(&mut self, onto: Option<&GpuTensor>, shape: &[usize]) -> GpuTensor {
        match onto {
            Some(t) => t.clone(),
            None => self.arena.tensor("resnet d conv in", shape),
        }
    }

    /// ReLU's backward through its saved output `y`, in place on `g`.
    pub(super) fn relu_backward(&mut self, y: &GpuTensor, g: &GpuTensor) -> Result<()> {
        self.backward
            .push(ReluBackward { len: y.len() }.build(self.engine, y, g)?);
        Ok(())
    }

    /// A block's backward: `g`, the gradient of its output (overwritten), gives that of its
    /// input.
    pub(super) fn block_backward(&mut self, t: &BlockTape<'_>, g: GpuTensor) -> Result<GpuTensor> {
        self.relu_backward(&t.output, &g)?;
        let d_c2 = self.unit_backward(&t.conv2, &g)?;
        let d_hidden = self.data_grad(&t.conv2, &d_c2, None)?;
        self.relu_backward(&t.hidden, &d_hidden)?;
        let d_c1 = self.unit_backward(&t.conv1, &d_hidden)?;
        let shortcut = match &t.downsample {
            Some(td) => {
                let d_cd = self.unit_backward(td, &g)?;
                self.data_grad(td, &d_cd, None)?
            }
            // The identity shortcut passes the output's gradient to the input unchanged; the
            // main path adds to it.
            None => g,
        };
        debug_assert!(t.block.downsample.is_some() == t.downsample.is_some());
        let d_in = self.data_grad(&t.conv1, &d_c1, Some(&shortcut))?;
        Ok(d_in)
    }
}
