//! A convolution with its BatchNorm folded in at load, and the lowering it runs as: Winograd
//! for 3x3 / stride-1, space-to-depth for the RGB stem, otherwise direct.

use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::conv2d::{fold_batch_norm, to_channels_last, Conv2d, ConvIo};
use crate::kernels::space_to_depth::{BlockConv, SpaceToDepth, SpaceToDepthIo};
use crate::kernels::winograd::{
    transform_weights, Winograd3x3, WinogradIo, WinogradScratch, WinogradTile,
};
use crate::model::weights::Loader;
use crate::Size;

pub(super) const BN_EPS: f32 = 1e-5;

/// How a conv runs.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum Lowering {
    Direct,
    /// Winograd, for 3x3 / stride-1 convs.
    Winograd(WinogradTile),
    /// Space-to-depth, then a stride-1 conv over 2x2 pixel blocks (the RGB stem).
    Blocks(BlockConv),
}

/// A conv + BatchNorm pair, folded: channels-last weight and bias (in the geometry the lowering
/// runs: for `Blocks`, the block conv's), or the Winograd-transformed weight.
pub struct ConvBn {
    weight: GpuTensor,
    bias: GpuTensor,
    lowering: Lowering,
    pub in_c: usize,
    pub out_c: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
}

/// A conv step of one backbone run: the conv on an `input`-sized image, its tensors.
pub(super) struct ConvStep<'a> {
    pub batch: usize,
    pub input: Size,
    pub relu: bool,
    pub io: ConvIo<'a>,
}

/// Which lowerings a conv may take.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub(super) enum ConvLowering {
    /// Winograd F(4x4) where it applies (4x fewer multiply-adds, and several times the
    /// rounding error of a direct convolution).
    Fastest,
    /// Winograd F(2x2) where it applies (2.25x fewer multiply-adds): PyTorch's own float32
    /// accuracy through a long chain of convs.
    Accurate,
}

/// A conv's weight `[out_c, in_c, k, k]` and bias on the CPU, BatchNorm folded in.
pub(super) struct FoldedConv {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub out_c: usize,
    pub in_c: usize,
    pub kernel: usize,
}

impl FoldedConv {
    /// `conv.weight` over `in_c` channels with `bn` folded in (its output channels are the
    /// BatchNorm's width); shapes and variances checked, errors naming the tensor.
    pub fn load(l: &Loader<'_>, (conv, bn): (&str, &str), in_c: usize) -> Result<Self> {
        let bn_weight = format!("{bn}.weight");
        let out_c = match l.file.shape(&bn_weight)?[..] {
            [c] => c,
            ref s => {
                return Err(Error::Tensor {
                    name: bn_weight,
                    detail: format!("shape {s:?}, expected [channels]"),
                })
            }
        };
        let name = format!("{conv}.weight");
        let shape = l.file.shape(&name)?;
        let k = shape.get(2).copied().unwrap_or(0);
        if shape.len() != 4 || shape[..2] != [out_c, in_c] || shape[3] != k || k == 0 {
            return Err(Error::Tensor {
                name,
                detail: format!(
                    "shape {shape:?}, expected [{out_c}, {in_c}, k, k] ({in_c} input channels, {out_c} as {bn_weight} has)"
                ),
            });
        }
        let w = l.take(&name, &shape)?;
        let bn_param = |p: &str| l.take(&format!("{bn}.{p}"), &[out_c]);
        let var = bn_param("running_var")?;
        if let Some((i, v)) = var.iter().enumerate().find(|(_, v)| **v <= 0.0) {
            return Err(Error::Tensor {
                name: format!("{bn}.running_var"),
                detail: format!("element {i} is {v}; a BatchNorm variance must be positive"),
            });
        }
        let (weight, bias) = fold_batch_norm(
            &w,
            out_c,
            &bn_param("weight")?,
            &bn_param("bias")?,
            &bn_param("running_mean")?,
            &var,
            BN_EPS,
        );
        Ok(Self {
            weight,
            bias,
            out_c,
            in_c,
            kernel: k,
        })
    }

