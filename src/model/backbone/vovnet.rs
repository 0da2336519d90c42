//! V2-99: VoVNet-99 with effective squeeze-excitation (eSE), as DriveSuprim runs it (BGR input,
//! only stage 5 used). A three-conv stem, then stages 2-5 of one-shot-aggregation (OSA) blocks,
//! a 3x3 / stride-2 ceil-mode max pool before stages 3-5. Channel counts, block and layer
//! counts come from the weight file.
//!
//! An OSA block concatenates its input with its five 3x3 convs' outputs and projects the
//! concatenation with a 1x1 conv. The concatenation is never materialised: the 1x1 conv is a
//! sum of GEMMs over groups of three consecutive parts, each GEMM reading its parts where they
//! were written (the block input, each conv's output) as one A split along K and adding the
//! running sum; the first GEMM adds the folded bias, the last the ReLU. At 2048x512 a stage-2
//! concatenation would be 201 MB per image, past a 128 MiB storage binding, where no part is
//! over 34 MB. One GEMM per part (as parts that are not a multiple of 4 wide still run) reads
//! and rewrites the running sum six times: 1.5x slower at stage 2 on llvmpipe.

use super::conv_bn::{ConvBn, ConvLowering, FoldedConv};
use super::FeatureMap;
use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::pool::{Pool, PoolIo, PoolOp};
use crate::kernels::squeeze_excite::{ChannelMeanIo, ExciteIo, SqueezeExcite};
use crate::model::layers::Linear;
use crate::model::weights::Loader;
use crate::Size;

const PREFIX: &str = "_backbone.image_encoder";
/// Winograd F(2x2, 3x3) where it fits a binding, else direct: through a stage's chains of five
/// 3x3 convs F(4x4, 3x3) measured four times PyTorch's own float32 error (V2-99 fixture:
/// features within 1.0e-3 of the float64 reference against 2.5e-4 for PyTorch in float32,
/// scores within 1.4e-2 of PyTorch against its own 3.9e-3); F(2x2), whose transforms only add,
/// stays within it (2.8e-4 and 3.4e-3, as direct convolutions: 2.4e-4, 3.4e-3).
const LOWERING: ConvLowering = ConvLowering::Accurate;
/// DriveSuprim's VoV permutes its RGB input to BGR: new channel i is old `BGR[i]`.
const BGR: [usize; 3] = [2, 1, 0];

/// Consecutive parts of an OSA concatenation projected by one GEMM (one part, or three as a
/// split A): `parts` indexes the concatenation (0 the block input, `i + 1` conv `i`'s output),
/// `widths` are their channels.
struct Projection {
    parts: std::ops::Range<usize>,
    widths: Vec<usize>,
    linear: Linear,
}

/// Parts per projection GEMM: the split-A kernels take three.
const PARTS_PER_GEMM: usize = 3;

/// The parts' ranges: runs of [`PARTS_PER_GEMM`] parts whose widths are all multiples of 4 (the
/// split kernels' rule), every other part alone.
fn projection_groups(widths: &[usize]) -> Vec<std::ops::Range<usize>> {
    let mut groups = Vec::new();
    let mut at = 0;
    while at < widths.len() {
        let end = at + PARTS_PER_GEMM;
        let len = if end <= widths.len() && widths[at..end].iter().all(|w| w % 4 == 0) {
            PARTS_PER_GEMM
        } else {
            1
        };
        groups.push(at..at + len);
        at += len;
    }
    groups
}

/// One OSA block: the chained 3x3 convs, the 1x1 projection split into GEMMs over consecutive
/// parts of the concatenation (the block input first; the first GEMM carries the bias), the eSE
/// conv.
struct OsaBlock {
    layers: Vec<ConvBn>,
    projections: Vec<Projection>,
    ese: Linear,
    /// The block input is added back (every block of a stage but the first).
    identity: bool,
    out_c: usize,
}

struct Stage {
    /// A ceil-mode max pool first (stages 3-5).
    pooled: bool,
    blocks: Vec<OsaBlock>,
}

/// V2-99 to the end of stage 5: the stem, then stages 2-5 of OSA blocks, each conv with its
/// BatchNorm folded in.
pub struct VoVNet {
    stem: Vec<ConvBn>,
    stages: Vec<Stage>,
    /// Channels of stage 5's output.
    pub out_channels: usize,
}

fn conv_names(name: &str) -> (String, String) {
    (format!("{name}/conv"), format!("{name}/norm"))
}

