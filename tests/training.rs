//! Training graphs against the official modules' autograd (tools/make_training_golden.py): the
//! ResNet backbone in training mode, two views one after the other, every parameter's gradient
//! and the running statistics after both forwards.

mod common;

use dsup_wgpu::train::resnet::{ResNetSpec, ResNetTrain};
use dsup_wgpu::train::{Pages, ParamLayout, Program};
use dsup_wgpu::{Engine, GpuTensor, Size};
use safetensors::SafeTensors;

use common::engine;

struct Golden {
    bytes: Vec<u8>,
}

impl Golden {
    fn load(name: &str) -> Self {
        let path = common::golden::fixture("training", name);
        Self {
            bytes: std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
        }
    }

    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("valid safetensors")
    }

    fn f32(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let st = self.st();
        let t = st.tensor(name).unwrap_or_else(|_| panic!("golden {name}"));
        (t.shape().to_vec(), bytemuck::pod_collect_to_vec(t.data()))
    }

    fn metadata(&self, key: &str) -> serde_json::Value {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).expect("header");
        let text = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(key).cloned())
            .unwrap_or_else(|| panic!("metadata {key}"));
        serde_json::from_str(&text).expect("json metadata")
    }
}

/// NCHW to channels-last, the channels padded with zeros to `to`.
fn to_nhwc(shape: &[usize], v: &[f32], to: usize) -> Vec<f32> {
    let (n, c, h, w) = (shape[0], shape[1], shape[2], shape[3]);
    let mut out = vec![0.0; n * h * w * to];
    for b in 0..n {
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    out[((b * h + y) * w + x) * to + ch] = v[((b * c + ch) * h + y) * w + x];
                }
            }
        }
    }
    out
}

/// ||got - want|| / ||want||.
fn relative_l2(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len());
    let diff: f64 = got
        .iter()
        .zip(want)
        .map(|(&g, &w)| (g as f64 - w as f64).powi(2))
        .sum();
    let norm: f64 = want.iter().map(|&w| (w as f64).powi(2)).sum();
    (diff / norm.max(1e-300)).sqrt()
}

#[test]
fn resnet_training_gradients_match_timm_autograd() {
    resnet_matches_timm(engine());
}

/// The same on the kernels GPUs run (storage-buffer activations, workgroup-memory tiles).
#[test]
fn resnet_training_gradients_match_timm_autograd_on_gpu_kernels() {
    resnet_matches_timm(common::gpu_tuned_engine());
}

fn resnet_matches_timm(e: &Engine) {
    let g = Golden::load("resnet.safetensors");
    let widths: Vec<usize> = serde_json::from_value(g.metadata("widths")).unwrap();
    let blocks: Vec<usize> = serde_json::from_value(g.metadata("blocks")).unwrap();
    let spec = ResNetSpec {
        stem: 64,
        widths: widths.try_into().unwrap(),
        blocks: blocks.try_into().unwrap(),
    };
    // Small pages: the backbone spreads over several, as a full model does on lavapipe.
    let layout = ParamLayout::new(&spec.tensors(), 16384).unwrap();
    assert!(layout.pages().len() >= 3, "{} pages", layout.pages().len());
    let (params, grads) = upload_pages(e, &g, &layout);
    let pages = Pages {
        params: &params,
        grads: &grads,
    };
    let net = ResNetTrain::new(e, &spec, &layout).unwrap();
    let mut program = Program::new();
    let mut runs = Vec::new();
    let mut images = Vec::new();
    for v in 0..2 {
        let (shape, image) = g.f32(&format!("image.{v}"));
        let (batch, h, w) = (shape[0], shape[2], shape[3]);
        let image = to_nhwc(&shape, &image, 4);
        let image = e.upload_f32("image", &image, &[batch, h, w, 4]).unwrap();
        let run = net
            .record(e, program.arena(), pages, &image, (batch, Size::new(w, h)))
            .unwrap();
        images.push(image);
        runs.push(run);
    }
    let d_outputs: Vec<GpuTensor> = runs.iter().map(|r| r.d_output.clone()).collect();
    let outputs: Vec<GpuTensor> = runs.iter().map(|r| r.output.clone()).collect();
    // The host writes both views' output gradients before the step (uploads land before the
    // submit), and reads the outputs after it.
    program.host_writes("output gradients", &d_outputs.iter().collect::<Vec<_>>());
    program.push(net.repack(e, &params).unwrap());
    for run in runs {
        program.push(run.forward);
        program.push(run.backward);
    }
    program.host_reads("outputs", &outputs.iter().collect::<Vec<_>>());
    program.place(e).unwrap();
    for (v, d) in d_outputs.iter().enumerate() {
        let (shape, d_out) = g.f32(&format!("d_output.{v}"));
        let d_out = to_nhwc(&shape, &d_out, shape[1]);
        e.write(d, 0, bytemuck::cast_slice(&d_out)).unwrap();
    }
    program.run(e).unwrap();

    for (v, out) in outputs.iter().enumerate() {
        let (shape, want) = g.f32(&format!("output.{v}"));
        let want = to_nhwc(&shape, &want, shape[1]);
        let err = relative_l2(&e.read_f32(out).unwrap(), &want);
        assert!(err < 1e-5, "view {v} output: relative L2 error {err:.2e}");
    }
    let after: Vec<Vec<f32>> = params.iter().map(|t| e.read_f32(t).unwrap()).collect();
    for entry in layout
        .entries()
        .iter()
        .filter(|e| e.name.contains("running_"))
    {
        let (_, want) = g.f32(&format!("after.{}", entry.name));
        let err = relative_l2(
            &after[entry.page][entry.offset..entry.offset + entry.len],
            &want,
        );
        assert!(
            err < 1e-5,
            "{} after two forwards: relative L2 error {err:.2e}",
            entry.name
        );
    }
    assert_gradients(e, &g, &layout, &grads, 1e-4);
}