    /// The same conv over the input channels in `order` (new channel `i` is old `order[i]`):
    /// a channel swap of the input folded into the weight.
    pub fn reorder_inputs(mut self, order: &[usize]) -> Self {
        let (k2, in_c) = (self.kernel * self.kernel, self.in_c);
        let old = self.weight.clone();
        for co in 0..self.out_c {
            for (ci, &from) in order.iter().enumerate() {
                let (dst, src) = ((co * in_c + ci) * k2, (co * in_c + from) * k2);
                self.weight[dst..dst + k2].copy_from_slice(&old[src..src + k2]);
            }
        }
        self
    }
}

impl ConvBn {
    /// A conv over `in_c` channels of an `input`-sized image (its output channels are its
    /// BatchNorm's width); a 3x3 / stride-1 conv whose transformed image fits one storage
    /// binding runs as Winograd.
    pub(super) fn load(
        l: &Loader<'_>,
        (conv, bn): (&str, &str),
        (in_c, stride, pad): (usize, usize, usize),
        input: Size,
    ) -> Result<Self> {
        let folded = FoldedConv::load(l, (conv, bn), in_c)?;
        Self::from_folded(
            l,
            conv,
            folded,
            (stride, pad),
            (input, ConvLowering::Fastest),
        )
    }

    /// Uploads `folded` in the lowering it runs as on an `input`-sized image.
    pub(super) fn from_folded(
        l: &Loader<'_>,
        label: &str,
        folded: FoldedConv,
        (stride, pad): (usize, usize),
        (input, allowed): (Size, ConvLowering),
    ) -> Result<Self> {
        let FoldedConv {
            weight: folded,
            bias,
            out_c,
            in_c,
            kernel: k,
        } = folded;
        let tile = match allowed {
            ConvLowering::Fastest => WinogradTile::F4x4,
            ConvLowering::Accurate => WinogradTile::F2x2,
        };
        let winograd = k == 3
            && stride == 1
            && in_c.is_multiple_of(4)
            && out_c.is_multiple_of(4)
            && Winograd3x3 {
                tile,
                batch: 1,
                size: input,
                in_c,
                out_c,
                relu: false,
                max_images_per_pass: None,
            }
            .images_per_pass(l.engine)
                > 0;
        let lowering = if winograd {
            Lowering::Winograd(tile)
        } else if BlockConv::applies(in_c, k, stride, pad) {
            Lowering::Blocks(BlockConv {
                channels: in_c,
                kernel: k,
                pad,
            })
        } else {
            Lowering::Direct
        };
        let (w_gpu, in_c4, kernel, stride, pad) = match lowering {
            Lowering::Winograd(tile) => {
                (transform_weights(tile, &folded, out_c, in_c), in_c, k, 1, 1)
            }
            Lowering::Blocks(bc) => {
                let (w, c4) = to_channels_last(
                    &bc.weights(&folded, out_c),
                    out_c,
                    bc.block_channels(),
                    bc.block_kernel(),
                );
                (w, c4, bc.block_kernel(), 1, bc.block_pad())
            }
            Lowering::Direct => {
                let (w, c4) = to_channels_last(&folded, out_c, in_c, k);
                (w, c4, k, stride, pad)
            }
        };
        Ok(Self {
            weight: l.weights(label, &w_gpu, &[w_gpu.len()])?,
            bias: l.f32(label, &bias, &[out_c])?,
            lowering,
            in_c: in_c4,
            out_c,
            kernel,
            stride,
            pad,
        })
    }

    /// The convolution that runs on an `input`-sized image (for `Blocks`, the block conv on the
    /// block grid; its output is the original conv's).
    pub(super) fn geometry(&self, batch: usize, input: Size, relu: bool) -> Conv2d {
        let input = match self.lowering {
            Lowering::Blocks(bc) => bc.blocks(input),
            _ => input,
        };
        Conv2d {
            batch,
            input,
            in_c: self.in_c,
            out_c: self.out_c,
            kernel: self.kernel,
            stride: self.stride,
            pad: self.pad,
            relu,
            tiles: None,
            staging: Default::default(),
        }
    }

    pub(super) fn out_size(&self, input: Size) -> Size {
        self.geometry(1, input, false).out_size()
    }

