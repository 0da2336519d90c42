//! One official training step, recorded once and run for every step: the gradients zeroed,
//! every weight repacked out of the pages, the EMA teacher's forward of the original view
//! (evaluation mode), the student's four views one after the other (each its own training-mode
//! forward, its losses and its backward, so BatchNorm's statistics are per view and the views'
//! activations share memory), then Adam and the EMA, each one pass per page. Between steps only
//! the inputs and two uniforms (Adam's step number, the EMA's momentum) change.

use crate::error::{Error, Result};
use crate::gpu::{AutotuneMode, Dispatch, Engine, GpuTensor, Timing};
use crate::kernels::broadcast::Broadcast;
use crate::kernels::optim::{AdamConfig, AdamIo, AdamStep, Ema};
use crate::kernels::photometric::{PhotoDraw, Photometric, PhotometricIo, DRAW_WORDS, MEAN_CHUNKS};
use crate::model::config::ModelConfig;
use crate::train::blocks::Pages;
use crate::train::head::{
    head_tensors, slot, HeadTrain, TeacherOutputs, ViewTargets, ViewWeights, METRICS,
};
use crate::train::init::InitRng;
use crate::train::layout::{ParamEntry, ParamLayout};
use crate::train::program::Program;
use crate::train::resnet::{ResNetSpec, ResNetTrain};
use crate::Size;

/// The student's views per step: the original and the official three rotations.
pub const VIEWS: usize = 4;

/// What a run trains.
#[derive(Clone, Debug)]
pub struct TrainConfig {
    /// The model (its head's sizes, vocabulary, anchors, top-k; the image size).
    pub model: ModelConfig,
    /// The backbone's stages.
    pub resnet: ResNetSpec,
    /// Samples per step.
    pub batch: usize,
    /// Adam's hyper-parameters.
    pub adam: AdamConfig,
    /// Floats per page of the layout (a storage binding's worth).
    pub page_limit: usize,
    /// The student's views get the official photometric augmentation (drawn before each step
    /// by [`Trainer::draw_photometric`]).
    pub photometric: bool,
}

/// The inputs of one step, which the caller writes before each run (see [`Trainer::inputs`]).
pub struct StepInputs {
    /// `[batch, h, w, 4]`: the original view without photometric augmentation, for the teacher.
    pub teacher_image: GpuTensor,
    /// `[batch, h, w, 4]` per student view, the original first.
    pub images: Vec<GpuTensor>,
    /// `[batch, 8]`: driving command, velocity and acceleration (every view's).
    pub status: GpuTensor,
    /// `[8, batch, n]` per view: every vocabulary entry's label per metric.
    pub labels: Vec<GpuTensor>,
    /// `[batch, 8, 3]` per view: the ground truth's poses (rotated for the rotated views).
    pub ground_truth: Vec<GpuTensor>,
    /// The photometric draws, [`DRAW_WORDS`] per view and batch item (view-major).
    pub photometric: GpuTensor,
}

/// The step's loss terms, as the official step names and adds them.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct LossTerms {
    /// The sum of the five below, in this order.
    pub total: f32,
    /// The first stage on the original view.
    pub first_ori: f32,
    /// The first stage, averaged over the rotated views.
    pub first_aug: f32,
    /// The first stage on the original view against the teacher's soft labels.
    pub soft: f32,
    /// The refinement on the original view, summed over its layers.
    pub refine_ori: f32,
    /// The refinement, summed over its layers, averaged over the rotated views.
    pub refine_aug: f32,
}

/// The run's buffers and its recorded step.
pub struct Trainer {
    cfg: TrainConfig,
    layout: ParamLayout,
    /// The student's parameters (and BatchNorm statistics), one tensor per page.
    pub params: Vec<GpuTensor>,
    /// The last step's gradients.
    pub grads: Vec<GpuTensor>,
    /// Adam's first moments.
    pub moment1: Vec<GpuTensor>,
    /// Adam's second moments.
    pub moment2: Vec<GpuTensor>,
    /// The EMA teacher.
    pub teacher: Vec<GpuTensor>,
    inputs: StepInputs,
    program: Program,
    /// Where Adam's and the EMA's dispatches are in the program, with what built them.
    adam_at: Vec<(usize, AdamStep)>,
    ema_at: Vec<(usize, Ema)>,
    losses: Vec<GpuTensor>,
}