/// The layout's pages filled from the golden's `param.` tensors: (params, zeroed grads).
fn upload_pages(e: &Engine, g: &Golden, layout: &ParamLayout) -> (Vec<GpuTensor>, Vec<GpuTensor>) {
    let mut host: Vec<Vec<f32>> = layout.pages().iter().map(|p| vec![0.0; p.len]).collect();
    for entry in layout.entries() {
        let (shape, v) = g.f32(&format!("param.{}", entry.name));
        assert_eq!(shape, entry.shape, "{}", entry.name);
        host[entry.page][entry.offset..entry.offset + entry.len].copy_from_slice(&v);
    }
    let params = host
        .iter()
        .enumerate()
        .map(|(i, p)| e.upload_f32(&format!("params {i}"), p, &[p.len()]).unwrap())
        .collect();
    let grads = host
        .iter()
        .enumerate()
        .map(|(i, p)| e.tensor(&format!("grads {i}"), &[p.len()]).unwrap())
        .collect();
    (params, grads)
}

/// Every trained tensor's gradient in `grads` against the golden's: the official code disagrees
/// with itself across thread counts by its `self_check` metadata; allow a multiple of that
/// beside the f32 `floor`.
fn assert_gradients(e: &Engine, g: &Golden, layout: &ParamLayout, grads: &[GpuTensor], floor: f64) {
    let self_check = g.metadata("self_check");
    let read: Vec<Vec<f32>> = grads.iter().map(|t| e.read_f32(t).unwrap()).collect();
    let mut worst = (0.0f64, String::new());
    for entry in layout.entries().iter().filter(|e| e.group.is_trained()) {
        let (_, want) = g.f32(&format!("grad.{}", entry.name));
        let got = &read[entry.page][entry.offset..entry.offset + entry.len];
        let err = relative_l2(got, &want);
        let own = self_check[&entry.name].as_f64().unwrap();
        let tolerance = floor.max(20.0 * own);
        assert!(
            err < tolerance,
            "grad {}: relative L2 error {err:.2e} (tolerance {tolerance:.1e})",
            entry.name
        );
        // Gradients that are rounding noise in both codes (zero in exact arithmetic: the last
        // bias before a softmax) say nothing about agreement.
        if own < 1e-3 && err > worst.0 {
            worst = (err, entry.name.clone());
        }
    }
    eprintln!(
        "worst gradient (of those the official code reproduces to 1e-3): {} at {:.2e}",
        worst.1, worst.0
    );
}