    /// Elements of the block image the `Blocks` lowering writes for a batch of `input` images.
    pub(super) fn block_image_len(&self, batch: usize, input: Size) -> usize {
        match self.lowering {
            Lowering::Blocks(bc) => batch * bc.blocks(input).pixels() * bc.block_channels(),
            _ => 0,
        }
    }

    pub(super) fn winograd(&self, batch: usize, size: Size, relu: bool) -> Option<Winograd3x3> {
        let Lowering::Winograd(tile) = self.lowering else {
            return None;
        };
        Some(Winograd3x3 {
            tile,
            batch,
            size,
            in_c: self.in_c,
            out_c: self.out_c,
            relu,
            max_images_per_pass: None,
        })
    }

    /// The tensors of this conv: reading `input`, adding `residual`, writing `output`.
    pub(super) fn io<'a>(
        &'a self,
        input: &'a GpuTensor,
        residual: Option<&'a GpuTensor>,
        output: &'a GpuTensor,
    ) -> ConvIo<'a> {
        ConvIo {
            input,
            weight: &self.weight,
            bias: &self.bias,
            residual,
            output,
        }
    }

    /// The dispatches of this conv.
    pub(super) fn build(
        &self,
        engine: &Engine,
        step: ConvStep<'_>,
        scratch: &ConvScratch,
    ) -> Result<Vec<Dispatch>> {
        let ConvStep {
            batch,
            input,
            relu,
            io,
        } = step;
        // Ring buffers are sized for the largest activation: views of this conv's extents
        // keep the mirror refreshes of its reads to what it reads.
        let out = self.out_size(input);
        let (x, residual, y);
        let io = if matches!(self.lowering, Lowering::Blocks(_)) {
            io
        } else {
            x = io
                .input
                .leading(&[batch, input.height, input.width, self.in_c])?;
            let out_shape = [batch, out.height, out.width, self.out_c];
            residual = io.residual.map(|r| r.leading(&out_shape)).transpose()?;
            y = io.output.leading(&out_shape)?;
            ConvIo {
                input: &x,
                residual: residual.as_ref(),
                output: &y,
                ..io
            }
        };
        if let Some(wg) = self.winograd(batch, input, relu) {
            return wg.build(
                engine,
                WinogradIo {
                    conv: io,
                    scratch: &scratch.winograd,
                },
            );
        }
        let mut work = Vec::new();
        let io = match self.lowering {
            Lowering::Blocks(block) => {
                let s2d = SpaceToDepth {
                    block,
                    batch,
                    input,
                };
                work.push(s2d.build(
                    engine,
                    SpaceToDepthIo {
                        input: io.input,
                        output: &scratch.blocks,
                    },
                )?);
                ConvIo {
                    input: &scratch.blocks,
                    ..io
                }
            }
            _ => io,
        };
        work.push(self.geometry(batch, input, relu).build(engine, io)?);
        Ok(work)
    }
}

/// Scratch of the lowered convs: the Winograd transforms and the stem's block image.
pub(super) struct ConvScratch {
    pub winograd: WinogradScratch,
    pub blocks: GpuTensor,
}

impl ConvBn {
    /// The dispatches of this conv on a batch of `input`-sized images, with its scratch (if its
    /// lowering needs any) drawn from `arena`; returns them and the output tensor
    /// `[batch, oh, ow, out_c]`, also from `arena`.
    pub(super) fn run(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        (batch, input): (usize, Size),
        (x, residual): (&GpuTensor, Option<&GpuTensor>),
        (label, relu): (&str, bool),
    ) -> Result<(Vec<Dispatch>, GpuTensor)> {
        let out = self.out_size(input);
        let output = arena.tensor(label, &[batch, out.height, out.width, self.out_c]);
        let (v, m) = self
            .winograd(batch, input, relu)
            .map_or((1, 1), |wg| wg.scratch_len(engine));
        let scratch = ConvScratch {
            winograd: WinogradScratch {
                v: arena.tensor("winograd transformed input", &[v]),
                m: arena.tensor("winograd products", &[m]),
            },
            blocks: arena.tensor(
                "stem block image",
                &[self.block_image_len(batch, input).max(1)],
            ),
        };
        let step = ConvStep {
            batch,
            input,
            relu,
            io: self.io(x, residual, &output),
        };
        let work = self.build(engine, step, &scratch)?;
        Ok((work, output))
    }
}
