//! ResNet in training mode on the engine's kernels: every convolution unfolded from its
//! BatchNorm, the batch statistics of each view, and the backward pass of the whole backbone
//! into a gradient page. The parameters live in the run's pages in PyTorch's order; each step
//! repacks the convolution weights once into the layout the convolution kernels read.
//!
//! One [`ResNetRun`] is one view's forward and backward, recorded on arena tensors: the
//! activations the backward needs (each convolution's input and output, each BatchNorm's
//! statistics, the block outputs for the ReLU masks) live from the forward to the backward, so
//! views run one after the other share their memory.

mod recorder;
mod unit;

use recorder::{BlockTape, Recorder, UnitTape};
use unit::{Block, ConvBnUnit};

use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::conv2d::ConvRepack;
use crate::kernels::pool::{MaxPoolBackwardIo, Pool, PoolIo, PoolOp};
use crate::train::blocks::{page, Pages};
use crate::train::layout::{ParamGroup, ParamLayout};
use crate::Size;

/// The official names' prefix: the student's image encoder.
pub const PREFIX: &str = "_backbone.image_encoder";

/// A ResNet of basic blocks: the stem's width, each stage's width and block count.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ResNetSpec {
    /// Channels of the 7x7 stem convolution.
    pub stem: usize,
    /// Channels of the four stages.
    pub widths: [usize; 4],
    /// Basic blocks per stage.
    pub blocks: [usize; 4],
}

impl ResNetSpec {
    /// ResNet34, as timm builds it for DriveSuprim.
    pub const R34: Self = Self {
        stem: 64,
        widths: [64, 128, 256, 512],
        blocks: [3, 4, 6, 3],
    };

    /// Every tensor of the backbone with its official name, shape and group, in module order:
    /// convolution weights and BatchNorm affines trained with the backbone, running statistics
    /// as buffers.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, ParamGroup)> {
        let mut out = Vec::new();
        let mut conv_bn = |conv: String, bn: String, out_c: usize, in_c: usize, k: usize| {
            out.push((
                format!("{conv}.weight"),
                vec![out_c, in_c, k, k],
                ParamGroup::Backbone,
            ));
            for p in ["weight", "bias"] {
                out.push((format!("{bn}.{p}"), vec![out_c], ParamGroup::Backbone));
            }
            for b in ["running_mean", "running_var"] {
                out.push((format!("{bn}.{b}"), vec![out_c], ParamGroup::Buffer));
            }
        };
        conv_bn(
            format!("{PREFIX}.conv1"),
            format!("{PREFIX}.bn1"),
            self.stem,
            3,
            7,
        );
        let mut in_c = self.stem;
        for (stage, (&width, &count)) in self.widths.iter().zip(&self.blocks).enumerate() {
            for b in 0..count {
                let p = format!("{PREFIX}.layer{}.{b}", stage + 1);
                let stride = if b == 0 && stage > 0 { 2 } else { 1 };
                conv_bn(format!("{p}.conv1"), format!("{p}.bn1"), width, in_c, 3);
                conv_bn(format!("{p}.conv2"), format!("{p}.bn2"), width, width, 3);
                if stride != 1 || in_c != width {
                    conv_bn(
                        format!("{p}.downsample.0"),
                        format!("{p}.downsample.1"),
                        width,
                        in_c,
                        1,
                    );
                }
                in_c = width;
            }
        }
        out
    }
}

/// The backbone's training-mode structure over a run's layout: which convolutions, where their
/// tensors are, and their repacked weights.
pub struct ResNetTrain {
    stem: ConvBnUnit,
    blocks: Vec<Block>,
    /// A zero bias for the convolutions (their BatchNorm has the shift).
    zero_bias: GpuTensor,
    /// Channels of the last stage.
    pub out_channels: usize,
}

