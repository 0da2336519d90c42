//! ResNet in training mode on the engine's kernels: every convolution unfolded from its
//! BatchNorm, the batch statistics of each view, and the backward pass of the whole backbone
//! into a gradient page. The parameters live in the run's pages in PyTorch's order; each step
//! repacks the convolution weights once into the layout the convolution kernels read.
//!
//! One [`ResNetRun`] is one view's forward and backward, recorded on arena tensors: the
//! activations the backward needs (each convolution's input and output, each BatchNorm's
//! statistics, the block outputs for the ReLU masks) live from the forward to the backward, so
//! views run one after the other share their memory.

use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::batch_norm::{
    BatchNormBackwardIo, BatchNormForwardIo, BatchNormGrads, BatchNormTrain,
};
use crate::kernels::conv2d::{Conv2d, ConvDataGrad, ConvIo, ConvRepack, ConvWeightGrad};
use crate::kernels::matmul::{ReluBackward, Staging};
use crate::kernels::pool::{MaxPoolBackwardIo, Pool, PoolIo, PoolOp};
use crate::train::blocks::{page, Pages, Place};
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

/// A convolution and the BatchNorm after it.
struct ConvBnUnit {
    /// The weight's input channels (3 for the stem, whose input stores 4).
    in_c: usize,
    out_c: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
    weight: Place,
    /// gamma; beta follows on the same page.
    gamma: Place,
    beta: Place,
    mean: Place,
    var: Place,
    /// The weight in the convolution kernels' layout, refreshed by [`ResNetTrain::repack`].
    packed: GpuTensor,
    /// For stride-1 convolutions, the flipped weight whose forward convolution is the input
    /// gradient (the fast kernels; stride 2 takes the general input-gradient kernel).
    flipped: Option<GpuTensor>,
}

impl ConvBnUnit {
    fn new(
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
            flipped: (stride == 1 && in_c.is_multiple_of(4))
                .then(|| engine.tensor(&format!("{conv} flipped"), &[repack.len()]))
                .transpose()?,
        })
    }

    fn conv(&self, batch: usize, input: Size) -> Conv2d {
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

    fn batch_norm(&self, rows: usize) -> Result<BatchNormTrain> {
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

struct Block {
    conv1: ConvBnUnit,
    conv2: ConvBnUnit,
    downsample: Option<ConvBnUnit>,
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

/// What a convolution unit's forward saved for its backward.
struct UnitTape<'u> {
    unit: &'u ConvBnUnit,
    input: GpuTensor,
    conv: Conv2d,
    conv_out: GpuTensor,
    stats: GpuTensor,
    bn: BatchNormTrain,
}

/// What a basic block's forward saved: conv1's output after the ReLU, its output, and each
/// unit's tape.
struct BlockTape<'u> {
    block: &'u Block,
    hidden: GpuTensor,
    output: GpuTensor,
    conv1: UnitTape<'u>,
    conv2: UnitTape<'u>,
    downsample: Option<UnitTape<'u>>,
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

/// Records one view: the engine, the pages, the arena and the dispatches so far.
struct Recorder<'a> {
    engine: &'a Engine,
    arena: &'a mut Arena,
    pages: Pages<'a>,
    zero_bias: &'a GpuTensor,
    batch: usize,
    /// Evaluation mode (the EMA teacher): BatchNorm by its running statistics, left unmoved.
    evaluation: bool,
    forward: Vec<Dispatch>,
    backward: Vec<Dispatch>,
}

impl<'a> Recorder<'a> {
    /// Convolution, BatchNorm in training mode, the residual and the ReLU: the unit's output
    /// and size, and its tape.
    fn unit<'u>(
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
    fn unit_backward(&mut self, t: &UnitTape<'_>, d_y: &GpuTensor) -> Result<GpuTensor> {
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
        self.backward.extend(
            ConvWeightGrad {
                conv: t.conv,
                in_c: u.in_c,
                offset: u.weight.offset,
                accumulate: true,
            }
            .build(
                self.engine,
                &d_conv,
                &t.input,
                page(self.pages.grads, u.weight.page)?,
            )?,
        );
        Ok(d_conv)
    }

    /// The gradient of a unit's input from that of its convolution's output, plus `onto` when
    /// given (the shortcut's share): the tensor holding it.
    fn data_grad(
        &mut self,
        t: &UnitTape<'_>,
        d_conv: &GpuTensor,
        onto: Option<&GpuTensor>,
    ) -> Result<GpuTensor> {
        let c = t.conv;
        match &t.unit.flipped {
            // Stride 1: the forward convolution of the flipped weight, padded k - 1 - pad, on
            // the fast kernels; the shortcut's share comes in as its residual.
            Some(flipped) => {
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
            None => {
                let d_in = match onto {
                    Some(t) => t.clone(),
                    None => self.arena.tensor("resnet d conv in", t.input.shape()),
                };
                self.backward.push(
                    ConvDataGrad {
                        conv: c,
                        accumulate: onto.is_some(),
                    }
                    .build(self.engine, d_conv, &t.unit.packed, &d_in)?,
                );
                Ok(d_in)
            }
        }
    }

    /// ReLU's backward through its saved output `y`, in place on `g`.
    fn relu_backward(&mut self, y: &GpuTensor, g: &GpuTensor) -> Result<()> {
        self.backward
            .push(ReluBackward { len: y.len() }.build(self.engine, y, g)?);
        Ok(())
    }

    /// A block's backward: `g`, the gradient of its output (overwritten), gives that of its
    /// input.
    fn block_backward(&mut self, t: &BlockTape<'_>, g: GpuTensor) -> Result<GpuTensor> {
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
