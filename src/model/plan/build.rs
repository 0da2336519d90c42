//! Assembling a plan: every stage builds its dispatches on tensors that have no memory yet; the
//! schedule of load and frame steps then decides which tensors share memory (see `gpu::arena`),
//! the tensors are placed, every dispatch is bound, and the cached vocabulary branch runs.

use super::features::{self, Features};
use super::inputs::Inputs;
use super::output::PlanLayout;
use super::readback::Readback;
use super::refine::{self, Refinement};
use super::select::{self, Selection};
use super::stage1::{self, Stage1};
use super::vocabulary::{self, Vocabulary};
use super::{Ctx, Intermediate, PlannerOptions};
use crate::error::{Error, Result};
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor, MemoryPlan, Schedule, Step};
use crate::kernels::plan_output::{PlanOutput, PlanOutputIo};
use crate::model::config::ModelConfig;
use crate::model::graph::Graph;

/// Everything a built plan holds.
pub(super) struct Built {
    pub inputs: Inputs,
    pub vocab: Vocabulary,
    pub feats: Features,
    pub stage1: Stage1,
    pub sel: Selection,
    pub refine: Refinement,
    /// The vocabulary branch when it runs per frame (empty when cached at load).
    pub frame_vocab: Vec<Dispatch>,
    /// The frame after preprocessing: backbone through refinement.
    pub core: Vec<Dispatch>,
    pub readback: Readback,
    pub schedule: Schedule,
    pub memory: MemoryPlan,
    refine_layers: usize,
}

impl Built {
    /// The tensor behind an [`Intermediate`], `None` for refinement layers it does not keep.
    /// The schedule's host reads come from here too, so what a caller can read is kept live.
    pub fn intermediate(&self, what: Intermediate) -> Option<&GpuTensor> {
        Some(match what {
            Intermediate::Input => &self.inputs.input,
            Intermediate::Features => &self.feats.features,
            Intermediate::Memory => &self.feats.memory,
            Intermediate::VocabQueries => &self.vocab.queries,
            Intermediate::Decoded => &self.stage1.decoded,
            Intermediate::Logits => &self.sel.logits,
            Intermediate::Scores => &self.sel.scores,
            Intermediate::RefinementLogits => &self.refine.logits,
            Intermediate::RefinementScores => &self.refine.scores,
            Intermediate::RefinementLayerLogits(i) if i + 1 == self.refine_layers => {
                &self.refine.logits
            }
            Intermediate::RefinementLayerLogits(i) => self.refine.layer_logits.get(i)?,
        })
    }

    /// Every intermediate a caller may read after a frame, and the readback's tensors.
    fn host_read(&self) -> Vec<&GpuTensor> {
        let all = [
            Intermediate::Input,
            Intermediate::Features,
            Intermediate::Memory,
            Intermediate::VocabQueries,
            Intermediate::Decoded,
            Intermediate::Logits,
            Intermediate::Scores,
            Intermediate::RefinementLogits,
            Intermediate::RefinementScores,
        ]
        .into_iter()
        .chain((0..self.refine_layers).map(Intermediate::RefinementLayerLogits));
        let mut t: Vec<&GpuTensor> = all.filter_map(|w| self.intermediate(w)).collect();
        t.push(&self.readback.plans);
        t
    }
}

/// Every stage's tensors and dispatches, recorded.
type Stages = (
    Inputs,
    Vocabulary,
    Features,
    Stage1,
    Selection,
    Refinement,
    (Dispatch, GpuTensor, PlanLayout),
);

fn record(ctx: &mut Ctx<'_>, opts: &PlannerOptions) -> Result<Stages> {
    if !opts.cache_vocabulary && ctx.batch != 1 {
        return Err(Error::Usage(
            "an uncached vocabulary branch needs batch 1".into(),
        ));
    }
    let inputs = Inputs::new(ctx)?;
    let vocab = vocabulary::build(ctx)?;
    let feats = features::build(ctx, &inputs.input, &inputs.status)?;
    let stage1 = stage1::build(ctx, &vocab, &feats)?;
    let sel = select::build(ctx, &stage1.decoded)?;
    let refine = refine::build(ctx, &sel, &feats.refine_memory, opts.refine_all_layers)?;
    let output = plan_output(ctx, &sel, &refine)?;
    Ok((inputs, vocab, feats, stage1, sel, refine, output))
}

/// The plan records: a buffer of its own (not shared with any intermediate, so an application
/// can read it after a run), written by the frame's last dispatch.
fn plan_output(
    ctx: &mut Ctx<'_>,
    sel: &Selection,
    refine: &Refinement,
) -> Result<(Dispatch, GpuTensor, PlanLayout)> {
    let (b, k, pc) = (ctx.batch, ctx.cfg.top_k, ctx.cfg.pose_floats());
    let layout = PlanLayout::new(b, k, pc);
    let shape = [b, layout.stride];
    let plans = if ctx.dry {
        ctx.arena.tensor("plans", &shape)
    } else {
        ctx.engine.tensor("plans", &shape)?
    };
    let dispatch = PlanOutput {
        batch: b,
        k,
        pose_floats: pc,
        stride: layout.stride,
    }
    .build(
        ctx.engine,
        PlanOutputIo {
            top_idx: &sel.top_idx,
            top_val: &sel.top_val,
            refine_scores: &refine.scores,
            best_idx: &refine.best_idx,
            best_val: &refine.best_val,
            best_traj: &refine.best_traj,
            plans: &plans,
        },
    )?
    .in_stage("output");
    Ok((dispatch, plans, layout))
}