impl Trainer {
    /// The layout of `cfg`'s tensors, its buffers (zeroed), and the recorded step. Where the
    /// engine measures kernel choices ([`AutotuneMode::Measure`]) and had none for some of the
    /// step's shapes, those are timed (with the recorded step dropped, so that the scratch of
    /// the measurements never sits beside it) and the step is recorded again with the winners.
    pub fn new(engine: &Engine, cfg: TrainConfig) -> Result<Self> {
        let trainer = Self::record(engine, cfg.clone())?;
        let measuring = engine
            .autotune()
            .is_some_and(|t| t.mode() == AutotuneMode::Measure && t.has_missing());
        if !measuring {
            return Ok(trainer);
        }
        drop(trainer);
        crate::kernels::tune::measure_missing(engine)?;
        Self::record(engine, cfg)
    }

    fn record(engine: &Engine, cfg: TrainConfig) -> Result<Self> {
        let what = "trainer";
        let model = &cfg.model;
        let input = model.image_size();
        if cfg.batch == 0 {
            return Err(Error::shape(what, "a batch of no samples"));
        }
        let mut tensors = cfg.resnet.tensors();
        let channels = *cfg.resnet.widths.last().unwrap_or(&0);
        tensors.extend(head_tensors(model, channels));
        let layout = ParamLayout::new(&tensors, cfg.page_limit)?;
        let buffers = |role: &str| -> Result<Vec<GpuTensor>> {
            layout
                .pages()
                .iter()
                .enumerate()
                .map(|(i, p)| engine.tensor(&format!("{role} page {i}"), &[p.len]))
                .collect()
        };
        let (params, grads, moment1, moment2, teacher) = (
            buffers("parameters")?,
            buffers("gradients")?,
            buffers("first moments")?,
            buffers("second moments")?,
            buffers("teacher")?,
        );
        let student_backbone = ResNetTrain::new(engine, &cfg.resnet, &layout)?;
        let teacher_backbone = ResNetTrain::new(engine, &cfg.resnet, &layout)?;
        let grid = student_backbone.output_size(input);
        if grid != model.anchor_grid() {
            return Err(Error::shape(
                what,
                format!(
                    "the backbone gives a {grid} feature grid for {input} images, the head's anchors are {}: only the identity pool trains yet",
                    model.anchor_grid()
                ),
            ));
        }
        let student_head = HeadTrain::new(engine, &layout, model, channels)?;
        let teacher_head = HeadTrain::new(engine, &layout, model, channels)?;
        let b = cfg.batch;
        let image = |label: &str| engine.tensor(label, &[b, input.height, input.width, 4]);
        let per_view = |label: &str, shape: &[usize]| -> Result<Vec<GpuTensor>> {
            (0..VIEWS)
                .map(|v| engine.tensor(&format!("{label} {v}"), shape))
                .collect()
        };
        let inputs = StepInputs {
            teacher_image: image("teacher image")?,
            images: (0..VIEWS)
                .map(|v| image(&format!("image {v}")))
                .collect::<Result<_>>()?,
            status: engine.tensor("status", &[b, 8])?,
            labels: per_view("labels", &[METRICS, b, model.vocab_size])?,
            ground_truth: per_view("ground truth", &[b, 8, 3])?,
            photometric: engine.tensor("photometric draws", &[VIEWS * b * DRAW_WORDS])?,
        };
        let zero = engine.tensor("zeros", &[4])?;

        let mut program = Program::new();
        let pages = Pages {
            params: &params,
            grads: &grads,
        };
        let inputs_list: Vec<&GpuTensor> = std::iter::once(&inputs.teacher_image)
            .chain(&inputs.images)
            .chain(std::iter::once(&inputs.status))
            .chain(&inputs.labels)
            .chain(&inputs.ground_truth)
            .chain(std::iter::once(&inputs.photometric))
            .collect();
        program.host_writes("step inputs", &inputs_list);
        if cfg.photometric {
            let augment = Photometric {
                width: input.width,
                height: input.height,
                images: b,
            };
            for (v, image) in inputs.images.iter().enumerate() {
                let shape = [augment.floats()];
                let arena = program.arena();
                let scratch = [
                    arena.tensor("photometric scratch", &shape),
                    arena.tensor("photometric scratch", &shape),
                ];
                let partials = arena.tensor("photometric means", &[b * MEAN_CHUNKS]);
                let work = augment.build(
                    engine,
                    PhotometricIo {
                        draws: &inputs.photometric,
                        draw_offset: v * b,
                        images: image,
                        scratch: [&scratch[0], &scratch[1]],
                        partials: &partials,
                    },
                )?;
                program.push(work);
            }
        }
        for (g, page) in grads.iter().zip(layout.pages()) {
            program.push([Broadcast::repeat(4, page.len / 4).build(engine, &zero, g)?]);
        }
        program.push(student_backbone.repack(engine, &params)?);
        program.push(student_head.repack(engine, &params)?);
        program.push(teacher_backbone.repack(engine, &teacher)?);
        program.push(teacher_head.repack(engine, &teacher)?);
        // The teacher: evaluation mode, the original view, the first stage.
        let (work, teacher_features) = teacher_backbone.record_evaluation(
            engine,
            program.arena(),
            &teacher,
            &inputs.teacher_image,
            (b, input),
        )?;
        program.push(work);
        let (work, teacher_logits, teacher_plan) = teacher_head.record_teacher(
            engine,
            program.arena(),
            b,
            (&teacher_features, &inputs.status),
        )?;
        program.push(work);
        // The student's views, one after the other.
        let mut losses = Vec::with_capacity(VIEWS);
        for v in 0..VIEWS {
            let backbone = student_backbone.record(
                engine,
                program.arena(),
                pages,
                &inputs.images[v],
                (b, input),
            )?;
            let teacher_outputs = (v == 0).then_some(TeacherOutputs {
                logits: &teacher_logits,
                plan: &teacher_plan,
            });
            let scale = if v == 0 {
                1.0
            } else {
                1.0 / (VIEWS - 1) as f32
            };
            let head = student_head.record_view(
                engine,
                program.arena(),
                pages,
                b,
                (&backbone.output, &inputs.status),
                ViewTargets {
                    labels: &inputs.labels[v],
                    ground_truth: &inputs.ground_truth[v],
                },
                teacher_outputs,
                ViewWeights { scale },
            )?;
            program.push(backbone.forward);
            program.push(head.forward);
            program.push(head.backward);
            let floats = backbone.d_output.len();
            program.push([Broadcast::copy(floats, 0).build(
                engine,
                &head.d_features,
                &backbone.d_output,
            )?]);
            program.push(backbone.backward);
            losses.push(head.losses);
        }
        // Adam, then the EMA (a ResNet teacher copies the student's BatchNorm statistics).
        let mut adam_at = Vec::new();
        let mut ema_at = Vec::new();
        let mut at = program.dispatches().len();
        let mut push_one = |program: &mut Program, d: Dispatch| {
            program.push([d]);
            at += 1;
            at - 1
        };
        for (i, page) in layout.pages().iter().enumerate() {
            if page.trained_end > 0 {
                let step = AdamStep {
                    backbone_end: page.backbone_end,
                    trained_end: page.trained_end,
                    config: cfg.adam,
                    step: 1,
                };
                let d = step.build(
                    engine,
                    AdamIo {
                        params: &params[i],
                        grads: &grads[i],
                        moment1: &moment1[i],
                        moment2: &moment2[i],
                    },
                )?;
                adam_at.push((push_one(&mut program, d), step));
            }
        }
        for (i, page) in layout.pages().iter().enumerate() {
            let spans = [
                (0, page.averaged_end, 0.0),
                (page.averaged_end, page.len - page.averaged_end, 0.0),
            ];
            for (n, &(start, len, momentum)) in spans.iter().enumerate() {
                if len == 0 {
                    continue;
                }
                let ema = Ema {
                    start,
                    len,
                    momentum,
                };
                let d = ema.build(engine, &teacher[i], &params[i])?;
                let index = push_one(&mut program, d);
                // Buffers (the second span) are always copied: their momentum stays 0.
                if n == 0 {
                    ema_at.push((index, ema));
                }
            }
        }
        program.host_reads("losses", &losses.iter().collect::<Vec<_>>());
        program.place(engine)?;
        Ok(Self {
            cfg,
            layout,
            params,
            grads,
            moment1,
            moment2,
            teacher,
            inputs,
            program,
            adam_at,
            ema_at,
            losses,
        })
    }