#[test]
fn decoder_layer_gradients_match_torch_autograd() {
    use dsup_wgpu::train::decoder::{DecoderRows, TrainDecoderLayer};
    use dsup_wgpu::train::ParamGroup;
    let e = engine();
    let g = Golden::load("decoder.safetensors");
    let meta = |k: &str| g.metadata(k).as_u64().unwrap() as usize;
    let (d, heads, ffn, layers) = (meta("d_model"), meta("heads"), meta("ffn"), meta("layers"));
    let st = g.st();
    let mut names: Vec<(String, Vec<usize>, ParamGroup)> = st
        .names()
        .into_iter()
        .filter_map(|n| n.strip_prefix("param.").map(str::to_owned))
        .map(|n| {
            let shape = st.tensor(&format!("param.{n}")).unwrap().shape().to_vec();
            (n, shape, ParamGroup::Head)
        })
        .collect();
    names.sort();
    let layout = ParamLayout::new(&names, 4096).unwrap();
    assert!(layout.pages().len() >= 3, "{} pages", layout.pages().len());
    let (params, grads) = upload_pages(e, &g, &layout);
    let (tgt_shape, tgt) = g.f32("tgt");
    let (mem_shape, memory) = g.f32("memory");
    let rows = DecoderRows {
        batch: tgt_shape[0],
        queries: tgt_shape[1],
        tokens: mem_shape[1],
    };
    let tgt = e.upload_f32("tgt", &tgt, &[tgt.len()]).unwrap();
    let memory = e.upload_f32("memory", &memory, &[memory.len()]).unwrap();
    let (_, d_out) = g.f32("d_output");
    let d_out = e.upload_f32("d_output", &d_out, &[d_out.len()]).unwrap();
    let decoder: Vec<TrainDecoderLayer> = (0..layers)
        .map(|i| {
            TrainDecoderLayer::load(e, &layout, &format!("decoder.layers.{i}"), (d, heads, ffn))
                .unwrap()
        })
        .collect();
    let mut program = Program::new();
    for l in &decoder {
        program.push(l.repack(e, &params).unwrap());
    }
    let mut tapes = Vec::new();
    let mut x = tgt.clone();
    for l in &decoder {
        let mut tape = l.forward(e, program.arena(), rows, (&x, &memory)).unwrap();
        x = tape.output.clone();
        program.push(std::mem::take(&mut tape.forward));
        tapes.push(tape);
    }
    let output = x;
    let mut d = d_out.clone();
    let mut d_memory: Option<GpuTensor> = None;
    for (l, tape) in decoder.iter().zip(&tapes).rev() {
        let back = l
            .backward(e, program.arena(), &grads, tape, &d, d_memory.as_ref())
            .unwrap();
        program.push(back.backward);
        d = back.d_input;
        d_memory = Some(back.d_memory);
    }
    let d_memory = d_memory.unwrap();
    program.host_reads("results", &[&output, &d, &d_memory]);
    program.place(e).unwrap();
    program.run(e).unwrap();
    let check = |what: &str, t: &GpuTensor, name: &str, tol: f64| {
        let (_, want) = g.f32(name);
        let err = relative_l2(&e.read_f32(t).unwrap()[..want.len()], &want);
        assert!(err < tol, "{what}: relative L2 error {err:.2e}");
    };
    check("output", &output, "output", 1e-5);
    check("d_tgt", &d, "d_tgt", 1e-4);
    check("d_memory", &d_memory, "d_memory", 1e-4);
    assert_gradients(e, &g, &layout, &grads, 1e-4);
}

