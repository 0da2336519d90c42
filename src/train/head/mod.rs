//! Everything after the backbone in training mode, for one view: the keyval memory, the status
//! encoding, the vocabulary encoder, the stage-1 decoder over the whole vocabulary and its nine
//! heads, the top-k of the view's own stage-1 score, the refinement decoder with its heads
//! after every layer, and the official losses with their gradients: the first stage's (BCE per
//! metric and the imitation cross-entropy), the soft labels' toward the teacher, and the
//! refinement's summed over its layers. The backward ends at the gradient of the backbone's
//! features.
mod encoder;
mod heads;
mod losses;
mod tensors;

pub use heads::{HeadSet, HeadSetTape};
pub use tensors::head_tensors;

use encoder::{EncoderTape, VocabEncoder};
use losses::{LossSet, SIGMA};
pub use losses::{HEADS, METRICS, SCORE_SHIFT, TRAJECTORY_SHIFT};

use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::broadcast::Broadcast;
use crate::kernels::gather::{Gather, GatherBackwardIo, GatherIo, Take};
use crate::kernels::loss::{ImitationTargets, ImitationTargetsIo};
use crate::kernels::matmul::{BiasGrad, ReluBackward};
use crate::kernels::scoring::{Score, ScoreIo, LOGIT_ROWS};
use crate::kernels::topk::{TopK, TopKIo};
use crate::model::config::ModelConfig;
use crate::train::blocks::{page, Pages, Place, TrainLinear};
use crate::train::decoder::{DecoderRows, DecoderTape, TrainDecoderLayer};
use crate::train::layout::ParamLayout;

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

/// The head over a layout: every block and where its tensors are.
pub struct HeadTrain {
    cfg: ModelConfig,
    downscale: TrainLinear,
    keyval: Place,
    status: TrainLinear,
    vocab: Place,
    pos_embed0: TrainLinear,
    pos_embed2: TrainLinear,
    encoder: VocabEncoder,
    decoder: Vec<TrainDecoderLayer>,
    heads: HeadSet,
    refine_downscale: TrainLinear,
    refine_decoder: Vec<TrainDecoderLayer>,
    refine_heads: HeadSet,
    /// Per-step copies of the keyval embedding and the vocabulary.
    keyval_copy: GpuTensor,
    vocab_copy: GpuTensor,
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

/// The first stage's forward and what its backward reads.
struct Stage1 {
    forward: Vec<Dispatch>,
    e1: GpuTensor,
    enc_tape: EncoderTape,
    tapes: Vec<DecoderTape>,
    status_rep: GpuTensor,
    dist: GpuTensor,
    logits: GpuTensor,
    head_tape: HeadSetTape,
}

impl HeadTrain {
    /// The head of `cfg` over `layout`, whose backbone gives `channels` per token.
    pub fn new(
        engine: &Engine,
        layout: &ParamLayout,
        cfg: &ModelConfig,
        channels: usize,
    ) -> Result<Self> {
        let (d, ffn, heads) = (cfg.d_model, cfg.d_ffn, cfg.heads);
        let tokens = cfg.tokens();
        let place = |n: &str, shape: &[usize]| Place::of(layout, n, shape);
        let layers = |prefix: &str, count: usize| -> Result<Vec<TrainDecoderLayer>> {
            (0..count)
                .map(|i| {
                    TrainDecoderLayer::load(
                        engine,
                        layout,
                        &format!("{prefix}.layers.{i}"),
                        (d, heads, ffn),
                    )
                })
                .collect()
        };
        let vocab_floats = cfg.vocab_size * cfg.pose_floats();
        Ok(Self {
            cfg: cfg.clone(),
            downscale: TrainLinear::conv1x1(engine, layout, "downscale_layer", (d, channels))?,
            keyval: place("_keyval_embedding.weight", &[tokens, d])?,
            status: TrainLinear::load(engine, layout, "_status_encoding", (d, 8), true)?,
            vocab: place("_trajectory_head.vocab", &[cfg.vocab_size, cfg.poses, 3])?,
            pos_embed0: TrainLinear::load(
                engine,
                layout,
                "_trajectory_head.pos_embed.0",
                (ffn, cfg.pose_floats()),
                true,
            )?,
            pos_embed2: TrainLinear::load(
                engine,
                layout,
                "_trajectory_head.pos_embed.2",
                (d, ffn),
                true,
            )?,
            encoder: VocabEncoder::load(engine, layout, "_trajectory_head.encoder", d, heads)?,
            decoder: layers("_trajectory_head.transformer", cfg.decoder_layers)?,
            heads: HeadSet::load(engine, layout, "_trajectory_head.heads", d, ffn)?,
            refine_downscale: TrainLinear::conv1x1(
                engine,
                layout,
                "_trajectory_offset_head.downscale_layers.0",
                (d, channels),
            )?,
            refine_decoder: layers(
                "_trajectory_offset_head.transformer_blocks.0",
                cfg.refinement_layers,
            )?,
            refine_heads: HeadSet::load(
                engine,
                layout,
                "_trajectory_offset_head.multi_stage_heads.0",
                d,
                ffn,
            )?,
            keyval_copy: engine.tensor("keyval embedding", &[tokens * d])?,
            vocab_copy: engine.tensor("vocabulary", &[vocab_floats])?,
        })
    }