fn context<'a>(
    engine: &'a Engine,
    cfg: &'a ModelConfig,
    graph: &'a Graph,
    batch: usize,
) -> Ctx<'a> {
    Ctx {
        engine,
        cfg,
        graph,
        batch,
        arena: Arena::new(),
        dry: false,
    }
}

/// Records the plan without allocating it, so that every kernel asks the engine's measured
/// choices for its shape: those it had none for are then measured (`kernels::matmul::tune`).
/// A plan that does not fit fails here silently; the real build reports why.
pub(super) fn ask_for_shapes(
    engine: &Engine,
    cfg: &ModelConfig,
    graph: &Graph,
    batch: usize,
    opts: &PlannerOptions,
) {
    let mut ctx = Ctx {
        dry: true,
        arena: Arena::sizing_only(),
        ..context(engine, cfg, graph, batch)
    };
    let _ = record(&mut ctx, opts);
}

/// The largest batch below `batch` whose dispatches the adapter's binding limits allow (at
/// least 1), found by recording the plan without allocating it.
pub(super) fn largest_batch(
    engine: &Engine,
    cfg: &ModelConfig,
    graph: &Graph,
    batch: usize,
    opts: &PlannerOptions,
) -> usize {
    let fits = |b: usize| {
        let mut ctx = Ctx {
            dry: true,
            arena: Arena::sizing_only(),
            ..context(engine, cfg, graph, b)
        };
        record(&mut ctx, opts).is_ok()
    };
    let (mut good, mut bad) = (1, batch);
    while bad - good > 1 {
        let mid = good + (bad - good) / 2;
        if fits(mid) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    good
}

pub(super) fn build(
    engine: &Engine,
    cfg: &ModelConfig,
    graph: &Graph,
    batch: usize,
    opts: &PlannerOptions,
) -> Result<Built> {
    let mut ctx = context(engine, cfg, graph, batch);
    // The plan's pipelines are compiled together, on several threads, once all are known.
    let deferred = engine.defer_compiles();
    let recorded = record(&mut ctx, opts);
    drop(deferred);
    // Compiled even when recording failed, so that no pipeline stays deferred; the recording's
    // error (a binding too large, with its largest-batch hint) comes first.
    let compiled = engine.compile_pending();
    let (inputs, mut vocab, mut feats, mut stage1, mut sel, mut refine, output) = recorded?;
    compiled?;
    let (output_dispatch, plans, layout) = output;
    let readback = Readback::new(engine, plans, layout);
    let vocab_work = std::mem::take(&mut vocab.work);
    let (load, frame_vocab) = if opts.cache_vocabulary {
        (vocab_work, Vec::new())
    } else {
        (Vec::new(), vocab_work)
    };
    let core: Vec<Dispatch> = [
        &mut feats.work,
        &mut stage1.work,
        &mut sel.work,
        &mut refine.work,
    ]
    .into_iter()
    .flat_map(std::mem::take)
    .chain([output_dispatch])
    .collect();
    let mut built = Built {
        inputs,
        vocab,
        feats,
        stage1,
        sel,
        refine,
        frame_vocab,
        core,
        readback,
        // Derived from the rest just below.
        schedule: Schedule::default(),
        memory: MemoryPlan::pack(Vec::new()),
        refine_layers: cfg.refinement_layers,
    };
    built.schedule = schedule(&built, &load);
    built.memory = ctx.arena.place(engine, &built.schedule)?;
    for d in load.iter().chain(&built.frame_vocab).chain(&built.core) {
        d.bind(engine)?;
    }
    for d in built.inputs.lock().all_dispatches() {
        d.bind(engine)?;
    }
    if !load.is_empty() {
        engine.run(&load.iter().collect::<Vec<_>>())?;
    }
    Ok(built)
}

/// Load: the cached vocabulary branch. A frame: the host's uploads, every input kind's
/// preprocessing, the per-frame vocabulary branch if any, the core, the host's reads.
fn schedule(b: &Built, load: &[Dispatch]) -> Schedule {
    let inputs = b.inputs.lock();
    let mut frame = vec![Step::host_writes("upload", &[&b.inputs.status])];
    frame.extend(inputs.all_dispatches().map(Step::of));
    frame.extend(b.frame_vocab.iter().chain(&b.core).map(Step::of));
    frame.push(Step::host_reads(
        "readback and intermediates",
        &b.host_read(),
    ));
    Schedule {
        load: load.iter().map(Step::of).collect(),
        frame,
    }
}