/// The head over four views (the original with the teacher's soft labels, three rotated),
/// against the official modules and the official agent's loss code (tools/make_head_golden.py):
/// the five loss terms, every candidate set the refinement takes, every gradient, the features'.
#[test]
fn head_training_step_matches_the_official_losses_and_autograd() {
    use dsup_wgpu::model::config::{BackboneKind, ModelConfig};
    use dsup_wgpu::train::head::{slot, HeadTrain, TeacherOutputs, ViewTargets, ViewWeights};
    use dsup_wgpu::train::ParamGroup;
    let e = engine();
    let g = Golden::load("head.safetensors");
    let meta = |k: &str| g.metadata(k).as_u64().unwrap() as usize;
    let anchors: Vec<usize> = serde_json::from_value(g.metadata("anchors")).unwrap();
    let mut cfg = ModelConfig::for_backbone(BackboneKind::ResNet34);
    cfg.d_model = meta("d_model");
    cfg.heads = meta("heads");
    cfg.d_ffn = meta("ffn");
    cfg.vocab_size = meta("vocab");
    cfg.top_k = meta("top_k");
    (cfg.anchor_rows, cfg.anchor_cols) = (anchors[0], anchors[1]);
    let (channels, views) = (meta("channels"), meta("views"));
    let st = g.st();
    let mut names: Vec<(String, Vec<usize>, ParamGroup)> = st
        .names()
        .into_iter()
        .filter_map(|n| n.strip_prefix("param.").map(str::to_owned))
        .map(|n| {
            let shape = st.tensor(&format!("param.{n}")).unwrap().shape().to_vec();
            // The vocabulary, and the refinement's encoder the official model builds but never
            // runs, get no gradient.
            let frozen = n.ends_with(".vocab") || n.starts_with("_trajectory_offset_head.encoder.");
            let group = if frozen {
                ParamGroup::Frozen
            } else {
                ParamGroup::Head
            };
            (n, shape, group)
        })
        .collect();
    names.sort();
    let layout = ParamLayout::new(&names, 32768).unwrap();
    let (params, grads) = upload_pages(e, &g, &layout);
    let pages = Pages {
        params: &params,
        grads: &grads,
    };
    let head = HeadTrain::new(e, &layout, &cfg, channels).unwrap();
    let up = |name: &str| {
        let (_, v) = g.f32(name);
        e.upload_f32(name, &v, &[v.len()]).unwrap()
    };
    let status = up("status");
    let teacher_logits = up("teacher.logits");
    let plan: Vec<u32> =
        bytemuck::pod_collect_to_vec::<u8, i32>(st.tensor("teacher.plan").unwrap().data())
            .iter()
            .map(|&v| v as u32)
            .collect();
    let batch = plan.len();
    let teacher_plan = e.upload_u32("teacher plan", &plan, &[batch]).unwrap();
    let mut program = Program::new();
    program.push(head.repack(e, &params).unwrap());
    let mut runs = Vec::new();
    for v in 0..views {
        let features = up(&format!("features.{v}"));
        let labels = up(&format!("labels.{v}"));
        let ground_truth = up(&format!("ground_truth.{v}"));
        let teacher = (v == 0).then_some(TeacherOutputs {
            logits: &teacher_logits,
            plan: &teacher_plan,
        });
        let scale = if v == 0 {
            1.0
        } else {
            1.0 / (views - 1) as f32
        };
        let run = head
            .record_view(
                e,
                program.arena(),
                pages,
                batch,
                (&features, &status),
                ViewTargets {
                    labels: &labels,
                    ground_truth: &ground_truth,
                },
                teacher,
                ViewWeights { scale },
            )
            .unwrap();
        program.push(run.forward);
        program.push(run.backward);
        runs.push((
            run.losses,
            run.d_features,
            run.top_k,
            features,
            labels,
            ground_truth,
        ));
    }
    let reads: Vec<&GpuTensor> = runs.iter().flat_map(|r| [&r.0, &r.1, &r.2]).collect();
    program.host_reads("results", &reads);
    program.place(e).unwrap();
    program.run(e).unwrap();

    let losses: Vec<Vec<f32>> = runs.iter().map(|r| e.read_f32(&r.0).unwrap()).collect();
    let refine = |l: &[f32]| -> f32 { l[slot::REFINE..].iter().sum() };
    let first_aug: f32 = losses[1..].iter().map(|l| l[slot::FIRST]).sum();
    let refine_aug: f32 = losses[1..].iter().map(|l| refine(l)).sum();
    let terms = [
        ("first_ori", losses[0][slot::FIRST]),
        ("first_aug", first_aug),
        ("soft", losses[0][slot::SOFT]),
        ("refine_ori", refine(&losses[0])),
        ("refine_aug", refine_aug),
    ];
    let total: f32 = terms.iter().map(|t| t.1).sum();
    for (name, got) in terms.iter().copied().chain([("total", total)]) {
        let (_, want) = g.f32(&format!("loss.{name}"));
        let err = ((got - want[0]) / want[0]).abs();
        assert!(
            err < 1e-4,
            "loss.{name}: {got} against the official {} (relative {err:.1e})",
            want[0]
        );
    }
    for (v, r) in runs.iter().enumerate() {
        let want: Vec<u32> = bytemuck::pod_collect_to_vec::<u8, i32>(
            st.tensor(&format!("top_k.{v}")).unwrap().data(),
        )
        .iter()
        .map(|&i| i as u32)
        .collect();
        assert_eq!(
            e.read_u32(&r.2).unwrap(),
            want,
            "view {v}: the refinement's candidates"
        );
        let (_, want) = g.f32(&format!("d_features.{v}"));
        let err = relative_l2(&e.read_f32(&r.1).unwrap(), &want);
        assert!(
            err < 1e-4,
            "view {v} feature gradient: relative L2 error {err:.2e}"
        );
    }
    assert_gradients(e, &g, &layout, &grads, 1e-4);
}