    /// The layout of the run's buffers.
    pub fn layout(&self) -> &ParamLayout {
        &self.layout
    }

    /// What the run trains.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The tensors a step reads, for the caller to write before [`Trainer::step`].
    pub fn inputs(&self) -> &StepInputs {
        &self.inputs
    }

    /// Writes every tensor of one role from `values` (by official name), e.g. a checkpoint
    /// into the student's parameters or the teacher.
    pub fn upload(
        &self,
        engine: &Engine,
        pages: &[GpuTensor],
        mut values: impl FnMut(&ParamEntry) -> Result<Vec<f32>>,
    ) -> Result<()> {
        for e in self.layout.entries() {
            let v = values(e)?;
            if v.len() != e.len {
                return Err(Error::shape(
                    &e.name,
                    format!("{} floats given, the tensor has {}", v.len(), e.len),
                ));
            }
            engine.write(
                &pages[e.page],
                (e.offset * 4) as u64,
                bytemuck::cast_slice(&v),
            )?;
        }
        Ok(())
    }

    /// Reads every tensor of one role back, by official name.
    pub fn download(
        &self,
        engine: &Engine,
        pages: &[GpuTensor],
    ) -> Result<Vec<(ParamEntry, Vec<f32>)>> {
        let host = pages
            .iter()
            .map(|p| engine.read_f32(p))
            .collect::<Result<Vec<_>>>()?;
        Ok(self
            .layout
            .entries()
            .iter()
            .map(|e| (e.clone(), host[e.page][e.offset..e.offset + e.len].to_vec()))
            .collect())
    }

