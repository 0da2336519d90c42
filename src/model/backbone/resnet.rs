//! ResNet34 (torchvision/timm naming) with BatchNorm folded into each conv at load.

use super::conv_bn::{ConvBn, ConvScratch, ConvStep};
use crate::error::Result;
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::pool::{Pool, PoolIo, PoolOp};
use crate::kernels::winograd::WinogradScratch;
use crate::model::weights::Loader;
use crate::Size;

const PREFIX: &str = "_backbone.image_encoder";
const BLOCKS: [usize; 4] = [3, 4, 6, 3];

struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
}

/// ResNet34 to the end of `layer4`: the stem conv and max pool, then 3, 4, 6 and 3 basic
/// blocks, each conv with its BatchNorm folded in.
pub struct ResNet34 {
    stem: ConvBn,
    blocks: Vec<BasicBlock>,
    /// Channels of `layer4`'s output.
    pub out_channels: usize,
}

/// Activations of one backbone run, sized for a batch and image size at plan time.
pub struct BackboneBuffers {
    stem: GpuTensor,
    ring: [GpuTensor; 3],
    down: GpuTensor,
    scratch: ConvScratch,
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
        // Where the GEMMs and the transforms read activations through mirrors (llvmpipe, the
        // software adapters), the GEMMs store the products straight into a texture-only tensor
        // that the output transform reads: no buffer and no copy. The transformed input keeps
        // its buffer and its copy: storing it as texels made the input transform 40% slower on
        // llvmpipe (about 110 ms a frame), more than its copy costs (about 50 ms). With 16-lane
        // subgroups (llvmpipe at 512 bits) the products keep a buffer too: their texel stores
        // made the GEMMs 55-65 ms slower than buffer stores, whose copy costs 17-25 ms
        // (backbone 956-986 against 910-926 ms). Products too large for one texture keep a
        // buffer, and a sizing-only plan allocates nothing.
        let m_label = "winograd products";
        let through_mirrors = !engine.tuning().storage_activations
            && engine.tuning().subgroup_operands < 16
            && arena.allocates();
        let m = match through_mirrors.then(|| engine.texture_tensor(m_label, &[m_len])) {
            Some(Ok(t)) => t,
            _ => arena.tensor(m_label, &[m_len]),
        };
        let winograd = WinogradScratch {
            v: arena.tensor("winograd transformed input", &[v_len]),
            m,
        };
        BackboneBuffers {
            stem: arena.tensor("stem", &stem),
            ring: ["backbone a", "backbone b", "backbone c"].map(|l| arena.tensor(l, &[ring_len])),
            down: arena.tensor("backbone downsample", &[down_len]),
            scratch: ConvScratch {
                winograd,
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
