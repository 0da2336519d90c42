//! The planner: everything built once at load, one submit and one small readback per batch.
//!
//! A frame's data path, one module per stage: `inputs` (uploads, preprocessing, status) →
//! `features` (backbone, pooling, memory tokens) → `stage1` (the decoder over the cached
//! `vocabulary` queries) → `select` (heads, score, top-k, gathers) → `refine`
//! (refinement decoder, heads, argmax) → `output`, `readback`. `build` assembles them and lets the
//! memory planner derive which intermediates share buffers.
#![deny(missing_docs)]

mod build;
mod features;
mod inputs;
mod output;
mod readback;
mod refine;
mod run;
mod select;
mod stage1;
mod vocabulary;

use std::path::Path;

use crate::error::{Error, Result};
use crate::gpu::Timing;
use crate::gpu::{
    Arena, AutotuneMode, Dispatch, Engine, GpuTensor, LoadStep, MemoryPlan, Precision, Profiler,
    Schedule,
};
use crate::kernels::scoring::{Score, ScoreIo};
use crate::model::config::{resolve_config, ModelConfig, Overrides};
use crate::model::frame::{EgoStatus, Frame, Plan, StatusCheck};
use crate::model::graph::{parameter_count, Graph};
use crate::model::heads::Head;
use crate::model::weights::{Loader, WeightFile};
use run::Source;

pub use output::PlanLayout;
pub use readback::IN_FLIGHT;
pub use run::{PendingPlans, RecordedPlans, TextureFrame};

/// The most frames one submit may plan; the adapter's binding limits usually allow far fewer
/// (lavapipe: 63 demo frames), and the load says how many.
pub const MAX_BATCH: usize = 4096;

/// How to load a [`Planner`].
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
    /// Configuration values that replace the weight file's.
    pub overrides: Overrides,
    /// The ego status checks a frame must pass.
    pub status_check: StatusCheck,
}

impl Default for PlannerOptions {
    fn default() -> Self {
        Self {
            batch: 1,
            cache_vocabulary: true,
            refine_all_layers: false,
            precision: Precision::F32,
            overrides: Overrides::default(),
            status_check: StatusCheck::default(),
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

/// What the stages build from: the device, the model, the batch, and the memory planner that
/// hands out their intermediates.
struct Ctx<'a> {
    engine: &'a Engine,
    cfg: &'a ModelConfig,
    graph: &'a Graph,
    batch: usize,
    arena: Arena,
    /// Only recording the dispatches, to see whether a batch fits: nothing is allocated.
    dry: bool,
}

impl Ctx<'_> {
    /// The combined score of `n` candidates per frame from their `[batch, 9, n]` logits.
    fn score(&self, n: usize, logits: &GpuTensor, scores: &GpuTensor) -> Result<Dispatch> {
        Score {
            n,
            batch: self.batch,
            in_batch: Head::COUNT * n,
            out_batch: n,
            coefficients: self.cfg.score.coefficients(),
            stable: self.cfg.stable_scores,
        }
        .build(self.engine, ScoreIo { logits, scores })
    }
}

/// A DriveSuprim model loaded onto an [`Engine`], with every pipeline, buffer and dispatch of a
/// batch built: planning records those dispatches and reads the plans back. `Send + Sync`; see
/// [`Planner::record`] for what concurrent use guarantees.
pub struct Planner {
    engine: Engine,
    config: ModelConfig,
    graph: Graph,
    batch: usize,
    plan: build::Built,
    parameters: usize,
    peak_bytes: u64,
    status_check: StatusCheck,
}

/// Where the engine measures kernel choices and has none for some of this plan's shapes, times
/// the candidates for those (see [`crate::gpu::autotune`]); returns the bytes its scratch took.
fn measure_tiles(
    engine: &Engine,
    config: &ModelConfig,
    graph: &Graph,
    batch: usize,
    opts: &PlannerOptions,
) -> Result<u64> {
    let before = engine.bytes_allocated();
    if engine.autotune().map(|t| t.mode()) == Some(AutotuneMode::Measure) {
        build::ask_for_shapes(engine, config, graph, batch, opts);
        crate::kernels::tune::measure_missing(engine)?;
    }
    Ok(engine.bytes_allocated() - before)
}

impl Planner {
    /// Loads `path` strictly and builds every pipeline, buffer and dispatch.
    pub fn load(engine: &Engine, path: &Path, opts: &PlannerOptions) -> Result<Self> {
        Self::from_weights(engine, &WeightFile::open(path)?, opts)
    }

    /// As [`Planner::load`], from a safetensors file already in memory (`name` stands for its
    /// path in errors).
    pub fn load_bytes(
        engine: &Engine,
        name: &str,
        bytes: Vec<u8>,
        opts: &PlannerOptions,
    ) -> Result<Self> {
        Self::from_weights(engine, &WeightFile::from_bytes(name, bytes)?, opts)
    }

