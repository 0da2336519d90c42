//! ResNet34 (torchvision/timm naming) with BatchNorm folded into each conv at load.

use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::conv2d::{fold_batch_norm, to_channels_last, Conv2d, ConvIo};
use crate::kernels::pool::{Pool, PoolIo, PoolOp};
use crate::kernels::space_to_depth::{BlockConv, SpaceToDepth, SpaceToDepthIo};
use crate::kernels::winograd::{transform_weights, Winograd3x3, WinogradIo, WinogradScratch};
use crate::model::weights::Loader;
use crate::Size;

const PREFIX: &str = "_backbone.image_encoder";
const BLOCKS: [usize; 4] = [3, 4, 6, 3];
const BN_EPS: f32 = 1e-5;

/// How a conv runs.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum Lowering {
    Direct,
    /// Winograd F(4x4, 3x3), for 3x3 / stride-1 convs.
    Winograd,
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
struct ConvStep<'a> {
    batch: usize,
    input: Size,
    relu: bool,
    io: ConvIo<'a>,
}

impl ConvBn {
    /// A conv over `in_c` channels of an `input`-sized image (its output channels are its
    /// BatchNorm's width); a 3x3 / stride-1 conv whose transformed image fits one storage
    /// binding runs as Winograd.
    fn load(
        l: &Loader<'_>,
        (conv, bn): (&str, &str),
        (in_c, stride, pad): (usize, usize, usize),
        input: Size,
    ) -> Result<Self> {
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
        let (folded, bias) = fold_batch_norm(
            &w,
            out_c,
            &bn_param("weight")?,
            &bn_param("bias")?,
            &bn_param("running_mean")?,
            &var,
            BN_EPS,
        );
        let winograd = k == 3
            && stride == 1
            && in_c.is_multiple_of(4)
            && out_c.is_multiple_of(4)
            && Winograd3x3 {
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
            Lowering::Winograd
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
            Lowering::Winograd => (transform_weights(&folded, out_c, in_c), in_c, k, 1, 1),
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
            weight: l.weights(conv, &w_gpu, &[w_gpu.len()])?,
            bias: l.f32(bn, &bias, &[out_c])?,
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
    fn geometry(&self, batch: usize, input: Size, relu: bool) -> Conv2d {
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
        }
    }

    fn out_size(&self, input: Size) -> Size {
        self.geometry(1, input, false).out_size()
    }

    /// Elements of the block image the `Blocks` lowering writes for a batch of `input` images.
    fn block_image_len(&self, batch: usize, input: Size) -> usize {
        match self.lowering {
            Lowering::Blocks(bc) => batch * bc.blocks(input).pixels() * bc.block_channels(),
            _ => 0,
        }
    }

    fn winograd(&self, batch: usize, size: Size, relu: bool) -> Option<Winograd3x3> {
        (self.lowering == Lowering::Winograd).then_some(Winograd3x3 {
            batch,
            size,
            in_c: self.in_c,
            out_c: self.out_c,
            relu,
            max_images_per_pass: None,
        })
    }

    /// The tensors of this conv: reading `input`, adding `residual`, writing `output`.
    fn io<'a>(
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
    fn build(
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

struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
}

pub struct ResNet34 {
    stem: ConvBn,
    blocks: Vec<BasicBlock>,
    pub out_channels: usize,
}

/// Activations of one backbone run, sized for a batch and image size at plan time.
pub struct BackboneBuffers {
    stem: GpuTensor,
    ring: [GpuTensor; 3],
    down: GpuTensor,
    scratch: ConvScratch,
}

/// Scratch of the lowered convs: the Winograd transforms and the stem's block image.
struct ConvScratch {
    winograd: WinogradScratch,
    blocks: GpuTensor,
}

impl ResNet34 {
    /// Loads the backbone for `input`-sized images (the size decides which convs run as
    /// Winograd).
    pub fn load(l: &Loader<'_>, input: Size) -> Result<Self> {
        let stem = ConvBn::load(
            l,
            (&format!("{PREFIX}.conv1"), &format!("{PREFIX}.bn1")),
            (3, 2, 3),
            input,
        )?;
        let mut size = PoolOp::STEM.out_size(stem.out_size(input));
        let mut blocks = Vec::new();
        let mut in_c = stem.out_c;
        for (stage, &count) in BLOCKS.iter().enumerate() {
            for b in 0..count {
                let p = format!("{PREFIX}.layer{}.{b}", stage + 1);
                let stride = if b == 0 && stage > 0 { 2 } else { 1 };
                let names = |conv: &str, bn: &str| (format!("{p}.{conv}"), format!("{p}.{bn}"));
                let (c1, b1) = names("conv1", "bn1");
                let conv1 = ConvBn::load(l, (&c1, &b1), (in_c, stride, 1), size)?;
                let out = conv1.out_size(size);
                let (c2, b2) = names("conv2", "bn2");
                let conv2 = ConvBn::load(l, (&c2, &b2), (conv1.out_c, 1, 1), out)?;
                let needs_down = stride != 1 || in_c != conv2.out_c;
                let downsample = if needs_down {
                    let (cd, bd) = names("downsample.0", "downsample.1");
                    Some(ConvBn::load(l, (&cd, &bd), (in_c, stride, 0), size)?)
                } else {
                    None
                };
                in_c = conv2.out_c;
                size = out;
                blocks.push(BasicBlock {
                    conv1,
                    conv2,
                    downsample,
                });
            }
        }
        Ok(Self {
            stem,
            blocks,
            out_channels: in_c,
        })
    }

    /// Size of the final feature map for an `input`-sized image.
    pub fn output_size(&self, input: Size) -> Size {
        let mut size = PoolOp::STEM.out_size(self.stem.out_size(input));
        for b in &self.blocks {
            size = b.conv1.out_size(size);
        }
        size
    }

    /// The backbone's intermediates for a batch of `input`-sized images.
    pub fn buffers(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        batch: usize,
        input: Size,
    ) -> BackboneBuffers {
        let stem = self.stem.geometry(batch, input, true).output_shape();
        let mut size = PoolOp::STEM.out_size(Size::new(stem[2], stem[1]));
        let mut ring_len = batch * size.pixels() * self.stem.out_c;
        let mut down_len = 1;
        let (mut v_len, mut m_len) = (1, 1);
        let mut scratch_for = |conv: &ConvBn, size: Size| {
            if let Some(wg) = conv.winograd(batch, size, true) {
                let (v, m) = wg.scratch_len(engine);
                v_len = v_len.max(v);
                m_len = m_len.max(m);
            }
        };
        for b in &self.blocks {
            scratch_for(&b.conv1, size);
            size = b.conv1.out_size(size);
            scratch_for(&b.conv2, size);
            let out = batch * size.pixels() * b.conv2.out_c;
            ring_len = ring_len.max(out);
            if b.downsample.is_some() {
                down_len = down_len.max(out);
            }
        }
        let blocks_len = self.stem.block_image_len(batch, input).max(1);
        BackboneBuffers {
            stem: arena.tensor("stem", &stem),
            ring: ["backbone a", "backbone b", "backbone c"].map(|l| arena.tensor(l, &[ring_len])),
            down: arena.tensor("backbone downsample", &[down_len]),
            scratch: ConvScratch {
                winograd: WinogradScratch {
                    v: arena.tensor("winograd transformed input", &[v_len]),
                    m: arena.tensor("winograd products", &[m_len]),
                },
                blocks: arena.tensor("stem block image", &[blocks_len]),
            },
        }
    }

    /// The dispatches from `input` (`[batch, h, w, 4]`) to the last feature map, and the buffer
    /// holding it (`[batch, oh, ow, out_channels]`).
    pub fn build<'a>(
        &self,
        engine: &Engine,
        bufs: &'a BackboneBuffers,
        batch: usize,
        size: Size,
        input: &GpuTensor,
    ) -> Result<(Vec<Dispatch>, &'a GpuTensor)> {
        let mut work = Vec::new();
        let scratch = &bufs.scratch;
        let conv = |conv: &ConvBn, input: Size, relu, io| -> Result<Vec<Dispatch>> {
            conv.build(
                engine,
                ConvStep {
                    batch,
                    input,
                    relu,
                    io,
                },
                scratch,
            )
        };
        work.extend(conv(
            &self.stem,
            size,
            true,
            self.stem.io(input, None, &bufs.stem),
        )?);
        let pool = Pool::new(
            PoolOp::STEM,
            batch,
            self.stem.out_size(size),
            self.stem.out_c,
        );
        work.push(pool.build(
            engine,
            PoolIo {
                input: &bufs.stem,
                output: &bufs.ring[0],
            },
        )?);
        let mut size = pool.out_size();
        let mut x = 0usize;
        for b in &self.blocks {
            let (t, o) = ((x + 1) % 3, (x + 2) % 3);
            let (ring_x, ring_t, ring_o) = (&bufs.ring[x], &bufs.ring[t], &bufs.ring[o]);
            work.extend(conv(
                &b.conv1,
                size,
                true,
                b.conv1.io(ring_x, None, ring_t),
            )?);
            let residual = match &b.downsample {
                Some(d) => {
                    work.extend(conv(d, size, false, d.io(ring_x, None, &bufs.down))?);
                    &bufs.down
                }
                None => ring_x,
            };
            size = b.conv1.out_size(size);
            work.extend(conv(
                &b.conv2,
                size,
                true,
                b.conv2.io(ring_t, Some(residual), ring_o),
            )?);
            x = o;
        }
        Ok((work, &bufs.ring[x]))
    }
}
