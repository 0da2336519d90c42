//! The planner: everything built once at load, one submit and one small readback per batch.

use std::path::Path;

use crate::augment::rotation::{panorama_layout, window_start};
use crate::error::{Error, Result};
use crate::gpu::{
    encode, Dispatch, Engine, GpuTensor, Lifetime, Precision, Profiler, TensorAllocator, Timing,
};
use crate::kernels::gather::Gather;
use crate::kernels::pool::Pool;
use crate::kernels::preprocess::{Preprocess, Segment, StitchLayout};
use crate::kernels::scoring::score;
use crate::kernels::topk::top_k;
use crate::model::backbone::BackboneBuffers;
use crate::model::config::{ModelConfig, Overrides};
use crate::model::frame::{Candidate, EgoStatus, Frame, FrameImages, Plan};
use crate::model::graph::{resolve_config, Graph};
use crate::model::heads::HeadScratch;
use crate::model::layers::{
    decoder_layer, feed_forward_block, self_attention_block, DecoderScratch, LayerIo,
};
use crate::model::weights::WeightFile;

/// Recorded camera size and the official crops (`[28:-28]`, sides `[:, 416:-416]`).
pub const CAMERA_WIDTH: usize = 1920;
pub const CAMERA_HEIGHT: usize = 1080;
const CROP_TOP: usize = 28;
const SIDE_CROP: usize = 416;

#[derive(Clone, Debug)]
pub struct PlannerOptions {
    /// Frames per submit.
    pub batch: usize,
    /// Compute the input-independent vocabulary branch once at load (default). `false` runs it
    /// in every frame, which exists to verify the cache (batch 1 only).
    pub cache_vocabulary: bool,
    /// Also run the refinement heads on every refinement layer (the official training-time
    /// deep supervision); only the last layer decides. For debugging.
    pub refine_all_layers: bool,
    /// Storage of the GEMM, conv and attention weights (norms, biases and the vocabulary stay
    /// f32); all arithmetic is f32 either way.
    pub precision: Precision,
    pub overrides: Overrides,
}

impl Default for PlannerOptions {
    fn default() -> Self {
        Self {
            batch: 1,
            cache_vocabulary: true,
            refine_all_layers: false,
            precision: Precision::F32,
            overrides: Overrides::default(),
        }
    }
}

/// Intermediate tensors a caller may read after [`Planner::plan`], for debugging and tests.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Intermediate {
    /// Backbone input, `[batch, h, w, 4]`.
    Input,
    /// Pooled backbone features, `[batch, rows, cols, channels]`.
    Features,
    /// Stage-1 memory (keyval embedding added), `[batch, tokens, d]`.
    Memory,
    /// Vocabulary queries after the encoder and layer 0's self-attention block, `[n, d]`.
    VocabQueries,
    /// Stage-1 decoder output plus status, `[batch, n, d]`.
    Decoded,
    /// Stage-1 head logits, `[batch, 9, n]`.
    Logits,
    /// Stage-1 scores, `[batch, n]`.
    Scores,
    /// Refinement head logits, `[batch, 9, k]`.
    RefinementLogits,
    /// Refinement scores, `[batch, k]`.
    RefinementScores,
    /// Refinement head logits after refinement layer `i` (`[batch, 9, k]`); layers before the
    /// last need [`PlannerOptions::refine_all_layers`].
    RefinementLayerLogits(usize),
}

struct Buffers {
    input: GpuTensor,
    backbone: BackboneBuffers,
    pooled: Option<GpuTensor>,
    memory: GpuTensor,
    refine_memory: GpuTensor,
    status: GpuTensor,
    beta: GpuTensor,
    vocab_hidden: GpuTensor,
    vocab_embed: GpuTensor,
    vocab_x1: GpuTensor,
    vocab_encoded: GpuTensor,
    queries: GpuTensor,
    cross_queries: GpuTensor,
    stage1: DecoderScratch,
    layer_out: [GpuTensor; 2],
    decoded: GpuTensor,
    head_scratch: HeadScratch,
    logits: GpuTensor,
    scores: GpuTensor,
    top_idx: GpuTensor,
    top_val: GpuTensor,
    candidates: GpuTensor,
    trajectories: GpuTensor,
    refine: DecoderScratch,
    refine_out: [GpuTensor; 2],
    refine_head_scratch: HeadScratch,
    refine_logits: GpuTensor,
    /// Head logits of the refinement layers before the last (with `refine_all_layers`).
    refine_layer_logits: Vec<GpuTensor>,
    refine_scores: GpuTensor,
    best_idx: GpuTensor,
    best_val: GpuTensor,
    best_traj: GpuTensor,
}