/// The backbone's and the head's tensor lists, at the official R34 configuration, are the
/// official state_dict's names and shapes (the BatchNorm step counters aside): what a training
/// run reads and writes.
#[test]
fn the_training_layout_names_every_official_tensor() {
    use dsup_wgpu::model::config::{BackboneKind, ModelConfig};
    use dsup_wgpu::train::head::head_tensors;
    let cfg = ModelConfig::for_backbone(BackboneKind::ResNet34);
    let mut ours: Vec<(String, Vec<usize>)> = ResNetSpec::R34
        .tensors()
        .into_iter()
        .chain(head_tensors(&cfg, 512))
        .map(|(n, s, _)| (n, s))
        .collect();
    let path = common::golden::fixture("training", "r34_state_dict.tsv");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut official: Vec<(String, Vec<usize>)> = text
        .lines()
        .map(|line| {
            let (name, shape) = line.split_once('\t').unwrap();
            let dims = shape
                .trim_matches(|c| c == '(' || c == ')')
                .split(',')
                .filter(|d| !d.trim().is_empty())
                .map(|d| d.trim().parse().unwrap())
                .collect();
            (name.to_owned(), dims)
        })
        .collect();
    ours.sort();
    official.sort();
    assert_eq!(ours.len(), official.len());
    for (a, b) in ours.iter().zip(&official) {
        assert_eq!(a, b);
    }
    // And the layout takes them all (a full model spreads over lavapipe's 128 MiB pages).
    let tensors: Vec<_> = ResNetSpec::R34
        .tensors()
        .into_iter()
        .chain(head_tensors(&cfg, 512))
        .collect();
    let layout = ParamLayout::new(&tensors, 32 << 20).unwrap();
    assert!(layout.pages().len() >= 2);
}

/// One whole step (teacher forward, four student views, backward, Adam, EMA) against the
/// official model, loss code, optimiser and EMA (tools/make_step_golden.py).
#[test]
fn a_training_step_matches_the_official_step() {
    official_step_matches(engine());
}

/// The same step where the engine measures kernel choices: the trainer times the step's
/// shapes it has no choice for (the backward's among them), records the step again with the
/// winners, and the step still matches the official one.
#[test]
fn a_step_on_measured_kernel_choices_matches_the_official_step() {
    use dsup_wgpu::gpu::AutotuneMode;
    let dir = tempfile::tempdir().unwrap();
    let e = Engine::new(&dsup_wgpu::EngineOptions {
        pipeline_cache_dir: Some(dir.path().to_path_buf()),
        autotune: AutotuneMode::Measure,
        ..Default::default()
    })
    .unwrap();
    official_step_matches(&e);
    let table = e.autotune().unwrap();
    let choices = table.choices();
    let kinds = |prefix: &str| choices.keys().filter(|k| k.starts_with(prefix)).count();
    assert!(
        kinds("attention backward ") >= 2 && kinds("gemm ") >= 10,
        "measured {:?}",
        choices.keys()
    );
    assert!(!table.has_missing(), "every shape of the step has a choice");
}