    fn from_weights(engine: &Engine, file: &WeightFile, opts: &PlannerOptions) -> Result<Self> {
        let batch = opts.batch;
        if batch == 0 {
            return Err(Error::Usage(format!(
                "a batch of 0 frames: use 1 to {MAX_BATCH}"
            )));
        }
        if batch > MAX_BATCH {
            return Err(Error::BatchTooLarge {
                requested: batch,
                largest: MAX_BATCH,
                reason: format!(
                    "a planner batches 1 to {MAX_BATCH} frames (the adapter's limits may allow fewer)"
                ),
            });
        }
        let config = resolve_config(file, &opts.overrides)?;
        let allocated_before = engine.bytes_allocated();
        let mut step = engine.load_step(LoadStep::Weights);
        let loader = Loader {
            engine,
            file,
            precision: opts.precision,
        };
        let graph = Graph::load(&loader, &config)?;
        if engine.autotune().map(|t| t.mode()) == Some(AutotuneMode::Measure) {
            drop(step);
            step = engine.load_step(LoadStep::Tiles);
        }
        let tuning_bytes = measure_tiles(engine, &config, &graph, batch, opts)?;
        drop(step);
        let _step = engine.load_step(LoadStep::Pipelines);
        let plan = match build::build(engine, &config, &graph, batch, opts) {
            Err(e @ Error::BindingTooLarge { .. }) if batch > 1 => {
                let fits = build::largest_batch(engine, &config, &graph, batch, opts);
                return Err(Error::BatchTooLarge {
                    requested: batch,
                    largest: fits,
                    reason: format!("{e} (the adapter's memory not counted)"),
                });
            }
            plan => plan?,
        };
        Ok(Self {
            engine: engine.clone(),
            batch,
            parameters: parameter_count(file),
            // Everything the load created (weights, their mirrors, the shared activation
            // buffers and theirs, staging): the plan frees nothing while it lives, so this is
            // its peak.
            peak_bytes: engine.bytes_allocated() - allocated_before - tuning_bytes,
            status_check: opts.status_check,
            config,
            graph,
            plan,
        })
    }

    /// What the backbone is, in one line.
    pub fn backbone_summary(&self) -> String {
        self.graph.backbone.summary()
    }

    /// The model's configuration, after the file's metadata and the overrides.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The engine the planner runs on.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Frames per submit.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Parameters in the weight file that the model uses.
    pub fn parameter_count(&self) -> usize {
        self.parameters
    }

    /// GPU memory of every buffer and texture mirror the plan allocated (weights included):
    /// what its engine allocated while it loaded, so plans loading at the same time on one
    /// engine each count the other's allocations too.
    pub fn gpu_bytes(&self) -> u64 {
        self.peak_bytes
    }

    /// Bytes of the intermediate buffers if each had its own, and as allocated, sharing buffers
    /// between tensors whose lifetimes do not overlap (texture mirrors not included).
    pub fn intermediate_bytes(&self) -> (u64, u64) {
        self.plan.memory.footprint()
    }

    /// The schedule the intermediates' lifetimes were derived from, and the packing.
    pub fn memory_plan(&self) -> (&Schedule, &MemoryPlan) {
        (&self.plan.schedule, &self.plan.memory)
    }

    /// Dispatches a batch records.
    pub fn dispatch_count(&self) -> usize {
        self.plan.core.len() + self.plan.frame_vocab.len() + self.batch
    }

    /// The vocabulary trajectory `i`, `(x, y, heading)` per pose.
    pub fn vocabulary_entry(&self, i: usize) -> Option<Vec<[f32; 3]>> {
        let pc = self.config.pose_floats();
        let row = self.graph.vocab_host.get(i * pc..(i + 1) * pc)?;
        Some(row.chunks(3).map(|c| [c[0], c[1], c[2]]).collect())
    }

    /// Checks one frame against what the planner can take.
    pub fn validate(&self, frame: &Frame) -> Result<()> {
        self.plan.inputs.validate(frame, self.status_check)
    }

    fn validate_all(&self, frames: &[Frame]) -> Result<()> {
        for (i, f) in frames.iter().enumerate() {
            self.validate(f).map_err(|e| Error::Frame {
                index: i,
                cause: Box::new(e),
            })?;
        }
        Ok(())
    }

    /// Plans every frame; the first invalid frame is an error naming it.
    pub fn plan(&self, frames: &[Frame]) -> Result<Vec<Plan>> {
        self.validate_all(frames)?;
        let mut out = Vec::with_capacity(frames.len());
        for chunk in frames.chunks(self.batch) {
            let pending =
                self.submit_source(Source::Frames(chunk), &chunk_statuses(chunk), None, true)?;
            out.extend(pending.wait()?);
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
                let cause = std::sync::Arc::new(e);
                (0..valid.len())
                    .map(|_| Err(Error::Batch(cause.clone())))
                    .collect::<Vec<_>>()
                    .into_iter()
            }
        };
        checked
            .into_iter()
            .map(|c| match c {
                Ok(()) => plans.next().unwrap_or_else(|| {
                    Err(Error::Readback(
                        "a batch returned fewer plans than it had frames".into(),
                    ))
                }),
                Err(e) => Err(e),
            })
            .collect()
    }

