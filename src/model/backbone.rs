//! ResNet34 (torchvision/timm naming) with BatchNorm folded into each conv at load.

use crate::error::{Error, Result};
use crate::gpu::{Dispatch, Engine, GpuTensor, Lifetime, TensorAllocator};
use crate::kernels::conv2d::{fold_batch_norm, to_channels_last, Conv2d};
use crate::kernels::pool::Pool;
use crate::kernels::space_to_depth::BlockConv;
use crate::kernels::winograd::{transform_weights, Winograd3x3, WinogradScratch};
use crate::model::weights::WeightFile;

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

impl ConvBn {
    /// `input_hw` is the size of the image this conv sees; a 3x3 / stride-1 conv whose
    /// transformed image fits one storage binding runs as Winograd.
    fn load(
        engine: &Engine,
        wf: &WeightFile,
        (conv, bn): (&str, &str),
        stride: usize,
        input_hw: (usize, usize),
    ) -> Result<Self> {
        let name = format!("{conv}.weight");
        let shape = wf.shape(&name)?;
        let [out_c, in_c, k, k2] = shape[..] else {
            return Err(Error::Tensor {
                name,
                detail: format!("shape {shape:?}, expected [out, in, k, k]"),
            });
        };
        if k != k2 {
            return Err(Error::Tensor {
                name,
                detail: format!("shape {shape:?}: kernel must be square"),
            });
        }
        let w = wf.take(&name, &shape)?;
        let bn_param = |p: &str| wf.take(&format!("{bn}.{p}"), &[out_c]);
        let (folded, bias) = fold_batch_norm(
            &w,
            out_c,
            &bn_param("weight")?,
            &bn_param("bias")?,
            &bn_param("running_mean")?,
            &bn_param("running_var")?,
            BN_EPS,
        );
        let winograd = k == 3
            && stride == 1
            && in_c.is_multiple_of(4)
            && out_c.is_multiple_of(4)
            && Winograd3x3 {
                batch: 1,
                h: input_hw.0,
                w: input_hw.1,
                in_c,
                out_c,
                relu: false,
                max_images_per_pass: None,
            }
            .images_per_pass(engine)
                > 0;
        let lowering = if winograd {
            Lowering::Winograd
        } else if BlockConv::applies(in_c, k, stride, k / 2) {
            Lowering::Blocks(BlockConv {
                channels: in_c,
                kernel: k,
                pad: k / 2,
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
                (w, c4, k, stride, k / 2)
            }
        };
        Ok(Self {
            weight: engine.upload_weights(conv, &w_gpu, &[w_gpu.len()])?,
            bias: engine.upload_f32(bn, &bias, &[out_c])?,
            lowering,
            in_c: in_c4,
            out_c,
            kernel,
            stride,
            pad,
        })
    }

    /// The convolution that runs on an `h x w` input (for `Blocks`, the block conv on the block
    /// grid; its output is the original conv's).
    fn geometry(&self, batch: usize, h: usize, w: usize, relu: bool) -> Conv2d {
        let (in_h, in_w) = match self.lowering {
            Lowering::Blocks(bc) => bc.blocks_hw(h, w),
            _ => (h, w),
        };
        Conv2d {
            batch,
            in_h,
            in_w,
            in_c: self.in_c,
            out_c: self.out_c,
            kernel: self.kernel,
            stride: self.stride,
            pad: self.pad,
            relu,
        }
    }

    /// Elements of the block image the `Blocks` lowering writes for a batch of `h x w` inputs.
    fn block_image_len(&self, batch: usize, h: usize, w: usize) -> usize {
        match self.lowering {
            Lowering::Blocks(bc) => {
                let (bh, bw) = bc.blocks_hw(h, w);
                batch * bh * bw * bc.block_channels()
            }
            _ => 0,
        }
    }

    fn winograd(&self, batch: usize, h: usize, w: usize, relu: bool) -> Option<Winograd3x3> {
        (self.lowering == Lowering::Winograd).then_some(Winograd3x3 {
            batch,
            h,
            w,
            in_c: self.in_c,
            out_c: self.out_c,
            relu,
            max_images_per_pass: None,
        })
    }

    /// The dispatches of this conv on a `[batch, h, w, in_c]` input.
    #[allow(clippy::too_many_arguments)]
    fn build(
        &self,
        engine: &Engine,
        (batch, h, w): (usize, usize, usize),
        relu: bool,
        input: &GpuTensor,
        residual: Option<&GpuTensor>,
        output: &GpuTensor,
        scratch: &ConvScratch,
    ) -> Result<Vec<Dispatch>> {
        if let Some(wg) = self.winograd(batch, h, w, relu) {
            return wg.build(
                engine,
                input,
                &self.weight,
                &self.bias,
                residual,
                output,
                &scratch.winograd,
            );
        }
        let mut work = Vec::new();
        let conv_input = match self.lowering {
            Lowering::Blocks(bc) => {
                work.push(bc.build(engine, batch, (h, w), input, &scratch.blocks)?);
                &scratch.blocks
            }
            _ => input,
        };
        work.push(self.geometry(batch, h, w, relu).build(
            engine,
            conv_input,
            &self.weight,
            &self.bias,
            residual,
            output,
            None,
        )?);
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
    /// Loads the backbone for `h x w` inputs (the size decides which convs run as Winograd).
    pub fn load(engine: &Engine, wf: &WeightFile, (h, w): (usize, usize)) -> Result<Self> {
        let stem = ConvBn::load(
            engine,
            wf,
            (&format!("{PREFIX}.conv1"), &format!("{PREFIX}.bn1")),
            2,
            (h, w),
        )?;
        let (sh, sw) = stem.geometry(1, h, w, true).out_hw();
        let mut hw = Pool::Max {
            kernel: 3,
            stride: 2,
            pad: 1,
        }
        .out_hw(sh, sw);
        let mut blocks = Vec::new();
        let mut in_c = stem.out_c;
        for (stage, &count) in BLOCKS.iter().enumerate() {
            for b in 0..count {
                let p = format!("{PREFIX}.layer{}.{b}", stage + 1);
                let stride = if b == 0 && stage > 0 { 2 } else { 1 };
                let names = |conv: &str, bn: &str| (format!("{p}.{conv}"), format!("{p}.{bn}"));
                let (c1, b1) = names("conv1", "bn1");
                let conv1 = ConvBn::load(engine, wf, (&c1, &b1), stride, hw)?;
                let out_hw = conv1.geometry(1, hw.0, hw.1, true).out_hw();
                let (c2, b2) = names("conv2", "bn2");
                let conv2 = ConvBn::load(engine, wf, (&c2, &b2), 1, out_hw)?;
                let needs_down = stride != 1 || in_c != conv2.out_c;
                let downsample = if needs_down {
                    let (cd, bd) = names("downsample.0", "downsample.1");
                    let mut d = ConvBn::load(engine, wf, (&cd, &bd), stride, hw)?;
                    d.pad = 0;
                    Some(d)
                } else {
                    None
                };
                in_c = conv2.out_c;
                hw = out_hw;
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

    /// Spatial size of the final feature map for an `h x w` input.
    pub fn output_hw(&self, h: usize, w: usize) -> (usize, usize) {
        let mut hw = self.stem.geometry(1, h, w, true).out_hw();
        hw = Pool::Max {
            kernel: 3,
            stride: 2,
            pad: 1,
        }
        .out_hw(hw.0, hw.1);
        for b in &self.blocks {
            hw = b.conv1.geometry(1, hw.0, hw.1, true).out_hw();
        }
        hw
    }

    /// The backbone's intermediates, live for the allocator's current lifetime; the ring, which
    /// ends up holding the last feature map, for `output_lifetime` (the rest of the ring for the
    /// current one).
    pub fn buffers(
        &self,
        alloc: &mut TensorAllocator,
        batch: usize,
        h: usize,
        w: usize,
        output_lifetime: Lifetime,
    ) -> Result<BackboneBuffers> {
        let engine = alloc.engine();
        let stem = self.stem.geometry(batch, h, w, true).output_shape();
        let (mut ch, mut cw) = Pool::Max {
            kernel: 3,
            stride: 2,
            pad: 1,
        }
        .out_hw(stem[1], stem[2]);
        let mut ring_len = batch * ch * cw * self.stem.out_c;
        let mut down_len = 1;
        let (mut v_len, mut m_len) = (1, 1);
        let mut scratch_for = |conv: &ConvBn, h: usize, w: usize| {
            if let Some(wg) = conv.winograd(batch, h, w, true) {
                let (v, m) = wg.scratch_len(engine);
                v_len = v_len.max(v);
                m_len = m_len.max(m);
            }
        };
        for b in &self.blocks {
            scratch_for(&b.conv1, ch, cw);
            (ch, cw) = b.conv1.geometry(batch, ch, cw, true).out_hw();
            scratch_for(&b.conv2, ch, cw);
            let out = batch * ch * cw * b.conv2.out_c;
            ring_len = ring_len.max(out);
            if b.downsample.is_some() {
                down_len = down_len.max(out);
            }
        }
        let scratch = alloc.lifetime();
        let blocks_len = self.stem.block_image_len(batch, h, w).max(1);
        let stem = alloc.tensor("stem", &stem)?;
        let down = alloc.tensor("backbone downsample", &[down_len])?;
        let conv_scratch = ConvScratch {
            winograd: WinogradScratch {
                v: alloc.tensor("winograd transformed input", &[v_len])?,
                m: alloc.tensor("winograd products", &[m_len])?,
            },
            blocks: alloc.tensor("stem block image", &[blocks_len])?,
        };
        let out = self.output_ring_index();
        let mut ring_buffer = |i: usize, label: &str| {
            alloc.live(if i == out { output_lifetime } else { scratch });
            alloc.tensor(label, &[ring_len])
        };
        let ring = [
            ring_buffer(0, "backbone a")?,
            ring_buffer(1, "backbone b")?,
            ring_buffer(2, "backbone c")?,
        ];
        alloc.live(scratch);
        Ok(BackboneBuffers {
            stem,
            ring,
            down,
            scratch: conv_scratch,
        })
    }

    /// Which ring buffer holds the last feature map: the pool writes buffer 0 and each block
    /// moves its output two buffers on (the third holds its first conv's output).
    fn output_ring_index(&self) -> usize {
        (2 * self.blocks.len()) % 3
    }

    /// The dispatches from `input` (`[batch, h, w, 4]`) to the last feature map, and the buffer
    /// holding it (`[batch, oh, ow, out_channels]`).
    pub fn build<'a>(
        &self,
        engine: &Engine,
        bufs: &'a BackboneBuffers,
        batch: usize,
        h: usize,
        w: usize,
        input: &GpuTensor,
    ) -> Result<(Vec<Dispatch>, &'a GpuTensor)> {
        let mut work = Vec::new();
        let scratch = &bufs.scratch;
        work.extend(self.stem.build(
            engine,
            (batch, h, w),
            true,
            input,
            None,
            &bufs.stem,
            scratch,
        )?);
        let (sh, sw) = self.stem.geometry(batch, h, w, true).out_hw();
        let pool = Pool::Max {
            kernel: 3,
            stride: 2,
            pad: 1,
        };
        work.push(pool.build(
            engine,
            batch,
            sh,
            sw,
            self.stem.out_c,
            &bufs.stem,
            &bufs.ring[0],
        )?);
        let (mut ch, mut cw) = pool.out_hw(sh, sw);
        let mut x = 0usize;
        for b in &self.blocks {
            let (t, o) = ((x + 1) % 3, (x + 2) % 3);
            let at = (batch, ch, cw);
            work.extend(b.conv1.build(
                engine,
                at,
                true,
                &bufs.ring[x],
                None,
                &bufs.ring[t],
                scratch,
            )?);
            let (nh, nw) = b.conv1.geometry(batch, ch, cw, true).out_hw();
            let residual = match &b.downsample {
                Some(d) => {
                    work.extend(d.build(
                        engine,
                        at,
                        false,
                        &bufs.ring[x],
                        None,
                        &bufs.down,
                        scratch,
                    )?);
                    &bufs.down
                }
                None => &bufs.ring[x],
            };
            work.extend(b.conv2.build(
                engine,
                (batch, nh, nw),
                true,
                &bufs.ring[t],
                Some(residual),
                &bufs.ring[o],
                scratch,
            )?);
            (ch, cw) = (nh, nw);
            x = o;
        }
        if x != self.output_ring_index() {
            return Err(Error::shape(
                "backbone",
                format!(
                    "output landed in ring buffer {x}, its lifetime was given to buffer {}",
                    self.output_ring_index()
                ),
            ));
        }
        Ok((work, &bufs.ring[x]))
    }
}