    /// The copies out of the parameter pages; run once per step, after the optimiser.
    pub fn repack(&self, engine: &Engine, params: &[GpuTensor]) -> Result<Vec<Dispatch>> {
        let mut work = Vec::new();
        for l in [
            &self.downscale,
            &self.status,
            &self.pos_embed0,
            &self.pos_embed2,
            &self.refine_downscale,
        ] {
            work.extend(l.repack(engine, params)?);
        }
        work.extend(self.encoder.repack(engine, params)?);
        for l in self.decoder.iter().chain(&self.refine_decoder) {
            work.extend(l.repack(engine, params)?);
        }
        work.extend(self.heads.repack(engine, params)?);
        work.extend(self.refine_heads.repack(engine, params)?);
        let tokens = self.cfg.tokens() * self.cfg.d_model;
        work.push(Broadcast::copy(tokens, self.keyval.offset).build(
            engine,
            page(params, self.keyval.page)?,
            &self.keyval_copy,
        )?);
        let vocab = self.cfg.vocab_size * self.cfg.pose_floats();
        work.push(Broadcast::copy(vocab, self.vocab.offset).build(
            engine,
            page(params, self.vocab.page)?,
            &self.vocab_copy,
        )?);
        Ok(work)
    }

    /// The first stage's forward over `features` and `status`: the logits and what the
    /// backward reads.
    fn stage1(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        batch: usize,
        (features, status): (&GpuTensor, &GpuTensor),
    ) -> Result<Stage1> {
        let mut fwd = Vec::new();
        let (d, n, t) = (self.cfg.d_model, self.cfg.vocab_size, self.cfg.tokens());
        // Memory: downscale + keyval embedding (repeated per item).
        let keyval_rep = arena.tensor("keyval embedding per item", &[batch * t, d]);
        fwd.push(Broadcast::repeat(t * d, batch).build(engine, &self.keyval_copy, &keyval_rep)?);
        let memory = arena.tensor("stage-1 memory", &[batch * t, d]);
        fwd.push(self.downscale.matmul(batch * t).build(
            engine,
            self.downscale.io(features, &memory).addend(&keyval_rep),
        )?);
        // The vocabulary encoding, shared by the batch.
        let e1 = arena.tensor(
            "vocabulary embedding hidden",
            &[n, self.pos_embed0.out_features],
        );
        fwd.push(
            self.pos_embed0
                .forward(engine, n, (&self.vocab_copy, &e1), true)?,
        );
        let e2 = arena.tensor("vocabulary embedding", &[n, d]);
        fwd.push(self.pos_embed2.forward(engine, n, (&e1, &e2), false)?);
        let (enc_work, enc_tape, encoded) = self.encoder.forward(engine, arena, &e2, n)?;
        fwd.extend(enc_work);
        let tgt = arena.tensor("stage-1 queries", &[batch * n, d]);
        fwd.push(Broadcast::repeat(n * d, batch).build(engine, &encoded, &tgt)?);
        // Stage-1 decoder.
        let rows = DecoderRows {
            batch,
            queries: n,
            tokens: t,
        };
        let mut tapes: Vec<DecoderTape> = Vec::new();
        let mut x = tgt.clone();
        for l in &self.decoder {
            let mut tape = l.forward(engine, arena, rows, (&x, &memory))?;
            fwd.append(&mut tape.forward);
            x = tape.output.clone();
            tapes.push(tape);
        }
        // dist_status = decoder output + status encoding (per item, over every candidate).
        let status_rep = arena.tensor("status per candidate", &[batch * n, 8]);
        fwd.push(Broadcast::repeat_rows(batch, 8, n).build(engine, status, &status_rep)?);
        let dist = arena.tensor("stage-1 queries with status", &[batch * n, d]);
        fwd.push(
            self.status
                .matmul(batch * n)
                .build(engine, self.status.io(&status_rep, &dist).addend(&x))?,
        );
        let logits = arena.tensor("stage-1 logits", &[batch, LOGIT_ROWS, n]);
        let (head_work, head_tape) =
            self.heads
                .forward(engine, arena, &dist, (batch, n), &logits)?;
        fwd.extend(head_work);

        Ok(Stage1 {
            forward: fwd,
            e1,
            enc_tape,
            tapes,
            status_rep,
            dist,
            logits,
            head_tape,
        })
    }

