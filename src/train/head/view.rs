//! One student view through the head: the first stage, its losses (and the soft labels'
//! toward the teacher), the view's own top-k, the refinement with its losses after every
//! layer, and the backward to the backbone's features.

use super::losses::{LossSet, METRICS};
use super::{HeadTrain, Stage1};
use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::gather::{Gather, GatherBackwardIo, GatherIo, Take};
use crate::kernels::matmul::{BiasGrad, ReluBackward};
use crate::kernels::scoring::{ScoreIo, LOGIT_ROWS};
use crate::kernels::topk::{TopK, TopKIo};
use crate::train::blocks::{page, Pages};
use crate::train::decoder::DecoderRows;

/// One view's targets: the labels of every vocabulary entry and the ground-truth plan.
#[derive(Copy, Clone)]
pub struct ViewTargets<'a> {
    /// `[8, batch, n]`: each metric's label for every candidate, in [`HEADS`] order.
    pub labels: &'a GpuTensor,
    /// `[batch, 8, 3]`: the ground truth's 8 poses (x, y, heading).
    pub ground_truth: &'a GpuTensor,
}

/// The teacher's stage-1 outputs for the original view's soft labels.
#[derive(Copy, Clone)]
pub struct TeacherOutputs<'a> {
    /// `[batch, 9, n]` logits.
    pub logits: &'a GpuTensor,
    /// `[batch]` u32: the vocabulary entry the teacher's stage-1 score picks.
    pub plan: &'a GpuTensor,
}

/// How one view's losses count in the step's total.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct ViewWeights {
    /// Scales the first stage's and the refinement's terms (1 for the original view, 1/3 for
    /// each of the three rotated ones, whose terms are averaged).
    pub scale: f32,
}

/// Slots of a view's loss vector.
pub mod slot {
    /// The first stage's loss (scaled by the view's weight).
    pub const FIRST: usize = 0;
    /// The soft labels' loss (the original view only; unwritten for the others).
    pub const SOFT: usize = 1;
    /// Refinement layer `l`'s loss (scaled by the view's weight) is at `REFINE + l`; the
    /// official term sums them in layer order.
    pub const REFINE: usize = 2;
}

/// One view's head, recorded.
pub struct HeadRun {
    /// Forward, losses and their gradients.
    pub forward: Vec<Dispatch>,
    /// The backward: parameter gradients, then `d_features`.
    pub backward: Vec<Dispatch>,
    /// `[batch * tokens, channels]`: the gradient of the backbone's features.
    pub d_features: GpuTensor,
    /// The view's loss terms (see [`slot`]).
    pub losses: GpuTensor,
    /// `[batch, 9, n]`: the stage-1 logits.
    pub logits: GpuTensor,
    /// `[batch, top_k]` u32: the candidates the refinement took.
    pub top_k: GpuTensor,
}