impl OsaBlock {
    /// `OSA{stage}_{index}` of `stage{stage}`, over `in_c` channels of `size`-pixel maps.
    fn load(
        l: &Loader<'_>,
        (stage, index): (usize, usize),
        in_c: usize,
        size: Size,
    ) -> Result<Self> {
        let name = format!("OSA{stage}_{index}");
        let p = format!("{PREFIX}.stage{stage}.{name}");
        let count = (0..)
            .take_while(|i| {
                l.file
                    .contains(&format!("{p}.layers.{i}.{name}_{i}/conv.weight"))
            })
            .count();
        if count == 0 {
            return Err(Error::Tensor {
                name: format!("{p}.layers.0.{name}_0/conv.weight"),
                detail: format!("missing from {}", l.file.path().display()),
            });
        }
        let mut layers = Vec::with_capacity(count);
        let mut parts = vec![in_c];
        let mut c = in_c;
        for i in 0..count {
            let (conv, bn) = conv_names(&format!("{p}.layers.{i}.{name}_{i}"));
            let folded = FoldedConv::load(l, (&conv, &bn), c)?;
            let layer = ConvBn::from_folded(l, &conv, folded, (1, 1), (size, LOWERING))?;
            c = layer.out_c;
            parts.push(c);
            layers.push(layer);
        }
        let (conv, bn) = conv_names(&format!("{p}.concat.{name}_concat"));
        let cat: usize = parts.iter().sum();
        let folded = FoldedConv::load(l, (&conv, &bn), cat)?;
        if folded.kernel != 1 {
            return Err(Error::Tensor {
                name: format!("{conv}.weight"),
                detail: format!("a {0}x{0} kernel, expected 1x1", folded.kernel),
            });
        }
        let out_c = folded.out_c;
        let mut projections = Vec::new();
        for group in projection_groups(&parts) {
            let first: usize = parts[..group.start].iter().sum();
            let widths = parts[group.clone()].to_vec();
            let width: usize = widths.iter().sum();
            let columns: Vec<f32> = folded
                .weight
                .chunks_exact(cat)
                .flat_map(|row| &row[first..first + width])
                .copied()
                .collect();
            let bias = (group.start == 0).then_some(&folded.bias[..]);
            projections.push(Projection {
                linear: Linear::from_data(l, &conv, &columns, bias, out_c, width)?,
                parts: group,
                widths,
            });
        }
        let fc = format!("{p}.ese.fc");
        let w = l.take(&format!("{fc}.weight"), &[out_c, out_c, 1, 1])?;
        let b = l.take(&format!("{fc}.bias"), &[out_c])?;
        Ok(Self {
            layers,
            projections,
            ese: Linear::from_data(l, &fc, &w, Some(&b), out_c, out_c)?,
            identity: index > 1,
            out_c,
        })
    }

    /// Projection `index` over its parts (`parts`, the concatenation so far): `A · W (+ sum)`,
    /// `[rows, out_c]`, from `arena`.
    fn project(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        (index, rows): (usize, usize),
        parts: &[GpuTensor],
        sum: Option<&GpuTensor>,
    ) -> Result<(Dispatch, GpuTensor)> {
        let projection = &self.projections[index];
        let lin = &projection.linear;
        let a = &parts[projection.parts.clone()];
        let out = arena.tensor("osa projection", &[rows, self.out_c]);
        let mut product = lin.product(rows);
        let mut io = lin.io(&a[0], &out);
        if let [_, second, third] = a {
            let w = &projection.widths;
            product = product.split_a([w[0], w[0] + w[1]]);
            io = io.rest_of_a([second, third]);
        }
        if let Some(prev) = sum {
            io = io.addend(prev);
        }
        let last = index + 1 == self.projections.len();
        Ok((product.relu(last).build(engine, io)?, out))
    }

    /// The block on `x` (`[batch, size, in_c]`); returns its output, from `arena`. Tensors are
    /// requested as they are used: the memory planner shares whatever no longer overlaps.
    fn build(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        (batch, size): (usize, Size),
        x: &GpuTensor,
        work: &mut Vec<Dispatch>,
    ) -> Result<GpuTensor> {
        let rows = batch * size.pixels();
        let c = self.out_c;
        let mut parts = vec![x.clone()];
        let mut sum: Option<GpuTensor> = None;
        let mut projections = self.projections.iter().enumerate().peekable();
        let mut layers = self.layers.iter();
        loop {
            // Each projection runs as soon as its last part exists.
            while let Some((index, _)) = projections.next_if(|(_, p)| p.parts.end == parts.len()) {
                let (d, next) = self.project(engine, arena, (index, rows), &parts, sum.as_ref())?;
                work.push(d);
                sum = Some(next);
            }
            let Some(layer) = layers.next() else { break };
            let input = parts.last().unwrap_or(x);
            let (conv, out) = layer.run(
                engine,
                arena,
                (batch, size),
                (input, None),
                ("osa layer", true),
            )?;
            work.extend(conv);
            parts.push(out);
        }
        // Every block has an input part, so a projection covered it.
        let sum = sum.ok_or_else(|| Error::Tensor {
            name: "OSA concat".into(),
            detail: "the projection covers none of the concatenated parts".into(),
        })?;
        let se = SqueezeExcite {
            batch,
            pixels: size.pixels(),
            channels: c,
        };
        let mean = arena.tensor("ese mean", &[batch, c]);
        let scale = arena.tensor("ese scale", &[batch, c]);
        let out = arena.tensor("osa output", &[batch, size.height, size.width, c]);
        work.push(se.mean(
            engine,
            ChannelMeanIo {
                input: &sum,
                mean: &mean,
            },
        )?);
        work.push(self.ese.apply(engine, batch, &mean, &scale, false)?);
        work.push(se.excite(
            engine,
            ExciteIo {
                input: &sum,
                scale: &scale,
                residual: self.identity.then_some(x),
                output: &out,
            },
        )?);
        Ok(out)
    }
}