    /// Records the teacher's forward of the original view (evaluation mode, first stage only:
    /// the soft labels need its logits and its plan): the dispatches, `[batch, 9, n]` logits and
    /// `[batch]` u32 plans. `params` are the teacher's pages.
    pub fn record_teacher(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        batch: usize,
        (features, status): (&GpuTensor, &GpuTensor),
    ) -> Result<(Vec<Dispatch>, GpuTensor, GpuTensor)> {
        let n = self.cfg.vocab_size;
        let s = self.stage1(engine, arena, batch, (features, status))?;
        let mut work = s.forward;
        let scores = arena.tensor("teacher scores", &[batch, n]);
        work.push(self.score(batch).build(
            engine,
            ScoreIo {
                logits: &s.logits,
                scores: &scores,
            },
        )?);
        let plan = arena.tensor("teacher plan", &[batch]);
        let best = arena.tensor("teacher best score", &[batch]);
        let top1 = TopK {
            n,
            k: 1,
            batch,
            in_batch: n,
        };
        work.push(top1.build(
            engine,
            TopKIo {
                values: &scores,
                indices: &plan,
                top_values: &best,
            },
        )?);
        Ok((work, s.logits, plan))
    }

    fn score(&self, batch: usize) -> Score {
        let n = self.cfg.vocab_size;
        Score {
            n,
            batch,
            in_batch: LOGIT_ROWS * n,
            out_batch: n,
            coefficients: self.cfg.score.coefficients(),
            stable: self.cfg.stable_scores,
        }
    }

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

    fn imitation_targets(
        &self,
        engine: &Engine,
        batch: usize,
        ground_truth: &GpuTensor,
        teacher: Option<&GpuTensor>,
        out: &GpuTensor,
    ) -> Result<Dispatch> {
        ImitationTargets {
            n: self.cfg.vocab_size,
            poses: self.cfg.poses,
            batch,
            sigma: SIGMA,
            shift: TRAJECTORY_SHIFT,
            vocab_offset: 0,
        }
        .build(
            engine,
            ImitationTargetsIo {
                vocab: &self.vocab_copy,
                ground_truth,
                teacher,
                logits: out,
            },
        )
    }
}