impl HeadTrain {
    /// Records one student view: `features` (`[batch * tokens, channels]`, the backbone's
    /// last stage channels-last), `status` (`[batch, 8]`), its targets, the teacher's outputs
    /// for the soft labels (the original view only), and how its terms count.
    #[allow(clippy::too_many_arguments)]
    pub fn record_view(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        pages: Pages<'_>,
        batch: usize,
        (features, status): (&GpuTensor, &GpuTensor),
        targets: ViewTargets<'_>,
        teacher: Option<TeacherOutputs<'_>>,
        weights: ViewWeights,
    ) -> Result<HeadRun> {
        let cfg = &self.cfg;
        let (d, n, t, k) = (cfg.d_model, cfg.vocab_size, cfg.tokens(), cfg.top_k);
        let channels = self.downscale.in_features;
        let grads = pages.grads;
        let Stage1 {
            forward: mut fwd,
            e1,
            enc_tape,
            tapes,
            status_rep,
            dist,
            logits,
            head_tape,
        } = self.stage1(engine, arena, batch, (features, status))?;

        // Losses of the first stage (and the soft labels'), with the logits' gradients.
        let losses = arena.tensor("view losses", &[slot::REFINE + cfg.refinement_layers]);
        let target_logits = arena.tensor("imitation target logits", &[batch, n]);
        fwd.push(self.imitation_targets(
            engine,
            batch,
            targets.ground_truth,
            None,
            &target_logits,
        )?);
        let d_logits: Vec<GpuTensor> = (0..LOGIT_ROWS)
            .map(|_| arena.tensor("stage-1 d logit", &[batch * n]))
            .collect();
        let first = LossSet {
            batch,
            n,
            logits: &logits,
            labels: targets.labels,
            target_logits: &target_logits,
            indices: None,
            teacher: None,
            scale: weights.scale,
            accumulate: false,
        };
        fwd.extend(first.record(engine, arena, &d_logits, (&losses, slot::FIRST))?);
        if let Some(teacher) = teacher {
            let soft_targets = arena.tensor("soft imitation target logits", &[batch, n]);
            fwd.push(self.imitation_targets(
                engine,
                batch,
                targets.ground_truth,
                Some(teacher.plan),
                &soft_targets,
            )?);
            let soft = LossSet {
                target_logits: &soft_targets,
                teacher: Some(teacher.logits),
                scale: 1.0,
                accumulate: true,
                ..first
            };
            fwd.extend(soft.record(engine, arena, &d_logits, (&losses, slot::SOFT))?);
        }

        // Top-k of the view's own stage-1 score, and what the refinement takes from it.
        let scores = arena.tensor("stage-1 scores", &[batch, n]);
        let score = self.score(batch);
        fwd.push(score.build(
            engine,
            ScoreIo {
                logits: &logits,
                scores: &scores,
            },
        )?);
        let top_k = arena.tensor("top-k candidates", &[batch, k]);
        let top_values = arena.tensor("top-k scores", &[batch, k]);
        let topk = TopK {
            n,
            k,
            batch,
            in_batch: n,
        };
        fwd.push(topk.build(
            engine,
            TopKIo {
                values: &scores,
                indices: &top_k,
                top_values: &top_values,
            },
        )?);
        let gather = Gather {
            rows: k,
            row_len: d,
            src_rows: n,
            batch,
            src_batch: n * d,
        };
        let refine_in = arena.tensor("refinement queries", &[batch * k, d]);
        fwd.push(gather.build(
            engine,
            GatherIo {
                src: &dist,
                indices: &top_k,
                dst: &refine_in,
            },
        )?);
        let refine_labels = arena.tensor("refinement labels", &[METRICS, batch, k]);
        fwd.push(
            Take {
                n,
                k,
                batch,
                heads: METRICS,
            }
            .build(engine, targets.labels, &top_k, &refine_labels)?,
        );
        // Refinement: its own memory, three layers, the heads after each.
        let memory2 = arena.tensor("refinement memory", &[batch * t, d]);
        fwd.push(
            self.refine_downscale
                .forward(engine, batch * t, (features, &memory2), false)?,
        );
        let rrows = DecoderRows {
            batch,
            queries: k,
            tokens: t,
        };
        let mut rtapes = Vec::new();
        let mut x = refine_in.clone();
        for (layer, l) in self.refine_decoder.iter().enumerate() {
            let mut tape = l.forward(engine, arena, rrows, (&x, &memory2))?;
            fwd.append(&mut tape.forward);
            x = tape.output.clone();
            let layer_logits = arena.tensor("refinement logits", &[batch, LOGIT_ROWS, k]);
            let (work, head_tape) =
                self.refine_heads
                    .forward(engine, arena, &x, (batch, k), &layer_logits)?;
            fwd.extend(work);
            let d_layer: Vec<GpuTensor> = (0..LOGIT_ROWS)
                .map(|_| arena.tensor("refinement d logit", &[batch * k]))
                .collect();
            let set = LossSet {
                batch,
                n: k,
                logits: &layer_logits,
                labels: &refine_labels,
                target_logits: &target_logits,
                indices: Some((&top_k, n)),
                teacher: None,
                scale: weights.scale,
                accumulate: false,
            };
            fwd.extend(set.record(engine, arena, &d_layer, (&losses, slot::REFINE + layer))?);
            rtapes.push((tape, head_tape, d_layer));
        }

        // The backward, refinement first.
        let mut bwd = Vec::new();
        let mut d_next: Option<GpuTensor> = None;
        let mut d_memory2: Option<GpuTensor> = None;
        for (l, (tape, head_tape, d_layer)) in self.refine_decoder.iter().zip(&rtapes).rev() {
            let (work, d_out) = self.refine_heads.backward(
                engine,
                arena,
                grads,
                head_tape,
                d_layer,
                d_next.as_ref(),
            )?;
            bwd.extend(work);
            let back = l.backward(engine, arena, grads, tape, &d_out, d_memory2.as_ref())?;
            bwd.extend(back.backward);
            d_next = Some(back.d_input);
            d_memory2 = Some(back.d_memory);
        }
        let d_refine_in =
            d_next.ok_or_else(|| Error::shape("training head", "no refinement layers"))?;
        let d_memory2 =
            d_memory2.ok_or_else(|| Error::shape("training head", "no refinement layers"))?;
        // Stage-1 heads, then the refinement's gradient scattered back onto its candidates.
        let (work, d_dist) = self
            .heads
            .backward(engine, arena, grads, &head_tape, &d_logits, None)?;
        bwd.extend(work);
        bwd.push(gather.build_backward(
            engine,
            GatherBackwardIo {
                d_dst: &d_refine_in,
                indices: &top_k,
                d_src: &d_dist,
            },
        )?);
        // The status encoding: its weights see every candidate's gradient; its input none.
        bwd.extend(self.status.backward(
            engine,
            arena,
            grads,
            batch * n,
            (&status_rep, &d_dist),
            None,
        )?);
        // Stage-1 decoder.
        let mut d_queries = d_dist.clone();
        let mut d_memory: Option<GpuTensor> = None;
        for (l, tape) in self.decoder.iter().zip(&tapes).rev() {
            let back = l.backward(engine, arena, grads, tape, &d_queries, d_memory.as_ref())?;
            bwd.extend(back.backward);
            d_queries = back.d_input;
            d_memory = Some(back.d_memory);
        }
        let d_memory =
            d_memory.ok_or_else(|| Error::shape("training head", "no stage-1 layers"))?;
        // The vocabulary encoding was repeated per item: its gradient sums over them.
        let d_encoded = arena.tensor("d vocabulary encoding", &[n, d]);
        bwd.extend(
            BiasGrad {
                lda: n * d,
                ..BiasGrad::new(batch, n * d)
            }
            .build(engine, &d_queries, &d_encoded)?,
        );
        let (work, d_e2) = self
            .encoder
            .backward(engine, arena, grads, &enc_tape, &d_encoded, n)?;
        bwd.extend(work);
        let d_e1 = arena.tensor(
            "d vocabulary embedding hidden",
            &[n, self.pos_embed0.out_features],
        );
        bwd.extend(self.pos_embed2.backward(
            engine,
            arena,
            grads,
            n,
            (&e1, &d_e2),
            Some((&d_e1, None)),
        )?);
        bwd.push(
            ReluBackward {
                len: n * self.pos_embed0.out_features,
            }
            .build(engine, &e1, &d_e1)?,
        );
        bwd.extend(self.pos_embed0.backward(
            engine,
            arena,
            grads,
            n,
            (&self.vocab_copy, &d_e1),
            None,
        )?);
        // The keyval embedding (repeated per item) and both 1x1 convolutions of the features.
        bwd.extend(
            BiasGrad {
                lda: t * d,
                c_offset: self.keyval.offset,
                accumulate: true,
                ..BiasGrad::new(batch, t * d)
            }
            .build(engine, &d_memory, page(grads, self.keyval.page)?)?,
        );
        let d_features2 = arena.tensor("d features (refinement)", &[batch * t, channels]);
        bwd.extend(self.refine_downscale.backward(
            engine,
            arena,
            grads,
            batch * t,
            (features, &d_memory2),
            Some((&d_features2, None)),
        )?);
        let d_features = arena.tensor("d features", &[batch * t, channels]);
        bwd.extend(self.downscale.backward(
            engine,
            arena,
            grads,
            batch * t,
            (features, &d_memory),
            Some((&d_features, Some(&d_features2))),
        )?);
        Ok(HeadRun {
            forward: fwd,
            backward: bwd,
            d_features,
            losses,
            logits,
            top_k,
        })
    }
}
