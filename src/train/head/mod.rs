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
mod view;

pub use heads::{HeadSet, HeadSetTape};
pub use tensors::head_tensors;
pub use view::{slot, HeadRun, TeacherOutputs, ViewTargets, ViewWeights};

use encoder::{EncoderTape, VocabEncoder};
use losses::SIGMA;
pub use losses::{HEADS, METRICS, SCORE_SHIFT, TRAJECTORY_SHIFT};

use crate::error::Result;
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::kernels::broadcast::Broadcast;
use crate::kernels::loss::{ImitationTargets, ImitationTargetsIo};
use crate::kernels::scoring::{Score, ScoreIo, LOGIT_ROWS};
use crate::kernels::topk::{TopK, TopKIo};
use crate::model::config::ModelConfig;
use crate::train::blocks::{page, Place, TrainLinear};
use crate::train::decoder::{DecoderRows, DecoderTape, TrainDecoderLayer};
use crate::train::layout::ParamLayout;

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