pub struct Planner {
    engine: Engine,
    config: ModelConfig,
    graph: Graph,
    batch: usize,
    bufs: Buffers,
    /// Per-frame vocabulary work when it is not cached.
    vocab_work: Vec<Dispatch>,
    core: Vec<Dispatch>,
    /// The pooled feature map (a backbone buffer when no pooling is needed).
    features: GpuTensor,
    /// Raw input bytes, one buffer per batch slot (eight slots of three cameras would exceed a
    /// storage binding as one buffer).
    camera_pixels: Vec<GpuTensor>,
    camera_pre: Vec<Dispatch>,
    stitched_pixels: Vec<GpuTensor>,
    stitched_pre: Vec<Dispatch>,
    panorama_pixels: Vec<GpuTensor>,
    /// Per slot: the crop-and-shift preprocess (its window moves per frame) and its dispatch.
    panorama_pre: std::sync::Mutex<Vec<Preprocess>>,
    panorama_dispatch: Vec<Dispatch>,
    /// Readback of the selections (top-k, refinement scores, best index, score and trajectory).
    staging: wgpu::Buffer,
    /// Intermediate buffers' bytes, each on its own and as shared by liveness (mirrors apart).
    intermediate_bytes: (u64, u64),
    peak_bytes: u64,
}

/// Labels dispatches `"{stage}/{part}/{kernel}"` (or `"{stage}/{kernel}"`): the profile's keys.
fn staged(stage: &str, work: Vec<Dispatch>) -> Vec<Dispatch> {
    work.into_iter()
        .map(|d| {
            let label = d.label();
            let inner = if label.contains("::") {
                label.split("::").next().unwrap_or("").to_string()
            } else {
                label.to_string()
            };
            d.with_label(format!("{stage}/{inner}"))
        })
        .collect()
}

/// The plan's steps in frame order, for the lifetimes of its intermediates. The vocabulary
/// branch runs once at load (or first in every frame when it is not cached).
mod step {
    pub const VOCAB: u32 = 0;
    pub const BACKBONE: u32 = 1;
    pub const MEMORY: u32 = 2;
    pub const STAGE1: u32 = 3;
    pub const HEADS: u32 = 4;
    pub const SELECT: u32 = 5;
    pub const REFINE: u32 = 6;
}

/// The sizes the plan's buffers derive from.
struct BufferSizes {
    b: usize,
    h: usize,
    w: usize,
    d: usize,
    f: usize,
    n: usize,
    k: usize,
    t: usize,
    pc: usize,
    c: usize,
    feature_hw: (usize, usize),
    head_chunk: usize,
    pos_hidden: usize,
    refine_layer_logits: usize,
}

/// Requests every buffer of the plan with its lifetime. Tensors that [`Intermediate`] exposes,
/// that the host writes or reads back, or that the cached vocabulary branch leaves for every
/// frame live always; scratch lives for the steps that use it.
fn request_buffers(
    alloc: &mut TensorAllocator,
    graph: &Graph,
    cfg: &ModelConfig,
    z: &BufferSizes,
) -> Result<Buffers> {
    use step::*;
    let BufferSizes {
        b,
        h,
        w,
        d,
        f,
        n,
        k,
        t,
        pc,
        c,
        ..
    } = *z;
    let pooling = z.feature_hw != (cfg.anchor_rows, cfg.anchor_cols);
    alloc.live(Lifetime::ALWAYS);
    let input = alloc.tensor("backbone input", &[b, h, w, 4])?;
    let pooled = pooling
        .then(|| alloc.tensor("pooled features", &[b, cfg.anchor_rows, cfg.anchor_cols, c]))
        .transpose()?;
    let memory = alloc.tensor("memory", &[b * t, d])?;
    let status = alloc.tensor("status", &[b, 8])?;
    let queries = alloc.tensor("layer-0 queries", &[n, d])?;
    let cross_queries = alloc.tensor("layer-0 cross queries", &[n, d])?;
    let decoded = alloc.tensor("decoded", &[b * n, d])?;
    let logits = alloc.tensor("logits", &[b, 9, n])?;
    let scores = alloc.tensor("scores", &[b, n])?;
    let top_idx = alloc.tensor("top-k indices", &[b, k])?;
    let top_val = alloc.tensor("top-k scores", &[b, k])?;
    let refine_logits = alloc.tensor("refinement logits", &[b, 9, k])?;
    let refine_layer_logits = (0..z.refine_layer_logits)
        .map(|_| alloc.tensor("refinement layer logits", &[b, 9, k]))
        .collect::<Result<Vec<_>>>()?;
    let refine_scores = alloc.tensor("refinement scores", &[b, k])?;
    let best_idx = alloc.tensor("best", &[b])?;
    let best_val = alloc.tensor("best score", &[b])?;
    let best_traj = alloc.tensor("best trajectory", &[b, pc])?;

    alloc.live(Lifetime::step(VOCAB));
    let vocab_hidden = alloc.tensor("vocabulary hidden", &[n, z.pos_hidden])?;
    let vocab_embed = alloc.tensor("vocabulary embedding", &[n, d])?;
    let vocab_x1 = alloc.tensor("vocabulary encoder x1", &[n, d])?;
    let vocab_encoded = alloc.tensor("vocabulary encoded", &[n, d])?;
    alloc.live(Lifetime::step(BACKBONE));
    // Without pooling the last feature map stays in its ring buffer: read by the memory step
    // and exposed as the features.
    let features = if pooling {
        Lifetime::step(BACKBONE)
    } else {
        Lifetime::ALWAYS
    };
    let backbone = graph.backbone.buffers(alloc, b, h, w, features)?;
    alloc.live(Lifetime::steps(MEMORY, REFINE));
    let refine_memory = alloc.tensor("refinement memory", &[b * t, d])?;
    alloc.live(Lifetime::steps(MEMORY, STAGE1));
    let beta = alloc.tensor("status beta", &[b, d])?;
    // The vocabulary branch's self-attention and stage 1 use the same scratch, and nothing
    // passes through it from one to the other.
    alloc.live(Lifetime::step(VOCAB).and(Lifetime::step(STAGE1)));
    let stage1 = DecoderScratch::new(alloc, b * n, b * t, d, f)?;
    alloc.live(Lifetime::step(STAGE1));
    let layer_out = [
        alloc.tensor("stage-1 a", &[b * n, d])?,
        alloc.tensor("stage-1 b", &[b * n, d])?,
    ];
    alloc.live(Lifetime::step(HEADS));
    let head_scratch = graph.heads.scratch(alloc, z.head_chunk)?;
    alloc.live(Lifetime::steps(SELECT, REFINE));
    let candidates = alloc.tensor("candidates", &[b * k, d])?;
    let trajectories = alloc.tensor("candidate trajectories", &[b * k, pc])?;
    alloc.live(Lifetime::step(REFINE));
    let refine = DecoderScratch::new(alloc, b * k, b * t, d, f)?;
    let refine_out = [
        alloc.tensor("refine a", &[b * k, d])?,
        alloc.tensor("refine b", &[b * k, d])?,
    ];
    let refine_head_scratch = graph.refine_heads.scratch(alloc, k)?;
    Ok(Buffers {
        input,
        backbone,
        pooled,
        memory,
        refine_memory,
        status,
        beta,
        vocab_hidden,
        vocab_embed,
        vocab_x1,
        vocab_encoded,
        queries,
        cross_queries,
        stage1,
        layer_out,
        decoded,
        head_scratch,
        logits,
        scores,
        top_idx,
        top_val,
        candidates,
        trajectories,
        refine,
        refine_out,
        refine_head_scratch,
        refine_logits,
        refine_layer_logits,
        refine_scores,
        best_idx,
        best_val,
        best_traj,
    })
}