fn official_step_matches(e: &Engine) {
    let g = Golden::load("step.safetensors");
    let lr = g.metadata("lr").as_f64().unwrap();
    let momentum = g.metadata("momentum").as_f64().unwrap();
    let trainer = step_trainer(e, &g);
    let terms = trainer.step(e, 1, momentum).unwrap();
    for (name, got) in [
        ("total", terms.total),
        ("first_ori", terms.first_ori),
        ("first_aug", terms.first_aug),
        ("soft", terms.soft),
        ("refine_ori", terms.refine_ori),
        ("refine_aug", terms.refine_aug),
    ] {
        let want = g.f32(&format!("loss.{name}")).1[0];
        let err = ((got - want) / want).abs();
        assert!(
            err < 1e-4,
            "loss.{name}: {got} against the official {want} (relative {err:.1e})"
        );
    }
    assert_gradients(e, &g, trainer.layout(), &trainer.grads, 1e-4);
    // After Adam: a first step moves each element by lr times the sign of its gradient
    // (|g| / (|g| + eps) of it), so an element whose gradient is rounding noise in both codes
    // (zero in exact arithmetic: an attention's key bias) may move either way; every other must
    // land where the official step puts it. The teacher gets 1 - momentum of that.
    let lr = lr as f32;
    for (role, pages, prefix, share) in [
        ("student", &trainer.params, "after", 1.0),
        (
            "teacher",
            &trainer.teacher,
            "teacher_after",
            1.0 - momentum as f32,
        ),
    ] {
        for (entry, got) in trainer.download(e, pages).unwrap() {
            let (_, want) = g.f32(&format!("{prefix}.{}", entry.name));
            let grad = entry
                .group
                .is_trained()
                .then(|| g.f32(&format!("grad.{}", entry.name)).1);
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                let noise = grad.as_ref().is_some_and(|gr| gr[i].abs() < 1e-6);
                let allowed = if noise { 2.0 * lr * share } else { 0.0 } + 1e-6 + 1e-5 * b.abs();
                assert!(
                    (a - b).abs() <= allowed,
                    "{role} {}[{i}] after the step: {a} against the official {b}",
                    entry.name
                );
            }
        }
    }
}

/// The trainer of the step fixture's configuration, its student and teacher uploaded and its
/// inputs written.
fn step_trainer(e: &Engine, g: &Golden) -> dsup_wgpu::train::step::Trainer {
    use dsup_wgpu::kernels::optim::AdamConfig;
    use dsup_wgpu::model::config::{BackboneKind, ModelConfig};
    use dsup_wgpu::train::step::{TrainConfig, Trainer, VIEWS};
    let meta = |k: &str| g.metadata(k).as_u64().unwrap() as usize;
    let widths: Vec<usize> = serde_json::from_value(g.metadata("widths")).unwrap();
    let blocks: Vec<usize> = serde_json::from_value(g.metadata("blocks")).unwrap();
    let image: Vec<usize> = serde_json::from_value(g.metadata("image")).unwrap();
    let mut model = ModelConfig::for_backbone(BackboneKind::ResNet34);
    (model.d_model, model.heads, model.d_ffn) = (32, 8, 64);
    (model.vocab_size, model.top_k) = (meta("vocab"), meta("top_k"));
    (model.image_width, model.image_height) = (image[0], image[1]);
    (model.anchor_rows, model.anchor_cols) = (image[1] / 32, image[0] / 32);
    let cfg = TrainConfig {
        model,
        resnet: ResNetSpec {
            stem: 64,
            widths: widths.try_into().unwrap(),
            blocks: blocks.try_into().unwrap(),
        },
        batch: meta("batch"),
        adam: AdamConfig::new(g.metadata("lr").as_f64().unwrap()),
        page_limit: 1 << 16,
        photometric: false,
    };
    let trainer = Trainer::new(e, cfg).unwrap();
    for (pages, prefix) in [(&trainer.params, "param"), (&trainer.teacher, "teacher")] {
        trainer
            .upload(e, pages, |entry| {
                Ok(g.f32(&format!("{prefix}.{}", entry.name)).1)
            })
            .unwrap();
    }
    let inputs = trainer.inputs();
    let write = |t: &GpuTensor, name: &str| {
        e.write(t, 0, bytemuck::cast_slice(&g.f32(name).1)).unwrap();
    };
    write(&inputs.teacher_image, "image.0");
    write(&inputs.status, "status");
    for v in 0..VIEWS {
        write(&inputs.images[v], &format!("image.{v}"));
        write(&inputs.labels[v], &format!("labels.{v}"));
        write(&inputs.ground_truth[v], &format!("ground_truth.{v}"));
    }
    trainer
}