    /// Runs one step as the `step`-th (from 1: Adam's bias corrections) with the EMA's
    /// `momentum`, on the inputs written since the last; returns its loss terms.
    pub fn step(&self, engine: &Engine, step: u64, momentum: f64) -> Result<LossTerms> {
        self.prepare(engine, step, momentum)?;
        self.program.run(engine)?;
        self.loss_terms(engine)
    }

    /// [`Trainer::step`] with every dispatch timed: the terms and the dispatches' GPU times.
    pub fn step_profiled(
        &self,
        engine: &Engine,
        step: u64,
        momentum: f64,
    ) -> Result<(LossTerms, Vec<Timing>)> {
        self.prepare(engine, step, momentum)?;
        let timings = self.program.run_profiled(engine)?;
        Ok((self.loss_terms(engine)?, timings))
    }

    /// Draws and writes the photometric augmentation of `step` for every view and batch item:
    /// the original view's with its probabilities, the rotated views' with theirs. The draws
    /// depend only on the seed, the step, the view and the item, so a resumed run draws what
    /// the uninterrupted one did.
    pub fn draw_photometric(&self, engine: &Engine, seed: u64, step: u64) -> Result<()> {
        let b = self.cfg.batch;
        let mut words = Vec::with_capacity(VIEWS * b * DRAW_WORDS);
        for v in 0..VIEWS {
            for item in 0..b {
                let stream = seed
                    ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ ((v * b + item) as u64 + 1).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
                let mut rng = InitRng::new(stream);
                words.extend(PhotoDraw::sample(|| rng.unit(), v == 0).words());
            }
        }
        engine.write(&self.inputs.photometric, 0, bytemuck::cast_slice(&words))
    }

    /// Moves Adam's and the EMA's uniforms on to this step.
    fn prepare(&self, engine: &Engine, step: u64, momentum: f64) -> Result<()> {
        let dispatches = self.program.dispatches();
        for (at, adam) in &self.adam_at {
            let moved = AdamStep { step, ..*adam };
            engine.update_params(&dispatches[*at], &moved.uniform_bytes()?)?;
        }
        for (at, ema) in &self.ema_at {
            let moved = Ema { momentum, ..*ema };
            engine.update_params(&dispatches[*at], &moved.uniform_bytes()?)?;
        }
        Ok(())
    }

    fn loss_terms(&self, engine: &Engine) -> Result<LossTerms> {
        let views = self
            .losses
            .iter()
            .map(|l| engine.read_f32(l))
            .collect::<Result<Vec<_>>>()?;
        let refine = |l: &[f32]| -> f32 { l[slot::REFINE..].iter().sum() };
        let first_aug: f32 = views[1..].iter().map(|l| l[slot::FIRST]).sum();
        let refine_aug: f32 = views[1..].iter().map(|l| refine(l)).sum();
        let (first_ori, soft, refine_ori) = (
            views[0][slot::FIRST],
            views[0][slot::SOFT],
            refine(&views[0]),
        );
        let total = first_ori + first_aug + soft + refine_ori + refine_aug;
        Ok(LossTerms {
            total,
            first_ori,
            first_aug,
            soft,
            refine_ori,
            refine_aug,
        })
    }

    /// The size of the images a step reads.
    pub fn image_size(&self) -> Size {
        self.cfg.model.image_size()
    }
}
