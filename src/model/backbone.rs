//! ResNet34 (torchvision/timm naming) with BatchNorm folded into each conv at load.

use crate::error::{Error, Result};
use crate::gpu::{Dispatch, Engine, GpuTensor};
use crate::kernels::conv2d::{fold_batch_norm, to_channels_last, Conv2d};
use crate::kernels::pool::Pool;
use crate::model::weights::WeightFile;

const PREFIX: &str = "_backbone.image_encoder";
const BLOCKS: [usize; 4] = [3, 4, 6, 3];
const BN_EPS: f32 = 1e-5;

/// A conv + BatchNorm pair, folded: channels-last weight and bias.
pub struct ConvBn {
    weight: GpuTensor,
    bias: GpuTensor,
    pub in_c: usize,
    pub out_c: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ConvBn {
    fn load(engine: &Engine, wf: &WeightFile, conv: &str, bn: &str, stride: usize) -> Result<Self> {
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
        let (cl, in_c4) = to_channels_last(&folded, out_c, in_c, k);
        Ok(Self {
            weight: engine.upload_weights(conv, &cl, &[cl.len()])?,
            bias: engine.upload_f32(bn, &bias, &[out_c])?,
            in_c: in_c4,
            out_c,
            kernel: k,
            stride,
            pad: k / 2,
        })
    }

    fn geometry(&self, batch: usize, h: usize, w: usize, relu: bool) -> Conv2d {
        Conv2d {
            batch,
            in_h: h,
            in_w: w,
            in_c: self.in_c,
            out_c: self.out_c,
            kernel: self.kernel,
            stride: self.stride,
            pad: self.pad,
            relu,
        }
    }

    pub fn params(&self) -> usize {
        self.weight.len() + self.bias.len()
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
}

impl BackboneBuffers {
    pub fn size_bytes(&self) -> u64 {
        self.stem.size_bytes()
            + self.ring.iter().map(GpuTensor::size_bytes).sum::<u64>()
            + self.down.size_bytes()
    }
}

impl ResNet34 {
    pub fn load(engine: &Engine, wf: &WeightFile) -> Result<Self> {
        let stem = ConvBn::load(
            engine,
            wf,
            &format!("{PREFIX}.conv1"),
            &format!("{PREFIX}.bn1"),
            2,
        )?;
        let mut blocks = Vec::new();
        let mut in_c = stem.out_c;
        for (stage, &count) in BLOCKS.iter().enumerate() {
            for b in 0..count {
                let p = format!("{PREFIX}.layer{}.{b}", stage + 1);
                let stride = if b == 0 && stage > 0 { 2 } else { 1 };
                let conv1 = ConvBn::load(
                    engine,
                    wf,
                    &format!("{p}.conv1"),
                    &format!("{p}.bn1"),
                    stride,
                )?;
                let conv2 =
                    ConvBn::load(engine, wf, &format!("{p}.conv2"), &format!("{p}.bn2"), 1)?;
                let needs_down = stride != 1 || in_c != conv2.out_c;
                let downsample = if needs_down {
                    let mut d = ConvBn::load(
                        engine,
                        wf,
                        &format!("{p}.downsample.0"),
                        &format!("{p}.downsample.1"),
                        stride,
                    )?;
                    d.pad = 0;
                    Some(d)
                } else {
                    None
                };
                in_c = conv2.out_c;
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

    pub fn params(&self) -> usize {
        self.stem.params()
            + self
                .blocks
                .iter()
                .map(|b| {
                    b.conv1.params()
                        + b.conv2.params()
                        + b.downsample.as_ref().map_or(0, ConvBn::params)
                })
                .sum::<usize>()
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

    pub fn buffers(
        &self,
        engine: &Engine,
        batch: usize,
        h: usize,
        w: usize,
    ) -> Result<BackboneBuffers> {
        let stem = self.stem.geometry(batch, h, w, true).output_shape();
        let (mut ch, mut cw) = Pool::Max {
            kernel: 3,
            stride: 2,
            pad: 1,
        }
        .out_hw(stem[1], stem[2]);
        let mut ring_len = batch * ch * cw * self.stem.out_c;
        let mut down_len = 1;
        for b in &self.blocks {
            (ch, cw) = b.conv1.geometry(batch, ch, cw, true).out_hw();
            let out = batch * ch * cw * b.conv2.out_c;
            ring_len = ring_len.max(out);
            if b.downsample.is_some() {
                down_len = down_len.max(out);
            }
        }
        Ok(BackboneBuffers {
            stem: engine.tensor("stem", &stem)?,
            ring: [
                engine.tensor("backbone a", &[ring_len])?,
                engine.tensor("backbone b", &[ring_len])?,
                engine.tensor("backbone c", &[ring_len])?,
            ],
            down: engine.tensor("backbone downsample", &[down_len])?,
        })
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
        let g = self.stem.geometry(batch, h, w, true);
        work.push(g.build(
            engine,
            input,
            &self.stem.weight,
            &self.stem.bias,
            None,
            &bufs.stem,
            None,
        )?);
        let (sh, sw) = g.out_hw();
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
            let g1 = b.conv1.geometry(batch, ch, cw, true);
            work.push(g1.build(
                engine,
                &bufs.ring[x],
                &b.conv1.weight,
                &b.conv1.bias,
                None,
                &bufs.ring[t],
                None,
            )?);
            let (nh, nw) = g1.out_hw();
            let residual = match &b.downsample {
                Some(d) => {
                    let gd = d.geometry(batch, ch, cw, false);
                    work.push(gd.build(
                        engine,
                        &bufs.ring[x],
                        &d.weight,
                        &d.bias,
                        None,
                        &bufs.down,
                        None,
                    )?);
                    &bufs.down
                }
                None => &bufs.ring[x],
            };
            let g2 = b.conv2.geometry(batch, nh, nw, true);
            work.push(g2.build(
                engine,
                &bufs.ring[t],
                &b.conv2.weight,
                &b.conv2.bias,
                Some(residual),
                &bufs.ring[o],
                None,
            )?);
            (ch, cw) = (nh, nw);
            x = o;
        }
        Ok((work, &bufs.ring[x]))
    }
}