    /// Plans every frame with GPU timestamps around every dispatch: the timings of all batches,
    /// in order.
    pub fn plan_profiled(&self, frames: &[Frame]) -> Result<(Vec<Plan>, Vec<Timing>)> {
        self.validate_all(frames)?;
        let mut prof =
            Profiler::with_copies(&self.engine, (self.dispatch_count() + self.batch) as u32)
                .ok_or(Error::MissingFeature("timestamp queries"))?;
        let (mut plans, mut timings) = (Vec::new(), Vec::new());
        for chunk in frames.chunks(self.batch) {
            let source = Source::Frames(chunk);
            let pending =
                self.submit_source(source, &chunk_statuses(chunk), Some(&mut prof), true)?;
            plans.extend(pending.wait()?);
            timings.extend(prof.finish(&self.engine)?);
        }
        Ok((plans, timings))
    }

    /// Plans frames whose images are the application's textures (see [`Planner::record`] for
    /// what they must be), one batch per submit, blocking until each is read back.
    pub fn plan_textures(&self, frames: &[TextureFrame<'_>]) -> Result<Vec<Plan>> {
        self.validate_textures(frames)?;
        let mut out = Vec::with_capacity(frames.len());
        for chunk in frames.chunks(self.batch) {
            let statuses: Vec<EgoStatus> = chunk.iter().map(|f| f.status).collect();
            let pending = self.submit_source(Source::Textures(chunk), &statuses, None, true)?;
            out.extend(pending.wait()?);
        }
        Ok(out)
    }

    /// Plans frames whose backbone input already lives on the GPU: `input` is
    /// `[n, image_height, image_width, 4]` f32, channels-last RGB in [0, 1] with a zero fourth
    /// channel (what the preprocess kernel writes), for example produced by the application's
    /// own shaders on the same device. It is copied into the planner's input on the GPU.
    pub fn plan_gpu_input(&self, input: &GpuTensor, statuses: &[EgoStatus]) -> Result<Vec<Plan>> {
        let (buffer, frame_bytes) = self.gpu_input(input, statuses)?;
        let mut out = Vec::with_capacity(statuses.len());
        for (c, chunk) in statuses.chunks(self.batch).enumerate() {
            let first = (c * self.batch) as u64;
            let copy = (first * frame_bytes, chunk.len() as u64 * frame_bytes);
            let pending = self.submit_source(Source::Gpu(buffer, copy), chunk, None, true)?;
            out.extend(pending.wait()?);
        }
        Ok(out)
    }

    /// Checks a GPU input tensor and its statuses; its buffer and the bytes of one frame.
    fn gpu_input<'t>(
        &self,
        input: &'t GpuTensor,
        statuses: &[EgoStatus],
    ) -> Result<(&'t wgpu::Buffer, u64)> {
        let size = self.config.image_size();
        let n = statuses.len();
        let shape = [n, size.height, size.width, 4];
        if input.shape() != shape {
            return Err(Error::Usage(format!(
                "GPU input has shape {:?}; expected {shape:?} for {n} status entries",
                input.shape()
            )));
        }
        for s in statuses {
            s.validate(self.status_check)?;
        }
        let buffer = input.buffer()?;
        if !buffer.usage().contains(wgpu::BufferUsages::COPY_SRC) {
            return Err(Error::Usage(format!(
                "the GPU input buffer has usage {:?}; copying it into the planner needs COPY_SRC",
                buffer.usage()
            )));
        }
        Ok((buffer, (size.pixels() * 4 * 4) as u64))
    }

    /// The plans of the last batch the GPU ran, one record per batch slot as [`PlanLayout`]
    /// describes, for an application to bind (`STORAGE`, `COPY_SRC`) after that batch's
    /// submission and before the next one's. Slots past that batch's frames hold older
    /// records.
    pub fn plans_buffer(&self) -> Result<&wgpu::Buffer> {
        self.plan.readback.plans.buffer()
    }

    /// The layout of [`Planner::plans_buffer`].
    pub fn plan_layout(&self) -> PlanLayout {
        self.plan.readback.layout
    }

    /// Reads an intermediate tensor of the last batch the GPU ran. Batch slots past that
    /// batch's frames hold unspecified data (their memory may have served other tensors
    /// since); while other threads plan, "last" is whichever batch the queue ran last.
    pub fn read_intermediate(&self, what: Intermediate) -> Result<Vec<f32>> {
        // Not between another host batch's uploads and its submit.
        let _run = self.plan.inputs.lock();
        let t = self.plan.intermediate(what).ok_or_else(|| {
            Error::Usage(format!(
                "{what:?} needs PlannerOptions::refine_all_layers (and a layer below {})",
                self.config.refinement_layers
            ))
        })?;
        if what == Intermediate::Features {
            // Unpooled features stay in a backbone buffer, which may be longer.
            let len = self.batch * self.config.tokens() * self.graph.backbone.out_channels();
            let bytes = self.engine.read_bytes(t.buffer()?, 0, (len * 4) as u64)?;
            return Ok(bytemuck::pod_collect_to_vec(&bytes));
        }
        self.engine.read_f32(t)
    }
}

fn chunk_statuses(frames: &[Frame]) -> Vec<EgoStatus> {
    frames.iter().map(|f| f.status).collect()
}