/// A run saved after its first step and resumed in a fresh trainer gives, after its second,
/// the bytes of the run that went on uninterrupted: student, teacher and both moments. The
/// saved teacher is a weight file with the official names and step counters; files from two
/// different steps are refused.
#[test]
fn a_resumed_run_gives_the_same_bytes_as_an_uninterrupted_one() {
    use dsup_wgpu::train::checkpoint::{load, save, RunState, OPTIMIZER_FILE, TEACHER_FILE};
    let e = engine();
    let g = Golden::load("step.safetensors");
    let momentum = g.metadata("momentum").as_f64().unwrap();
    let dir = common::cli::scratch("resume");
    let state = RunState {
        step: 1,
        extra: serde_json::json!({"epoch": 0, "order": [1, 0]}),
    };
    let first = step_trainer(e, &g);
    first.step(e, 1, momentum).unwrap();
    save(e, &first, &dir, &state).unwrap();
    first.step(e, 2, momentum).unwrap();
    let resumed = step_trainer(e, &g);
    assert_eq!(load(e, &resumed, &dir).unwrap(), state);
    resumed.step(e, 2, momentum).unwrap();
    let all = |t: &dsup_wgpu::train::step::Trainer| -> Vec<Vec<f32>> {
        [&t.params, &t.teacher, &t.moment1, &t.moment2]
            .iter()
            .flat_map(|pages| pages.iter().map(|p| e.read_f32(p).unwrap()))
            .collect()
    };
    let (a, b) = (all(&first), all(&resumed));
    assert!(
        a.iter()
            .zip(&b)
            .all(|(x, y)| x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits())),
        "the resumed run differs from the uninterrupted one"
    );
    // The teacher as a weight file: official names and shapes, the step counters as int64.
    let bytes = std::fs::read(dir.join(TEACHER_FILE)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let counter = st
        .tensor("_backbone.image_encoder.bn1.num_batches_tracked")
        .unwrap();
    assert_eq!(counter.dtype(), safetensors::Dtype::I64);
    assert_eq!(i64::from_le_bytes(counter.data().try_into().unwrap()), 4);
    let weight = st.tensor("_trajectory_head.heads.imi.4.weight").unwrap();
    assert_eq!(weight.shape(), [1, 64]);
    // A save killed before its pointer moved leaves the previous checkpoint current and whole.
    std::fs::create_dir_all(dir.join("checkpoints/step-000000002")).unwrap();
    std::fs::write(
        dir.join("checkpoints/step-000000002").join(OPTIMIZER_FILE),
        b"half",
    )
    .unwrap();
    assert_eq!(load(e, &resumed, &dir).unwrap(), state);
    // Files from two steps in one checkpoint (changed after the save) are refused, named.
    let older = step_trainer(e, &g);
    let elsewhere = common::cli::scratch("resume-older");
    save(
        e,
        &older,
        &elsewhere,
        &RunState {
            step: 7,
            ..state.clone()
        },
    )
    .unwrap();
    std::fs::copy(
        elsewhere
            .join("checkpoints/step-000000007")
            .join(OPTIMIZER_FILE),
        dir.join("checkpoints/step-000000001").join(OPTIMIZER_FILE),
    )
    .unwrap();
    let err = load(e, &resumed, &dir).unwrap_err().to_string();
    assert!(err.contains("different steps"), "{err}");
    // Saves keep the newest two checkpoints.
    for step in 2..=4 {
        save(
            e,
            &first,
            &dir,
            &RunState {
                step,
                ..state.clone()
            },
        )
        .unwrap();
    }
    let mut kept: Vec<String> = std::fs::read_dir(dir.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    kept.sort();
    assert_eq!(kept, ["step-000000003", "step-000000004"]);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&elsewhere);
}

