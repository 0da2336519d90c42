//! The nine metric heads of a stage in training mode: their logits into the scoring kernel's
//! `[batch, 9, n]` layout, and their backward to the heads' input.

use super::losses::HEADS;
use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::matmul::ReluBackward;
use crate::kernels::scoring::LOGIT_ROWS;
use crate::train::blocks::TrainLinear;
use crate::train::layout::ParamLayout;
/// One metric head: Linear, ReLU, Linear to one logit (the imitation head has a second hidden
/// layer).
struct MetricHead {
    layers: Vec<TrainLinear>,
}

/// The nine heads of a stage.
pub struct HeadSet {
    heads: Vec<MetricHead>,
}

/// A head set's hidden activations, kept for its backward.
pub struct HeadSetTape {
    input: GpuTensor,
    hidden: Vec<Vec<GpuTensor>>,
    batch: usize,
    n: usize,
}

impl HeadSet {
    /// The heads at `prefix` (`_trajectory_head.heads`), `d` wide with `ffn` hidden units.
    pub fn load(
        engine: &Engine,
        layout: &ParamLayout,
        prefix: &str,
        d: usize,
        ffn: usize,
    ) -> Result<Self> {
        let heads = HEADS
            .iter()
            .map(|name| {
                let shapes: &[(usize, usize)] = if *name == "imi" {
                    &[(ffn, d), (ffn, ffn), (1, ffn)]
                } else {
                    &[(ffn, d), (1, ffn)]
                };
                let layers = shapes
                    .iter()
                    .enumerate()
                    .map(|(i, &shape)| {
                        TrainLinear::load(
                            engine,
                            layout,
                            &format!("{prefix}.{name}.{}", 2 * i),
                            shape,
                            true,
                        )
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(MetricHead { layers })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { heads })
    }

    fn linears(&self) -> impl Iterator<Item = &TrainLinear> {
        self.heads.iter().flat_map(|h| h.layers.iter())
    }

    /// The copies out of the parameter pages.
    pub fn repack(&self, engine: &Engine, params: &[GpuTensor]) -> Result<Vec<Dispatch>> {
        let mut work = Vec::new();
        for l in self.linears() {
            work.extend(l.repack(engine, params)?);
        }
        Ok(work)
    }

    /// The logits of `x` (`[batch * n, d]`) into `logits`, `[batch, 9, n]` (the scoring
    /// kernel's layout).
    pub fn forward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        x: &GpuTensor,
        (batch, n): (usize, usize),
        logits: &GpuTensor,
    ) -> Result<(Vec<Dispatch>, HeadSetTape)> {
        let rows = batch * n;
        let mut work = Vec::new();
        let mut hidden = Vec::new();
        for (h, head) in self.heads.iter().enumerate() {
            let mut input = x.clone();
            let mut kept = Vec::new();
            let (last, inner) = head
                .layers
                .split_last()
                .ok_or_else(|| Error::shape("training heads", "a head without layers"))?;
            for layer in inner {
                let out = arena.tensor("head hidden", &[rows, layer.out_features]);
                work.push(layer.forward(engine, rows, (&input, &out), true)?);
                kept.push(out.clone());
                input = out;
            }
            let ffn = last.in_features;
            work.push(
                last.matmul(n)
                    .batched(batch, n * ffn, 0, LOGIT_ROWS * n)
                    .c_view(1, h * n)
                    .build(engine, last.io(&input, logits))?,
            );
            hidden.push(kept);
        }
        Ok((
            work,
            HeadSetTape {
                input: x.clone(),
                hidden,
                batch,
                n,
            },
        ))
    }

    /// The backward from each head's logit gradient (`d_logits[h]`, `[batch * n]`): adds every
    /// parameter's gradient and returns the gradient of the heads' input, plus `addend`.
    pub fn backward(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        grads: &[GpuTensor],
        tape: &HeadSetTape,
        d_logits: &[GpuTensor],
        addend: Option<&GpuTensor>,
    ) -> Result<(Vec<Dispatch>, GpuTensor)> {
        let rows = tape.batch * tape.n;
        let mut work = Vec::new();
        let mut d_input: Option<GpuTensor> = addend.cloned();
        for ((head, hidden), d_logit) in self.heads.iter().zip(&tape.hidden).zip(d_logits) {
            let mut d = d_logit.clone();
            for (i, layer) in head.layers.iter().enumerate().rev() {
                let x = if i == 0 { &tape.input } else { &hidden[i - 1] };
                let d_x = arena.tensor("head d input", &[rows, layer.in_features]);
                let addend = if i == 0 { d_input.as_ref() } else { None };
                work.extend(layer.backward(
                    engine,
                    arena,
                    grads,
                    rows,
                    (x, &d),
                    Some((&d_x, addend)),
                )?);
                if i > 0 {
                    work.push(
                        ReluBackward {
                            len: rows * layer.in_features,
                        }
                        .build(engine, x, &d_x)?,
                    );
                } else {
                    d_input = Some(d_x.clone());
                }
                d = d_x;
            }
        }
        let d_input = d_input.ok_or_else(|| Error::shape("training heads", "no heads"))?;
        Ok((work, d_input))
    }
}