impl Planner {
    /// Loads `path` strictly and builds every pipeline, buffer and dispatch.
    pub fn load(engine: &Engine, path: &Path, opts: &PlannerOptions) -> Result<Self> {
        let wf = WeightFile::open(path)?;
        let config = resolve_config(&wf, &opts.overrides)?;
        let allocated_before = engine.bytes_allocated();
        let graph = {
            let _precision = engine.weight_precision_scope(opts.precision);
            Graph::load(engine, &wf, &config)?
        };
        let mut planner = Self::build(engine, config, graph, opts)?;
        // Everything the load created (weights, their mirrors, the shared activation buffers and
        // theirs, staging): the plan frees nothing while it lives, so this is its peak.
        planner.peak_bytes = engine.bytes_allocated() - allocated_before;
        Ok(planner)
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Parameters in the weight file that the model uses.
    pub fn parameter_count(&self) -> usize {
        self.graph.params
    }

    /// GPU memory of every buffer and texture mirror the plan allocated (weights included).
    pub fn gpu_bytes(&self) -> u64 {
        self.peak_bytes
    }

    /// Bytes of the intermediate buffers if each had its own, and as allocated, sharing buffers
    /// between tensors whose lifetimes do not overlap (texture mirrors not included).
    pub fn intermediate_bytes(&self) -> (u64, u64) {
        self.intermediate_bytes
    }

    pub fn dispatch_count(&self) -> usize {
        self.core.len() + self.vocab_work.len() + self.camera_pre.len()
    }

    /// The vocabulary trajectory `i`, `(x, y, heading)` per pose.
    pub fn vocabulary_entry(&self, i: usize) -> Option<Vec<[f32; 3]>> {
        let pc = self.config.poses * 3;
        let row = self.graph.vocab_host.get(i * pc..(i + 1) * pc)?;
        Some(row.chunks(3).map(|c| [c[0], c[1], c[2]]).collect())
    }

    fn build(
        engine: &Engine,
        config: ModelConfig,
        graph: Graph,
        opts: &PlannerOptions,
    ) -> Result<Self> {
        let cfg = &config;
        let b = opts.batch.max(1);
        if !opts.cache_vocabulary && b != 1 {
            return Err(Error::Input(
                "an uncached vocabulary branch needs batch 1".into(),
            ));
        }
        let (h, w) = (cfg.image_height, cfg.image_width);
        let (d, f, n, k, t) = (
            cfg.d_model,
            cfg.d_ffn,
            cfg.vocab_size,
            cfg.top_k,
            cfg.tokens(),
        );
        let pc = cfg.poses * 3;
        if !pc.is_multiple_of(4) {
            return Err(Error::Input(format!(
                "{} poses x 3 must be a multiple of 4",
                cfg.poses
            )));
        }
        let c = graph.backbone.out_channels;
        let (fh, fw) = graph.backbone.output_hw(h, w);
        let head_chunk = graph.heads.chunk_rows(engine, n);
        let pos_hidden = graph.pos_embed0.out_features;
        let sizes = BufferSizes {
            b,
            h,
            w,
            d,
            f,
            n,
            k,
            t,
            pc,
            c,
            feature_hw: (fh, fw),
            head_chunk,
            pos_hidden,
            refine_layer_logits: if opts.refine_all_layers {
                graph.refine_decoder.len() - 1
            } else {
                0
            },
        };
        let mut alloc = TensorAllocator::recording(engine);
        drop(request_buffers(&mut alloc, &graph, cfg, &sizes)?);
        let (separate, shared) = alloc.footprint();
        let mut alloc = alloc.pack()?;
        let bufs = request_buffers(&mut alloc, &graph, cfg, &sizes)?;
        let eps = cfg.layer_norm_eps;
        let heads = cfg.heads;

        // Vocabulary branch: input-independent.
        let mut vocab_work = staged(
            "vocab_embedding",
            vec![
                graph
                    .pos_embed0
                    .apply(engine, n, &graph.vocab, &bufs.vocab_hidden, true)?,
                graph
                    .pos_embed2
                    .apply(engine, n, &bufs.vocab_hidden, &bufs.vocab_embed, false)?,
            ],
        );
        let e = &graph.encoder;
        let mut enc = self_attention_block(
            engine,
            &e.qkv,
            &e.out,
            &e.norm1,
            &bufs.stage1,
            1,
            n,
            heads,
            eps,
            &bufs.vocab_embed,
            &bufs.vocab_x1,
        )?;
        enc.extend(feed_forward_block(
            engine,
            &e.linear1,
            &e.linear2,
            &e.norm3,
            &bufs.stage1,
            n,
            eps,
            &bufs.vocab_x1,
            &bufs.vocab_encoded,
            None,
        )?);
        vocab_work.extend(staged("vocab_encoder", enc));
        let l0 = &graph.decoder[0];
        let mut sa0 = self_attention_block(
            engine,
            &l0.self_qkv,
            &l0.self_out,
            &l0.norm1,
            &bufs.stage1,
            1,
            n,
            heads,
            eps,
            &bufs.vocab_encoded,
            &bufs.queries,
        )?;
        sa0.push(
            l0.cross_q
                .apply(engine, n, &bufs.queries, &bufs.cross_queries, false)?,
        );
        vocab_work.extend(staged("stage1.layer0/self_attention", sa0));
        if opts.cache_vocabulary {
            engine.run(&vocab_work.iter().collect::<Vec<_>>())?;
            vocab_work.clear();
        }

        // Per frame: backbone and memories.
        let mut core = Vec::new();
        let (bb, feat) = graph
            .backbone
            .build(engine, &bufs.backbone, b, h, w, &bufs.input)?;
        core.extend(staged("backbone", bb));
        let patch = match &bufs.pooled {
            Some(p) => {
                let pool = Pool::AdaptiveAvg {
                    out_h: cfg.anchor_rows,
                    out_w: cfg.anchor_cols,
                };
                core.extend(staged(
                    "backbone",
                    vec![pool.build(engine, b, fh, fw, c, feat, p)?],
                ));
                p
            }
            None => feat,
        };
        let features = patch.clone();
        core.extend(staged(
            "memory",
            vec![
                graph
                    .downscale
                    .product(t)
                    .batched(b, t * c, 0, t * d)
                    .build_with_addend(
                        engine,
                        patch,
                        &graph.downscale.weight,
                        graph.downscale.bias.as_ref(),
                        Some((&graph.keyval, 0)),
                        &bufs.memory,
                    )?,
                graph
                    .refine_downscale
                    .apply(engine, b * t, patch, &bufs.refine_memory, false)?,
                graph
                    .status
                    .apply(engine, b, &bufs.status, &bufs.beta, false)?,
            ],
        ));

        // Stage-1 decoder over all n queries.
        let layers = graph.decoder.len();
        for (i, layer) in graph.decoder.iter().enumerate() {
            let input = if i == 0 {
                &bufs.queries
            } else {
                &bufs.layer_out[(i - 1) % 2]
            };
            let output = if i + 1 == layers {
                &bufs.decoded
            } else {
                &bufs.layer_out[i % 2]
            };
            let io = LayerIo {
                batch: b,
                queries: n,
                tokens: t,
                heads,
                eps,
                input,
                memory: &bufs.memory,
                output,
                cached_self: (i == 0).then_some((&bufs.queries, &bufs.cross_queries)),
                norm3_beta: (i + 1 == layers).then_some(&bufs.beta),
            };
            core.extend(staged(
                &format!("stage1.layer{i}"),
                decoder_layer(engine, layer, &bufs.stage1, &io)?,
            ));
        }
        core.extend(staged(
            "stage1.heads",
            graph.heads.build(
                engine,
                &bufs.head_scratch,
                b,
                n,
                head_chunk,
                &bufs.decoded,
                &bufs.logits,
            )?,
        ));
        core.extend(staged(
            "stage1.score",
            vec![score(
                engine,
                n,
                b,
                &bufs.logits,
                9 * n,
                &bufs.scores,
                n,
                &cfg.score,
                cfg.log_mode(),
            )?],
        ));
        core.extend(staged(
            "topk",
            vec![
                top_k(
                    engine,
                    n,
                    k,
                    b,
                    &bufs.scores,
                    n,
                    &bufs.top_idx,
                    &bufs.top_val,
                )?,
                Gather {
                    rows: k,
                    row_len: d,
                    src_rows: n,
                    batch: b,
                    src_batch: n * d,
                }
                .build(engine, &bufs.decoded, &bufs.top_idx, &bufs.candidates)?,
                Gather {
                    rows: k,
                    row_len: pc,
                    src_rows: n,
                    batch: b,
                    src_batch: 0,
                }
                .build(engine, &graph.vocab, &bufs.top_idx, &bufs.trajectories)?,
            ],
        ));

        // Refinement over the k candidates.
        let rlayers = graph.refine_decoder.len();
        for (i, layer) in graph.refine_decoder.iter().enumerate() {
            let input = if i == 0 {
                &bufs.candidates
            } else {
                &bufs.refine_out[(i - 1) % 2]
            };
            let io = LayerIo {
                batch: b,
                queries: k,
                tokens: t,
                heads,
                eps,
                input,
                memory: &bufs.refine_memory,
                output: &bufs.refine_out[i % 2],
                cached_self: None,
                norm3_beta: None,
            };
            core.extend(staged(
                &format!("refine.layer{i}"),
                decoder_layer(engine, layer, &bufs.refine, &io)?,
            ));
            if let Some(logits) = bufs.refine_layer_logits.get(i) {
                let heads = graph.refine_heads.build(
                    engine,
                    &bufs.refine_head_scratch,
                    b,
                    k,
                    k,
                    &bufs.refine_out[i % 2],
                    logits,
                )?;
                core.extend(staged(&format!("refine.layer{i}.heads"), heads));
            }
        }
        let refined = &bufs.refine_out[(rlayers - 1) % 2];
        core.extend(staged(
            "refine.heads",
            graph.refine_heads.build(
                engine,
                &bufs.refine_head_scratch,
                b,
                k,
                k,
                refined,
                &bufs.refine_logits,
            )?,
        ));
        core.extend(staged(
            "refine.score",
            vec![
                score(
                    engine,
                    k,
                    b,
                    &bufs.refine_logits,
                    9 * k,
                    &bufs.refine_scores,
                    k,
                    &cfg.score,
                    cfg.log_mode(),
                )?,
                top_k(
                    engine,
                    k,
                    1,
                    b,
                    &bufs.refine_scores,
                    k,
                    &bufs.best_idx,
                    &bufs.best_val,
                )?,
                Gather {
                    rows: 1,
                    row_len: pc,
                    src_rows: k,
                    batch: b,
                    src_batch: k * pc,
                }
                .build(
                    engine,
                    &bufs.trajectories,
                    &bufs.best_idx,
                    &bufs.best_traj,
                )?,
            ],
        ));

        // Inputs: per-slot preprocessing for camera frames and for stitched frames.
        let cam_bytes = CAMERA_WIDTH * CAMERA_HEIGHT * 3;
        let stitched_bytes = w * h * 3;
        let per_slot = |label: &str, words: usize| -> Result<Vec<GpuTensor>> {
            (0..b).map(|_| engine.tensor(label, &[words])).collect()
        };
        let camera_pixels = per_slot("camera pixels", 3 * cam_bytes / 4)?;
        let stitched_pixels = per_slot("stitched pixels", stitched_bytes.div_ceil(4))?;
        let panorama_pixels = per_slot("panorama pixels", 5 * cam_bytes / 4)?;
        let mut camera_pre = Vec::with_capacity(b);
        let mut stitched_pre = Vec::with_capacity(b);
        let mut panorama_pre = Vec::with_capacity(b);
        let mut panorama_dispatch = Vec::with_capacity(b);
        for slot in 0..b {
            let pano = Preprocess::new(engine, panorama_layout(0, 0.0)?, w, h)?;
            panorama_dispatch.push(
                pano.build(engine, &panorama_pixels[slot], &bufs.input, slot * h * w)?
                    .with_label("preprocess/panorama"),
            );
            panorama_pre.push(pano);
            let side = |i: usize| Segment {
                byte_offset: i * cam_bytes,
                image_width: CAMERA_WIDTH,
                crop_x0: SIDE_CROP,
                width: CAMERA_WIDTH - 2 * SIDE_CROP,
            };
            let front = Segment {
                byte_offset: cam_bytes,
                image_width: CAMERA_WIDTH,
                crop_x0: 0,
                width: CAMERA_WIDTH,
            };
            let layout = StitchLayout::new(
                vec![side(0), front, side(2)],
                CROP_TOP,
                CAMERA_HEIGHT - 2 * CROP_TOP,
            );
            let pre = Preprocess::new(engine, layout, w, h)?;
            camera_pre.push(
                pre.build(engine, &camera_pixels[slot], &bufs.input, slot * h * w)?
                    .with_label("preprocess/cameras"),
            );
            let plain = StitchLayout::new(
                vec![Segment {
                    byte_offset: 0,
                    image_width: w,
                    crop_x0: 0,
                    width: w,
                }],
                0,
                h,
            );
            let pre = Preprocess::new(engine, plain, w, h)?;
            stitched_pre.push(
                pre.build(engine, &stitched_pixels[slot], &bufs.input, slot * h * w)?
                    .with_label("preprocess/stitched"),
            );
        }

        Ok(Self {
            engine: engine.clone(),
            config,
            graph,
            batch: b,
            bufs,
            vocab_work,
            core,
            features,
            camera_pixels,
            camera_pre,
            stitched_pixels,
            stitched_pre,
            panorama_pixels,
            panorama_pre: std::sync::Mutex::new(panorama_pre),
            panorama_dispatch,
            staging: engine.staging((b * (3 * k + 2 + pc) * 4) as u64),
            intermediate_bytes: (separate, shared),
            // Set by `load`, which sees every allocation.
            peak_bytes: 0,
        })
    }

    /// Checks one frame against what the planner can take.
    pub fn validate(&self, frame: &Frame) -> Result<()> {
        frame.status.validate()?;
        match &frame.images {
            FrameImages::Cameras { left, front, right } => {
                for (name, img) in [("CAM_L0", left), ("CAM_F0", front), ("CAM_R0", right)] {
                    if (img.width, img.height) != (CAMERA_WIDTH, CAMERA_HEIGHT)
                        || img.data.len() != CAMERA_WIDTH * CAMERA_HEIGHT * 3
                    {
                        return Err(Error::Input(format!(
                            "{name} is {}x{}; the official crop needs {CAMERA_WIDTH}x{CAMERA_HEIGHT} RGB",
                            img.width, img.height
                        )));
                    }
                }
            }
            FrameImages::Stitched(img) => {
                let (w, h) = (self.config.image_width, self.config.image_height);
                if (img.width, img.height) != (w, h) || img.data.len() != w * h * 3 {
                    return Err(Error::Input(format!(
                        "stitched image is {}x{}; the model takes {w}x{h} RGB",
                        img.width, img.height
                    )));
                }
            }
            FrameImages::Panorama { cameras, angle_deg } => {
                let names = ["CAM_L1", "CAM_L0", "CAM_F0", "CAM_R0", "CAM_R1"];
                for (name, img) in names.iter().zip(cameras.iter()) {
                    if (img.width, img.height) != (CAMERA_WIDTH, CAMERA_HEIGHT)
                        || img.data.len() != CAMERA_WIDTH * CAMERA_HEIGHT * 3
                    {
                        return Err(Error::Input(format!(
                            "{name} is {}x{}; the panorama needs {CAMERA_WIDTH}x{CAMERA_HEIGHT} RGB",
                            img.width, img.height
                        )));
                    }
                }
                window_start(*angle_deg)?;
            }
        }
        Ok(())
    }

    /// Plans every frame; the first invalid frame is an error naming it.
    pub fn plan(&self, frames: &[Frame]) -> Result<Vec<Plan>> {
        for (i, f) in frames.iter().enumerate() {
            self.validate(f)
                .map_err(|e| Error::Input(format!("frame {i}: {e}")))?;
        }
        let mut out = Vec::with_capacity(frames.len());
        for chunk in chunks_by_kind(frames, self.batch) {
            out.extend(self.run_chunk(chunk, None)?);
        }
        Ok(out)
    }

    /// Plans every valid frame; invalid ones get their own error and do not affect the others.
    pub fn plan_each(&self, frames: &[Frame]) -> Vec<Result<Plan>> {
        let checked: Vec<Result<()>> = frames.iter().map(|f| self.validate(f)).collect();
        let valid: Vec<Frame> = frames
            .iter()
            .zip(&checked)
            .filter(|(_, c)| c.is_ok())
            .map(|(f, _)| f.clone())
            .collect();
        let mut plans = match self.plan(&valid) {
            Ok(p) => p.into_iter().map(Ok).collect::<Vec<_>>().into_iter(),
            Err(e) => {
                let msg = e.to_string();
                (0..valid.len())
                    .map(|_| Err(Error::Input(msg.clone())))
                    .collect::<Vec<_>>()
                    .into_iter()
            }
        };
        checked
            .into_iter()
            .map(|c| match c {
                Ok(()) => plans
                    .next()
                    .unwrap_or_else(|| Err(Error::Input("missing plan".into()))),
                Err(e) => Err(e),
            })
            .collect()
    }

    /// Plans up to one batch of frames with GPU timestamps around every dispatch.
    pub fn plan_profiled(&self, frames: &[Frame]) -> Result<(Vec<Plan>, Vec<Timing>)> {
        for (i, f) in frames.iter().enumerate() {
            self.validate(f)
                .map_err(|e| Error::Input(format!("frame {i}: {e}")))?;
        }
        let chunk = frames.get(..self.batch.min(frames.len())).unwrap_or(&[]);
        let mut prof = Profiler::new(&self.engine, (self.dispatch_count() + self.batch) as u32)
            .ok_or_else(|| Error::Input("the adapter has no timestamp queries".into()))?;
        let plans = self.run_chunk(chunk, Some(&mut prof))?;
        let timings = prof.finish(&self.engine)?;
        Ok((plans, timings))
    }

    /// Plans frames whose backbone input already lives on the GPU: `input` is
    /// `[n, image_height, image_width, 4]` f32, channels-last RGB in [0, 1] with a zero fourth
    /// channel (what the preprocess kernel writes), for example produced by the application's
    /// own shaders on the same device. It is copied into the planner's input on the GPU.
    pub fn plan_gpu_input(&self, input: &GpuTensor, statuses: &[EgoStatus]) -> Result<Vec<Plan>> {
        let (h, w) = (self.config.image_height, self.config.image_width);
        let n = statuses.len();
        if input.shape() != [n, h, w, 4] {
            return Err(Error::Input(format!(
                "GPU input has shape {:?}; expected [{n}, {h}, {w}, 4] for {n} status entries",
                input.shape()
            )));
        }
        for s in statuses {
            s.validate()?;
        }
        let frame_bytes = (h * w * 4 * 4) as u64;
        let mut out = Vec::with_capacity(n);
        for (c, chunk) in statuses.chunks(self.batch).enumerate() {
            let first = (c * self.batch) as u64;
            let copy = (first * frame_bytes, chunk.len() as u64 * frame_bytes);
            out.extend(self.run(Source::Gpu(input.buffer(), copy), chunk, None)?);
        }
        Ok(out)
    }

    fn run_chunk(&self, frames: &[Frame], profiler: Option<&mut Profiler>) -> Result<Vec<Plan>> {
        let Some(first) = frames.first() else {
            return Ok(Vec::new());
        };
        let statuses: Vec<_> = frames.iter().map(|f| f.status).collect();
        self.run(
            Source::Frames(frames, InputKind::of(&first.images)),
            &statuses,
            profiler,
        )
    }

    fn run(
        &self,
        source: Source<'_>,
        statuses: &[EgoStatus],
        profiler: Option<&mut Profiler>,
    ) -> Result<Vec<Plan>> {
        let mut status = vec![0.0f32; self.batch * 8];
        for (slot, s) in statuses.iter().enumerate() {
            status[slot * 8..slot * 8 + 8].copy_from_slice(&s.to_features());
        }
        let frames = match source {
            Source::Frames(frames, _) => frames,
            Source::Gpu(..) => &[],
        };
        for (slot, frame) in frames.iter().enumerate() {
            match &frame.images {
                FrameImages::Cameras { left, front, right } => {
                    let cam = (CAMERA_WIDTH * CAMERA_HEIGHT * 3) as u64;
                    for (i, img) in [left, front, right].into_iter().enumerate() {
                        self.engine
                            .write(&self.camera_pixels[slot], i as u64 * cam, &img.data);
                    }
                }
                FrameImages::Stitched(img) => {
                    self.engine.write(&self.stitched_pixels[slot], 0, &img.data);
                }
                FrameImages::Panorama { cameras, angle_deg } => {
                    let cam = (CAMERA_WIDTH * CAMERA_HEIGHT * 3) as u64;
                    for (i, img) in cameras.iter().enumerate() {
                        self.engine
                            .write(&self.panorama_pixels[slot], i as u64 * cam, &img.data);
                    }
                    let (h, w) = (self.config.image_height, self.config.image_width);
                    let mut pre = self.panorama_pre.lock().unwrap_or_else(|p| p.into_inner());
                    pre[slot].shift(
                        &self.engine,
                        &self.panorama_dispatch[slot],
                        window_start(*angle_deg)?,
                        slot * h * w,
                    )?;
                }
            }
        }
        self.engine
            .write(&self.bufs.status, 0, bytemuck::cast_slice(&status));
        let mut encoder = self
            .engine
            .device()
            .create_command_encoder(&Default::default());
        let pre: &[Dispatch] = match source {
            Source::Frames(frames, InputKind::Cameras) => &self.camera_pre[..frames.len()],
            Source::Frames(frames, InputKind::Stitched) => &self.stitched_pre[..frames.len()],
            Source::Frames(frames, InputKind::Panorama) => &self.panorama_dispatch[..frames.len()],
            Source::Gpu(buffer, (offset, size)) => {
                encoder.copy_buffer_to_buffer(buffer, offset, self.bufs.input.buffer(), 0, size);
                &[]
            }
        };
        let work = pre.iter().chain(&self.vocab_work).chain(&self.core);
        encode(&mut encoder, work, profiler);
        let b = self.batch as u64;
        let k = self.config.top_k as u64;
        let pc = (self.config.poses * 3) as u64;
        let mut at = 0u64;
        for (t, words) in [
            (&self.bufs.top_idx, b * k),
            (&self.bufs.top_val, b * k),
            (&self.bufs.refine_scores, b * k),
            (&self.bufs.best_idx, b),
            (&self.bufs.best_val, b),
            (&self.bufs.best_traj, b * pc),
        ] {
            encoder.copy_buffer_to_buffer(t.buffer(), 0, &self.staging, at * 4, words * 4);
            at += words;
        }
        self.engine.queue().submit([encoder.finish()]);
        let bytes = self.engine.map_staging(&self.staging, at * 4)?;
        let words: Vec<u32> = bytemuck::pod_collect_to_vec(&bytes);
        let (bu, ku, pcu) = (b as usize, k as usize, pc as usize);
        let f32s = |range: std::ops::Range<usize>| -> Vec<f32> {
            words[range].iter().map(|&w| f32::from_bits(w)).collect()
        };
        let top_idx = &words[..bu * ku];
        let top_val = f32s(bu * ku..2 * bu * ku);
        let refine = f32s(2 * bu * ku..3 * bu * ku);
        let best = &words[3 * bu * ku..3 * bu * ku + bu];
        let best_val = f32s(3 * bu * ku + bu..3 * bu * ku + 2 * bu);
        let traj = f32s(3 * bu * ku + 2 * bu..3 * bu * ku + 2 * bu + bu * pcu);
        Ok((0..statuses.len())
            .map(|s| {
                let j = (best[s] as usize).min(ku - 1);
                Plan {
                    vocab_index: top_idx[s * ku + j] as usize,
                    score: best_val[s],
                    trajectory: traj[s * pcu..(s + 1) * pcu]
                        .chunks(3)
                        .map(|c| [c[0], c[1], c[2]])
                        .collect(),
                    top_k: (0..ku)
                        .map(|i| Candidate {
                            vocab_index: top_idx[s * ku + i] as usize,
                            stage1_score: top_val[s * ku + i],
                            refinement_score: refine[s * ku + i],
                        })
                        .collect(),
                }
            })
            .collect())
    }

    /// Reads an intermediate tensor of the last planned batch.
    pub fn read_intermediate(&self, what: Intermediate) -> Result<Vec<f32>> {
        let b = &self.bufs;
        let t = match what {
            Intermediate::Input => &b.input,
            Intermediate::Features => {
                let (h, w) = (self.config.anchor_rows, self.config.anchor_cols);
                let len = self.batch * h * w * self.graph.backbone.out_channels;
                let bytes = self
                    .engine
                    .read_bytes(self.features.buffer(), 0, (len * 4) as u64)?;
                return Ok(bytemuck::pod_collect_to_vec(&bytes));
            }
            Intermediate::Memory => &b.memory,
            Intermediate::VocabQueries => &b.queries,
            Intermediate::Decoded => &b.decoded,
            Intermediate::Logits => &b.logits,
            Intermediate::Scores => &b.scores,
            Intermediate::RefinementLogits => &b.refine_logits,
            Intermediate::RefinementScores => &b.refine_scores,
            Intermediate::RefinementLayerLogits(i) if i + 1 == self.graph.refine_decoder.len() => {
                &b.refine_logits
            }
            Intermediate::RefinementLayerLogits(i) => b.refine_layer_logits.get(i).ok_or_else(|| {
                Error::Input(format!(
                    "refinement layer {i} logits need PlannerOptions::refine_all_layers (and i < {})",
                    self.graph.refine_decoder.len()
                ))
            })?,
        };
        self.engine.read_f32(t)
    }
}

/// Where a batch's images come from.
#[derive(Copy, Clone)]
enum Source<'a> {
    /// Host frames, all of one kind.
    Frames(&'a [Frame], InputKind),
    /// A GPU buffer holding the backbone input: `(byte offset, byte count)` to copy.
    Gpu(&'a wgpu::Buffer, (u64, u64)),
}

#[derive(Copy, Clone, PartialEq, Eq)]
enum InputKind {
    Cameras,
    Stitched,
    Panorama,
}

impl InputKind {
    fn of(images: &FrameImages) -> Self {
        match images {
            FrameImages::Cameras { .. } => Self::Cameras,
            FrameImages::Stitched(_) => Self::Stitched,
            FrameImages::Panorama { .. } => Self::Panorama,
        }
    }
}

/// Consecutive frames of the same input kind, at most `batch` at a time.
fn chunks_by_kind(frames: &[Frame], batch: usize) -> Vec<&[Frame]> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < frames.len() {
        let kind = std::mem::discriminant(&frames[start].images);
        let mut end = start + 1;
        while end < frames.len()
            && end - start < batch
            && std::mem::discriminant(&frames[end].images) == kind
        {
            end += 1;
        }
        out.push(&frames[start..end]);
        start = end;
    }
    out
}