/// The training data's checks, before any step: a good folder passes with its rotations and
/// rotated ground truths; a missing camera, a label tensor of the wrong length, a missing
/// label key, a rotation outside the panorama and a rotation list of the wrong length are
/// each refused, every bad sample named in one error.
#[test]
fn training_data_is_validated_whole_before_a_run() {
    use dsup_wgpu::train::data::{validate, CAMERAS};
    use std::collections::HashMap;
    const N: usize = 12;
    let root = common::cli::scratch("train-data");
    let metrics = [
        "no_at_fault_collisions",
        "drivable_area_compliance",
        "time_to_collision_within_bound",
        "ego_progress",
        "driving_direction_compliance",
        "lane_keeping",
        "traffic_light_compliance",
        "history_comfort",
    ];
    let scores = |len: usize, skip: Option<&str>| -> Vec<u8> {
        let data: Vec<Vec<u8>> = metrics
            .iter()
            .map(|_| half::f16::from_f32(0.5).to_le_bytes().repeat(len))
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = metrics
            .iter()
            .zip(&data)
            .filter(|(m, _)| Some(**m) != skip)
            .map(|(m, d)| {
                let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F16, vec![len], d)
                    .unwrap();
                (m.to_string(), v)
            })
            .collect();
        safetensors::serialize(views, None::<HashMap<String, String>>).unwrap()
    };
    let sample = |name: &str, fault: &str| {
        let d = root.join(name);
        std::fs::create_dir_all(&d).unwrap();
        // A PNG's signature and IHDR: all the checks read of a camera.
        let png_header = |w: u32, h: u32| -> Vec<u8> {
            let mut b = b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR".to_vec();
            b.extend(w.to_be_bytes());
            b.extend(h.to_be_bytes());
            b.extend([8, 2, 0, 0, 0]);
            b
        };
        for cam in CAMERAS {
            if !(fault == "camera" && cam == "CAM_R1") {
                let (w, h) = if fault == "size" && cam == "CAM_F0" {
                    (1280, 720)
                } else {
                    (1920, 1080)
                };
                std::fs::write(d.join(format!("{cam}.png")), png_header(w, h)).unwrap();
            }
        }
        std::fs::write(
            d.join("ego.json"),
            r#"{"driving_command": [0, 1, 0, 0], "velocity": [8.0, 0.0], "acceleration": [0.2, 0.0]}"#,
        )
        .unwrap();
        let poses: Vec<[f32; 3]> = (1..=8)
            .map(|i| [2.0 * i as f32, 0.1 * i as f32, 0.05])
            .collect();
        std::fs::write(
            d.join("gt_trajectory.json"),
            serde_json::json!({ "trajectory": poses }).to_string(),
        )
        .unwrap();
        let main = match fault {
            "length" => scores(N + 1, None),
            "key" => scores(N, Some("lane_keeping")),
            _ => scores(N, None),
        };
        std::fs::write(d.join("scores.safetensors"), main).unwrap();
        for r in 0..3 {
            std::fs::write(d.join(format!("rot{r}.safetensors")), scores(N, None)).unwrap();
        }
        let angles: Vec<f64> = match fault {
            "angle" => vec![10.0, 95.0, 0.0],
            "count" => vec![10.0, 0.0],
            _ => vec![20.0, -12.5, 0.0],
        };
        let list: Vec<serde_json::Value> = angles
            .iter()
            .enumerate()
            .map(|(r, a)| serde_json::json!({"rot": a, "scores": format!("rot{r}.safetensors")}))
            .collect();
        std::fs::write(
            d.join("rotations.json"),
            serde_json::Value::from(list).to_string(),
        )
        .unwrap();
    };
    sample("a_good", "");
    let samples = validate(&root, N, 3).unwrap();
    assert_eq!(samples.len(), 1);
    assert_eq!(samples[0].rotations[1].degrees, -12.5);
    let gt = samples[0].ground_truth().unwrap();
    let rotated = samples[0].rotated_ground_truth(0).unwrap();
    let theta = -(20.0f32).to_radians();
    let (x, y) = (gt[3][0], gt[3][1]);
    assert!((rotated[3][0] - (x * theta.cos() - y * theta.sin())).abs() < 1e-5);
    assert!((rotated[3][2] - (gt[3][2] + theta)).abs() < 1e-5);
    assert_eq!(
        samples[0].rotated_ground_truth(2).unwrap(),
        gt,
        "no rotation: the original"
    );
    for fault in ["camera", "size", "length", "key", "angle", "count"] {
        sample(&format!("bad_{fault}"), fault);
    }
    let err = validate(&root, N, 3).unwrap_err().to_string();
    for (fault, says) in [
        ("camera", "no CAM_R1 image"),
        (
            "size",
            "a 1280x720 image; the panorama is defined for 1920x1080",
        ),
        ("length", "expected [12]"),
        ("key", "no lane_keeping labels"),
        ("angle", "outside the panorama"),
        ("count", "2 rotated views listed, training takes 3"),
    ] {
        assert!(
            err.contains(&format!("bad_{fault}")) && err.contains(says),
            "{fault}: {err}"
        );
    }
    assert!(err.contains("6 of 7 samples are unusable"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}