impl VoVNet {
    /// Loads the backbone for `input`-sized images (the size decides which convs run as
    /// Winograd).
    pub fn load(l: &Loader<'_>, input: Size) -> Result<Self> {
        let mut size = input;
        let mut stem = Vec::new();
        let mut c = 3;
        for (i, stride) in [2, 1, 2].into_iter().enumerate() {
            let (conv, bn) = conv_names(&format!("{PREFIX}.stem.stem_{}", i + 1));
            let mut folded = FoldedConv::load(l, (&conv, &bn), c)?;
            if i == 0 {
                folded = folded.reorder_inputs(&BGR);
            }
            let layer = ConvBn::from_folded(l, &conv, folded, (stride, 1), (size, LOWERING))?;
            size = layer.out_size(size);
            c = layer.out_c;
            stem.push(layer);
        }
        let mut stages = Vec::new();
        for number in 2..=5 {
            let pooled = number > 2;
            if pooled {
                size = PoolOp::VOV_STAGE.out_size(size);
            }
            let exists = |b: usize| {
                l.file.contains(&format!(
                    "{PREFIX}.stage{number}.OSA{number}_{b}.concat.OSA{number}_{b}_concat/conv.weight"
                ))
            };
            let count = (1..).take_while(|&b| exists(b)).count();
            if count == 0 {
                return Err(Error::Tensor {
                    name: format!(
                        "{PREFIX}.stage{number}.OSA{number}_1.concat.OSA{number}_1_concat/conv.weight"
                    ),
                    detail: format!("missing from {}", l.file.path().display()),
                });
            }
            let mut blocks = Vec::with_capacity(count);
            for b in 1..=count {
                let block = OsaBlock::load(l, (number, b), c, size)?;
                c = block.out_c;
                blocks.push(block);
            }
            stages.push(Stage { pooled, blocks });
        }
        Ok(Self {
            stem,
            stages,
            out_channels: c,
        })
    }

    /// Channels and block counts, stage by stage.
    pub fn summary(&self) -> String {
        let stem: Vec<String> = self.stem.iter().map(|c| c.out_c.to_string()).collect();
        let stages: Vec<String> = self
            .stages
            .iter()
            .map(|s| {
                let out = s.blocks.last().map_or(0, |b| b.out_c);
                let n = s.blocks.len();
                format!("{out} ({n} block{})", if n == 1 { "" } else { "s" })
            })
            .collect();
        format!(
            "stem {}, stages 2-5 {}, 3x3 convolutions as Winograd F(2x2) where they fit",
            stem.join("/"),
            stages.join(", ")
        )
    }

    /// Size of stage 5's map for an `input`-sized image.
    pub fn output_size(&self, input: Size) -> Size {
        let mut size = input;
        for conv in &self.stem {
            size = conv.out_size(size);
        }
        for stage in &self.stages {
            if stage.pooled {
                size = PoolOp::VOV_STAGE.out_size(size);
            }
        }
        size
    }

    /// The dispatches from `input` (`[batch, h, w, 4]`, RGB) to stage 5's map.
    pub fn build(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        (batch, mut size): (usize, Size),
        input: &GpuTensor,
    ) -> Result<(Vec<Dispatch>, FeatureMap)> {
        let mut work = Vec::new();
        let mut x = input.clone();
        for conv in &self.stem {
            let (d, out) = conv.run(engine, arena, (batch, size), (&x, None), ("stem", true))?;
            work.extend(d);
            size = conv.out_size(size);
            x = out;
        }
        let mut c = self.stem.last().map_or(4, |s| s.out_c);
        for stage in &self.stages {
            if stage.pooled {
                let pool = Pool::new(PoolOp::VOV_STAGE, batch, size, c);
                size = pool.out_size();
                let out = arena.tensor("stage pool", &[batch, size.height, size.width, c]);
                work.push(pool.build(
                    engine,
                    PoolIo {
                        input: &x,
                        output: &out,
                    },
                )?);
                x = out;
            }
            for block in &stage.blocks {
                x = block.build(engine, arena, (batch, size), &x, &mut work)?;
                c = block.out_c;
            }
        }
        Ok((work, FeatureMap::packed(x, size, c)))
    }
}