/// One view's forward and backward through the backbone.
pub struct ResNetRun {
    /// The forward: repacked weights must be current (see [`ResNetTrain::repack`]).
    pub forward: Vec<Dispatch>,
    /// `[batch, h, w, out_channels]`, the last stage's output.
    pub output: GpuTensor,
    /// The gradient of `output`, which the caller writes before the backward (it is also
    /// overwritten by it).
    pub d_output: GpuTensor,
    /// The backward: adds every parameter's gradient to the gradient pages.
    pub backward: Vec<Dispatch>,
}

impl ResNetTrain {
    /// The backbone of `spec` over `layout` (which must hold [`ResNetSpec::tensors`]).
    pub fn new(engine: &Engine, spec: &ResNetSpec, layout: &ParamLayout) -> Result<Self> {
        let stem = ConvBnUnit::new(
            engine,
            layout,
            (&format!("{PREFIX}.conv1"), &format!("{PREFIX}.bn1")),
            (spec.stem, 3, 7),
            (2, 3),
        )?;
        let mut blocks = Vec::new();
        let mut in_c = spec.stem;
        for (stage, (&width, &count)) in spec.widths.iter().zip(&spec.blocks).enumerate() {
            if !width.is_multiple_of(4) || width == 0 {
                return Err(Error::shape(
                    "resnet training",
                    format!("stage width {width} must be a positive multiple of 4"),
                ));
            }
            for b in 0..count {
                let p = format!("{PREFIX}.layer{}.{b}", stage + 1);
                let stride = if b == 0 && stage > 0 { 2 } else { 1 };
                let unit = |conv: &str, bn: &str, in_c, k, stride, pad| {
                    ConvBnUnit::new(
                        engine,
                        layout,
                        (&format!("{p}.{conv}"), &format!("{p}.{bn}")),
                        (width, in_c, k),
                        (stride, pad),
                    )
                };
                let downsample = if stride != 1 || in_c != width {
                    Some(unit("downsample.0", "downsample.1", in_c, 1, stride, 0)?)
                } else {
                    None
                };
                blocks.push(Block {
                    conv1: unit("conv1", "bn1", in_c, 3, stride, 1)?,
                    conv2: unit("conv2", "bn2", width, 3, 1, 1)?,
                    downsample,
                });
                in_c = width;
            }
        }
        let widest = spec
            .widths
            .iter()
            .copied()
            .max()
            .unwrap_or(0)
            .max(spec.stem);
        Ok(Self {
            stem,
            blocks,
            zero_bias: engine.tensor("resnet zero bias", &[widest])?,
            out_channels: in_c,
        })
    }

    fn units(&self) -> impl Iterator<Item = &ConvBnUnit> {
        std::iter::once(&self.stem).chain(
            self.blocks
                .iter()
                .flat_map(|b| [Some(&b.conv1), Some(&b.conv2), b.downsample.as_ref()])
                .flatten(),
        )
    }

    /// The dispatches copying every convolution weight from the parameter pages into the
    /// kernels' layout (and for stride-1 ones its flip, the input gradient's weight): run once
    /// per step, after the optimiser.
    pub fn repack(&self, engine: &Engine, params: &[GpuTensor]) -> Result<Vec<Dispatch>> {
        let mut work = Vec::new();
        for u in self.units() {
            let repack = |flip| ConvRepack {
                out_c: u.out_c,
                in_c: u.in_c,
                kernel: u.kernel,
                offset: u.weight.offset,
                flip,
            };
            let weights = page(params, u.weight.page)?;
            work.push(repack(false).build(engine, weights, &u.packed)?);
            if let Some(flipped) = &u.flipped {
                work.push(repack(true).build(engine, weights, flipped)?);
            }
        }
        Ok(work)
    }

    /// Size of the last stage's output for `input`-sized images.
    pub fn output_size(&self, input: Size) -> Size {
        let mut size = PoolOp::STEM.out_size(self.stem.conv(1, input).out_size());
        for b in &self.blocks {
            size = b.conv1.conv(1, size).out_size();
        }
        size
    }

    /// Records the forward of `image` in evaluation mode, as the EMA teacher runs it (no
    /// backward, the running statistics unmoved): its dispatches and the last stage's output.
    pub fn record_evaluation(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        params: &[GpuTensor],
        image: &GpuTensor,
        (batch, input): (usize, Size),
    ) -> Result<(Vec<Dispatch>, GpuTensor)> {
        let mut r = Recorder {
            engine,
            arena,
            pages: Pages { params, grads: &[] },
            zero_bias: &self.zero_bias,
            batch,
            evaluation: true,
            forward: Vec::new(),
            backward: Vec::new(),
        };
        let (_, _, _, _, output) = self.forward(&mut r, image, input)?;
        Ok((r.forward, output))
    }

    /// The forward through `r`: the stem's output, its pool, the pool's geometry, every
    /// block's tape and the last stage's output.
    #[allow(clippy::type_complexity)]
    fn forward<'s>(
        &'s self,
        r: &mut Recorder<'_>,
        image: &GpuTensor,
        input: Size,
    ) -> Result<(UnitTape<'s>, GpuTensor, Pool, Vec<BlockTape<'s>>, GpuTensor)> {
        let batch = r.batch;
        let (stem_out, stem_size, stem_tape) = r.unit(&self.stem, image, input, None, true)?;
        let pool = Pool::new(PoolOp::STEM, batch, stem_size, self.stem.out_c);
        let mut size = pool.out_size();
        let pooled = r.arena.tensor(
            "resnet pooled",
            &[batch, size.height, size.width, self.stem.out_c],
        );
        r.forward.push(pool.build(
            r.engine,
            PoolIo {
                input: &stem_out,
                output: &pooled,
            },
        )?);
        let mut blocks = Vec::with_capacity(self.blocks.len());
        let mut x = pooled;
        for b in &self.blocks {
            let (hidden, out_size, conv1) = r.unit(&b.conv1, &x, size, None, true)?;
            let (shortcut, downsample) = match &b.downsample {
                Some(d) => {
                    let (s, _, t) = r.unit(d, &x, size, None, false)?;
                    (s, Some(t))
                }
                None => (x.clone(), None),
            };
            let (output, _, conv2) = r.unit(&b.conv2, &hidden, out_size, Some(&shortcut), true)?;
            blocks.push(BlockTape {
                block: b,
                hidden,
                output: output.clone(),
                conv1,
                conv2,
                downsample,
            });
            x = output;
            size = out_size;
        }
        Ok((stem_tape, stem_out, pool, blocks, x))
    }

    /// Records one view's training-mode forward of `image` (`[batch, h, w, 4]`, the fourth
    /// channel zero) and its backward, on tensors from `arena`. The forward moves the running
    /// statistics (momentum 0.1), as each of PyTorch's training-mode forwards does.
    pub fn record(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        pages: Pages<'_>,
        image: &GpuTensor,
        (batch, input): (usize, Size),
    ) -> Result<ResNetRun> {
        let mut r = Recorder {
            engine,
            arena,
            pages,
            zero_bias: &self.zero_bias,
            batch,
            evaluation: false,
            forward: Vec::new(),
            backward: Vec::new(),
        };
        let (stem_tape, stem_out, pool, blocks, x) = self.forward(&mut r, image, input)?;
        let output = x;
        let d_output = r.arena.tensor("resnet d output", output.shape());
        let mut g = d_output.clone();
        for t in blocks.iter().rev() {
            g = r.block_backward(t, g)?;
        }
        let d_stem = r.arena.tensor("resnet d stem", stem_out.shape());
        r.backward.push(pool.build_max_backward(
            engine,
            MaxPoolBackwardIo {
                input: &stem_out,
                d_out: &g,
                d_in: &d_stem,
            },
        )?);
        r.relu_backward(&stem_out, &d_stem)?;
        r.unit_backward(&stem_tape, &d_stem)?;
        Ok(ResNetRun {
            forward: r.forward,
            output,
            d_output,
            backward: r.backward,
        })
    }
}
