//! The planner against the PyTorch reference of tools/make_golden.py (fixtures committed under
//! tests/fixtures/golden): selected trajectory, top-k set, and intermediate tensors.

mod common;

use std::collections::BTreeSet;
use std::path::PathBuf;

use common::{assert_close, engine, golden};
use dsup_wgpu::gpu::Liveness;
use dsup_wgpu::model::{
    EgoStatus, Frame, FrameImages, Intermediate, Overrides, Planner, PlannerOptions, RgbImage,
};
use dsup_wgpu::{Engine, EngineOptions, Precision};
use safetensors::SafeTensors;

fn fixture(name: &str) -> PathBuf {
    golden::fixture("golden", name)
}

fn cases() -> golden::Cases {
    golden::Cases::load("golden")
}

fn planner(batch: usize, cache: bool) -> Planner {
    let opts = PlannerOptions {
        batch,
        cache_vocabulary: cache,
        ..Default::default()
    };
    Planner::load(engine(), &fixture("weights.safetensors"), &opts).expect("golden weights load")
}

#[test]
fn selected_trajectory_and_top_k_match_pytorch() {
    let cases = cases();
    let frames = cases.frames();
    // Batch 2 over 3 frames exercises a full and a partial batch.
    let p = planner(2, true);
    // The selections below are made with scratch buffers shared by liveness.
    let (separate, shared) = p.intermediate_bytes();
    assert!(
        shared < separate,
        "intermediates {shared} bytes shared, {separate} separate"
    );
    let plans = p.plan(&frames).expect("plan");
    let best = cases.i32("best_index");
    let topk = cases.i32("topk_idx");
    let traj = cases.f32("trajectory");
    let k = p.config().top_k;
    for (i, plan) in plans.iter().enumerate() {
        assert_eq!(
            plan.vocab_index as i32, best[i],
            "frame {i}: selected vocabulary index"
        );
        let got: BTreeSet<usize> = plan.top_k.iter().map(|c| c.vocab_index).collect();
        let want: BTreeSet<usize> = topk[i * k..(i + 1) * k]
            .iter()
            .map(|&v| v as usize)
            .collect();
        assert_eq!(got, want, "frame {i}: top-k set");
        let flat: Vec<f32> = plan.trajectory.iter().flatten().copied().collect();
        assert_eq!(
            flat,
            traj[i * flat.len()..(i + 1) * flat.len()],
            "frame {i}: trajectory"
        );
        assert_eq!(
            Some(plan.trajectory.clone()),
            p.vocabulary_entry(plan.vocab_index)
        );
    }
    assert_flags_compiled_as_tuned(engine());
}

/// Every pipeline of the kernels with epilogue flags (bias, addend, residual, activation) has
/// them compiled in exactly where the engine's tuning says so (`Tuning::compiled_flags`:
/// llvmpipe), and reads them from its uniform elsewhere.
fn assert_flags_compiled_as_tuned(e: &Engine) {
    let want = e.tuning().compiled_flags;
    let mut checked = 0;
    for (name, specs) in e.pipelines_per_kernel() {
        let flagged = dsup_wgpu::kernels::ALL
            .iter()
            .any(|k| k.name == name && k.source.contains("fn flag("));
        for spec in specs.iter().filter(|_| flagged) {
            let compiled = spec
                .entries()
                .any(|(n, v)| n == "FLAGS_COMPILED" && v == "1u");
            assert_eq!(compiled, want, "{name} {spec:?}");
            checked += 1;
        }
    }
    assert!(checked > 0, "no kernel with flags was compiled");
}

#[test]
fn f16_weights_select_the_same_trajectories_in_less_memory() {
    let cases = cases();
    let frames = cases.frames();
    // An engine of its own: a plan's bytes are what the engine allocated during its load, and
    // the other tests allocate on the shared engine at the same time.
    let own = Engine::new(&EngineOptions::default()).expect("a wgpu adapter");
    let load = |precision| {
        let opts = PlannerOptions {
            batch: 3,
            precision,
            ..Default::default()
        };
        Planner::load(&own, &fixture("weights.safetensors"), &opts).expect("golden weights load")
    };
    let full = load(Precision::F32);
    let half = load(Precision::F16);
    let best = cases.i32("best_index");
    for (i, plan) in half.plan(&frames).expect("plan").iter().enumerate() {
        assert_eq!(plan.vocab_index as i32, best[i], "frame {i}: f16 selection");
    }
    // Every GEMM, conv and attention weight halves; norms, biases and activations do not.
    assert!(
        half.gpu_bytes() < full.gpu_bytes(),
        "f16 plan {} bytes, f32 plan {} bytes",
        half.gpu_bytes(),
        full.gpu_bytes()
    );
}

/// The kernels a GPU runs (workgroup-memory GEMMs, convs and attention with activations from
/// storage buffers, subgroup LayerNorm and scoring), here on lavapipe: the same selections and top-k sets as
/// PyTorch, with f32 and with f16 weights. f16 arithmetic is checked on the trained demo model
/// (tests/demo_drives.rs): this random-weight model's best candidates are within 0.1-0.15% of
/// each other, and activations rounded to f16 select another on one of the three frames.
#[test]
fn the_gpu_tuned_kernels_select_pytorchs_trajectories() {
    let e = common::gpu_tuned_engine();
    let cases = cases();
    let frames = cases.frames();
    let best = cases.i32("best_index");
    let topk = cases.i32("topk_idx");
    for precision in [Precision::F32, Precision::F16] {
        let opts = PlannerOptions {
            batch: 2,
            precision,
            ..Default::default()
        };
        let p = Planner::load(e, &fixture("weights.safetensors"), &opts).expect("golden weights");
        let k = p.config().top_k;
        for (i, plan) in p.plan(&frames).expect("plan").iter().enumerate() {
            let what = format!("{precision:?} frame {i}");
            assert_eq!(plan.vocab_index as i32, best[i], "{what}: selection");
            if precision == Precision::F32 {
                let got: BTreeSet<usize> = plan.top_k.iter().map(|c| c.vocab_index).collect();
                let want: BTreeSet<usize> = topk[i * k..(i + 1) * k]
                    .iter()
                    .map(|&v| v as usize)
                    .collect();
                assert_eq!(got, want, "{what}: top-k set");
            }
        }
    }
    let compiled = e.pipelines_per_kernel();
    assert!(compiled.contains_key("matmul_staged"), "{compiled:?}");
    assert!(compiled.contains_key("attention_staged") && !compiled.contains_key("attention"));
    assert!(compiled.contains_key("conv2d_staged") && !compiled.contains_key("conv2d"));
    // No activation went through a texture mirror: only the storage-reading variants ran.
    for (mirrored, storage) in [
        ("layernorm_wide", "layernorm_wide_storage"),
        ("winograd_in", "winograd_in_storage"),
        ("winograd_out", "winograd_out_storage"),
        ("pool", "pool_storage"),
        ("space_to_depth", "space_to_depth_storage"),
    ] {
        assert!(
            compiled.contains_key(storage) && !compiled.contains_key(mirrored),
            "{storage}: {compiled:?}"
        );
    }
    assert!(
        !compiled.contains_key("layernorm"),
        "one invocation per row: {compiled:?}"
    );
    assert!(!compiled.contains_key("matmul_tex"), "{compiled:?}");
    assert_flags_compiled_as_tuned(e);
}

#[test]
fn intermediates_match_pytorch() {
    let cases = cases();
    let frames = cases.frames();
    let p = planner(1, true);
    let per = |name: &str, i: usize| {
        let all = cases.f32(name);
        let n = all.len() / frames.len();
        all[i * n..(i + 1) * n].to_vec()
    };
    assert_close(
        "vocabulary queries",
        &p.read_intermediate(Intermediate::VocabQueries).unwrap(),
        &cases.f32("vocab_queries"),
        1e-4,
        1e-4,
    );
    for (i, frame) in frames.iter().enumerate() {
        p.plan(std::slice::from_ref(frame)).unwrap();
        let read = |what| p.read_intermediate(what).unwrap();
        assert_close(
            &format!("frame {i} features"),
            &read(Intermediate::Features),
            &per("features", i),
            1e-4,
            1e-4,
        );
        assert_close(
            &format!("frame {i} memory"),
            &read(Intermediate::Memory),
            &per("memory", i),
            1e-4,
            1e-4,
        );
        assert_close(
            &format!("frame {i} decoded"),
            &read(Intermediate::Decoded),
            &per("decoded", i),
            2e-4,
            1e-4,
        );
        // The fixture scales the heads' last layers 12x (clear decisions), which also scales
        // the backbone's rounding: with Winograd F(4x4, 3x3) features within 1e-4, the logits
        // differ by up to 6.4e-4 here.
        assert_close(
            &format!("frame {i} logits"),
            &read(Intermediate::Logits),
            &per("logits", i),
            1e-3,
            1e-4,
        );
        assert_close(
            &format!("frame {i} scores"),
            &read(Intermediate::Scores),
            &per("scores", i),
            1e-3,
            1e-4,
        );
        // Refinement tensors follow top-k order, which only matters up to the set; compare by
        // vocabulary index.
        let plan = &p.plan(std::slice::from_ref(frame)).unwrap()[0];
        let want_idx = cases.i32("topk_idx");
        let k = plan.top_k.len();
        let want_scores = per("refine_scores", i);
        for c in &plan.top_k {
            let pos = want_idx[i * k..(i + 1) * k]
                .iter()
                .position(|&v| v as usize == c.vocab_index)
                .unwrap();
            let w = want_scores[pos];
            assert!(
                (c.refinement_score - w).abs() <= 1e-3 + 1e-4 * w.abs(),
                "frame {i} candidate {}: refinement score {} vs {w}",
                c.vocab_index,
                c.refinement_score
            );
        }
    }
}

#[test]
fn cached_vocabulary_branch_equals_per_frame_computation() {
    let cases = cases();
    let frames = cases.frames();
    let cached = planner(1, true);
    let fresh = planner(1, false);
    for f in &frames {
        let a = cached.plan(std::slice::from_ref(f)).unwrap();
        let b = fresh.plan(std::slice::from_ref(f)).unwrap();
        assert_eq!(a, b);
        assert_eq!(
            cached.read_intermediate(Intermediate::Decoded).unwrap(),
            fresh.read_intermediate(Intermediate::Decoded).unwrap()
        );
    }
}

/// Writes the golden weights with `edit` applied to their tensor list, to a temporary file.
fn edited_weights(tag: &str, edit: impl FnOnce(&mut Vec<common::TensorEntry>)) -> PathBuf {
    let out = std::env::temp_dir().join(format!("dsup-{tag}-{}.safetensors", std::process::id()));
    common::edit_safetensors(&fixture("weights.safetensors"), &out, |list, _| edit(list));
    out
}

fn load_error(path: &std::path::Path) -> String {
    match Planner::load(engine(), path, &PlannerOptions::default()) {
        Ok(_) => panic!("{} loaded but must not", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn loading_is_strict_and_names_the_tensor() {
    const NAME: &str = "_trajectory_head.transformer.layers.1.linear1.weight";
    let missing = edited_weights("missing", |l| l.retain(|t| t.0 != NAME));
    let err = load_error(&missing);
    assert!(err.contains(NAME) && err.contains("missing"), "{err}");

    let reshaped = edited_weights("reshaped", |l| {
        let t = l.iter_mut().find(|t| t.0 == NAME).unwrap();
        t.2 = vec![t.2[1], t.2[0]];
    });
    let err = load_error(&reshaped);
    assert!(err.contains(NAME) && err.contains("expected"), "{err}");

    let half = edited_weights("f16", |l| {
        let t = l.iter_mut().find(|t| t.0 == NAME).unwrap();
        t.1 = safetensors::Dtype::F16;
        t.3.truncate(t.3.len() / 2);
    });
    let err = load_error(&half);
    assert!(err.contains(NAME) && err.contains("F32"), "{err}");

    let extra = edited_weights("extra", |l| {
        l.push((
            "_trajectory_head.heads.imi.6.weight".into(),
            safetensors::Dtype::F32,
            vec![1],
            vec![0; 4],
        ));
    });
    let err = load_error(&extra);
    assert!(err.contains("_trajectory_head.heads.imi.6.weight"), "{err}");

    let truncated =
        std::env::temp_dir().join(format!("dsup-truncated-{}.safetensors", std::process::id()));
    let bytes = std::fs::read(fixture("weights.safetensors")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_error(&truncated);
    assert!(err.contains("safetensors"), "{err}");

    let not_weights = std::env::temp_dir().join(format!("dsup-garbage-{}.bin", std::process::id()));
    std::fs::write(&not_weights, b"this is not a weight file").unwrap();
    assert!(load_error(&not_weights).contains("not a valid safetensors"));
    for p in [missing, reshaped, half, extra, truncated, not_weights] {
        let _ = std::fs::remove_file(p);
    }
}

#[test]
fn bad_frames_are_reported_alone() {
    let cases = cases();
    let mut frames = cases.frames();
    let p = planner(2, true);
    frames[1].status.velocity[0] = f32::NAN;
    frames.push(Frame {
        images: FrameImages::Stitched(RgbImage::new(8, 8, vec![0; 192]).unwrap()),
        status: EgoStatus::default(),
    });
    let results = p.plan_each(&frames);
    assert!(results[0].is_ok() && results[2].is_ok());
    assert!(results[1]
        .as_ref()
        .unwrap_err()
        .to_string()
        .contains("non-finite"));
    assert!(results[3].as_ref().unwrap_err().to_string().contains("8x8"));
    let best = cases.i32("best_index");
    assert_eq!(results[0].as_ref().unwrap().vocab_index as i32, best[0]);
    assert_eq!(results[2].as_ref().unwrap().vocab_index as i32, best[2]);
    assert!(p.plan(&frames).is_err());
}

#[test]
fn input_already_on_the_gpu_gives_the_same_plans() {
    let cases = cases();
    let frames = cases.frames();
    let p = planner(2, true);
    let (shape, images) = cases.tensor("input.images");
    let mut nhwc4 = Vec::with_capacity(images.len() / 3 * 4);
    for px in images.chunks(3) {
        nhwc4.extend(px.iter().map(|&v| f32::from(v) / 255.0));
        nhwc4.push(0.0);
    }
    let input = engine()
        .upload_f32("app input", &nhwc4, &[shape[0], shape[1], shape[2], 4])
        .unwrap();
    let statuses: Vec<EgoStatus> = frames.iter().map(|f| f.status).collect();
    let from_gpu = p.plan_gpu_input(&input, &statuses).unwrap();
    assert_eq!(from_gpu, p.plan(&frames).unwrap());
    let wrong = engine()
        .upload_f32("wrong", &nhwc4, &[nhwc4.len()])
        .unwrap();
    assert!(p
        .plan_gpu_input(&wrong, &statuses)
        .unwrap_err()
        .to_string()
        .contains("expected"));
}

#[test]
fn refinement_heads_on_every_layer_when_asked() {
    let cases = cases();
    let frames = cases.frames();
    let opts = PlannerOptions {
        refine_all_layers: true,
        ..Default::default()
    };
    let p = Planner::load(engine(), &fixture("weights.safetensors"), &opts).unwrap();
    let (shape, _) = cases.tensor("refine_layer_logits");
    let (layers, k) = (shape[1], shape[3]);
    let all = cases.f32("refine_layer_logits");
    let topk = cases.i32("topk_idx");
    for (i, f) in frames.iter().enumerate() {
        let plan = &p.plan(std::slice::from_ref(f)).unwrap()[0];
        for layer in 0..layers {
            let got = p
                .read_intermediate(Intermediate::RefinementLayerLogits(layer))
                .unwrap();
            // Candidates in our order, mapped to the reference's order.
            let mut want = vec![0.0f32; 9 * k];
            for (pos, c) in plan.top_k.iter().enumerate() {
                let r = topk[i * k..(i + 1) * k]
                    .iter()
                    .position(|&v| v as usize == c.vocab_index)
                    .unwrap();
                for h in 0..9 {
                    want[h * k + pos] = all[((i * layers + layer) * 9 + h) * k + r];
                }
            }
            assert_close(
                &format!("frame {i} refinement layer {layer} logits"),
                &got,
                &want,
                2e-3,
                1e-4,
            );
        }
    }
    let plain = planner(1, true);
    assert!(plain
        .read_intermediate(Intermediate::RefinementLayerLogits(0))
        .is_err());
}

#[test]
fn features_left_in_a_backbone_buffer_survive_the_frame() {
    // At 512x128 the fixture's backbone ends on the 4x16 anchor grid, so nothing pools and the
    // features stay in a backbone buffer (as at full size): liveness must keep that one buffer
    // out of the sharing. Check it after the whole frame, against the memory step that read it:
    // memory = downscale(features) + keyval embedding, recomputed here in f64.
    let opts = PlannerOptions {
        overrides: Overrides {
            image_size: Some(dsup_wgpu::Size::new(512, 128)),
            ..Default::default()
        },
        ..Default::default()
    };
    let weights = fixture("weights.safetensors");
    let p = Planner::load(engine(), &weights, &opts).expect("golden weights load at 512x128");
    let mut seed = 99u32;
    let pixels: Vec<u8> = (0..512 * 128 * 3)
        .map(|_| {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 24) as u8
        })
        .collect();
    let frame = Frame {
        images: FrameImages::Stitched(RgbImage::new(512, 128, pixels).unwrap()),
        status: EgoStatus {
            driving_command: [0.0, 1.0, 0.0, 0.0],
            velocity: [4.0, 0.2],
            acceleration: [0.1, 0.0],
        },
    };
    p.plan(&[frame]).unwrap();
    let features = p.read_intermediate(Intermediate::Features).unwrap();
    let memory = p.read_intermediate(Intermediate::Memory).unwrap();
    let bytes = std::fs::read(&weights).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let get = |name: &str| -> (Vec<usize>, Vec<f32>) {
        let t = st.tensor(name).unwrap();
        (t.shape().to_vec(), bytemuck::pod_collect_to_vec(t.data()))
    };
    let (wshape, w) = get("downscale_layer.weight");
    let (_, bias) = get("downscale_layer.bias");
    let (kshape, keyval) = get("_keyval_embedding.weight");
    let (d, c, tokens) = (wshape[0], wshape[1], kshape[0]);
    assert_eq!(
        features.len(),
        tokens * c,
        "features are the 4x16 grid, unpooled"
    );
    let want: Vec<f32> = (0..tokens * d)
        .map(|i| {
            let (tok, o) = (i / d, i % d);
            let dot: f64 = (0..c)
                .map(|ch| f64::from(w[o * c + ch]) * f64::from(features[tok * c + ch]))
                .sum();
            (dot + f64::from(bias[o]) + f64::from(keyval[i])) as f32
        })
        .collect();
    assert_close(
        "memory from the features read after the frame",
        &memory,
        &want,
        1e-4,
        1e-4,
    );
}

#[test]
fn intermediates_share_memory_by_lifetimes_the_dispatches_imply() {
    let p = planner(2, true);
    let (schedule, plan) = p.memory_plan();
    // The check the planner ran at load passes on its own packing, which shares.
    plan.verify(schedule).expect("the planner's packing");
    let (separate, shared) = plan.footprint();
    assert!(
        shared < separate,
        "{shared} bytes shared, {separate} separate"
    );
    // Tensors read well after they are written: ending their lifetime at their first access
    // lets the packer give their buffer to a tensor written in between, which the check must
    // catch, naming the tensor.
    for label in [
        "memory",
        "refinement memory",
        "decoded",
        "candidate trajectories",
    ] {
        let short = plan.repacked(|ts| {
            let t = ts
                .iter_mut()
                .find(|t| t.label == label)
                .unwrap_or_else(|| panic!("no tensor '{label}'"));
            let Liveness::Spans(spans) = &t.live else {
                panic!("'{label}' is not a per-frame tensor: {:?}", t.live)
            };
            t.live = Liveness::Spans(vec![(spans[0].0, spans[0].0)]);
        });
        let err = short
            .verify(schedule)
            .expect_err(&format!("shortened '{label}' passed the check"))
            .to_string();
        assert!(err.contains(&format!("'{label}'")), "{err}");
    }
}

#[test]
fn profiled_planning_covers_every_batch_and_mixed_inputs() {
    let cases = cases();
    let mut frames = cases.frames();
    // A camera frame between the stitched ones: the batch of two mixes input kinds.
    let mut rng = common::Rng::new(5);
    let mut camera = || {
        let data: Vec<u8> = (0..1920 * 1080 * 3).map(|_| rng.below(256) as u8).collect();
        RgbImage::new(1920, 1080, data).unwrap()
    };
    let cameras = Frame {
        images: FrameImages::Cameras {
            left: camera(),
            front: camera(),
            right: camera(),
        },
        status: frames[0].status,
    };
    frames.insert(1, cameras);
    let single = planner(1, true);
    let want: Vec<_> = frames
        .iter()
        .map(|f| single.plan(std::slice::from_ref(f)).unwrap().remove(0))
        .collect();
    let p = planner(2, true);
    assert_eq!(p.plan(&frames).unwrap(), want, "batched plans");
    let (plans, timings) = p.plan_profiled(&frames).unwrap();
    assert_eq!(plans, want, "profiled plans");
    // Two batches: every dispatch of the frame twice, plus one preprocess per frame; the
    // mirror refreshes are timed entries of their own where the device allows it.
    let (copies, dispatches): (Vec<_>, Vec<_>) = timings.iter().partition(|t| t.bytes > 0.0);
    let per_batch = p.dispatch_count() - p.batch();
    assert_eq!(dispatches.len(), 2 * per_batch + frames.len());
    if p.engine().has_timestamps_between_commands() {
        // The same refreshes in both batches (each encoding starts with every mirror unknown),
        // whole texels, labelled by the stage of the dispatch that reads them.
        assert!(
            !copies.is_empty() && copies.len() % 2 == 0,
            "{} copies",
            copies.len()
        );
        let (first, second) = copies.split_at(copies.len() / 2);
        let bytes = |c: &[&dsup_wgpu::gpu::Timing]| c.iter().map(|t| t.bytes).sum::<f64>();
        assert_eq!(bytes(first), bytes(second));
        for c in &copies {
            assert_eq!(c.bytes % 16.0, 0.0, "{}", c.label);
            assert_eq!(c.label.part.as_deref(), Some("mirror_refresh"));
            assert_eq!(c.label.kernel, "copy");
        }
        assert!(copies
            .iter()
            .any(|t| t.label.stage.as_deref() == Some("backbone")));
    } else {
        assert!(copies.is_empty());
    }
    let parts: Vec<_> = dispatches
        .iter()
        .filter(|t| t.label.stage.as_deref() == Some("preprocess"))
        .map(|t| t.label.part.as_deref().unwrap_or(""))
        .collect();
    assert_eq!(parts, ["stitched", "cameras", "stitched", "stitched"]);
    assert!(timings
        .iter()
        .any(|t| t.label.to_string() == "stage1.layer1/self_attention/attention"));
}

/// The official input's SHA-256 per demo frame and its diagnostic rows
/// (tools/make_jpeg_fixtures.py --model-inputs).
fn official_inputs() -> (serde_json::Value, PathBuf) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/camera_input");
    let manifest = std::fs::read_to_string(dir.join("manifest.json")).expect("fixture");
    (serde_json::from_str(&manifest).unwrap(), dir)
}

fn check_official_input(what: &str, rgb: &[u8], frame: &str) {
    use sha2::Digest;
    let (manifest, dir) = official_inputs();
    let hash: String = sha2::Sha256::digest(rgb)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    if hash == manifest[frame].as_str().unwrap() {
        return;
    }
    let rows = std::fs::read(dir.join(format!("{frame}_rows.rgb"))).unwrap();
    let row = 2048 * 3;
    let mut report = Vec::new();
    for (i, r) in manifest["diagnostic_rows"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let r = r.as_u64().unwrap() as usize;
        let (got, want) = (&rgb[r * row..(r + 1) * row], &rows[i * row..(i + 1) * row]);
        let differ = got.iter().zip(want).filter(|(a, b)| a != b).count();
        report.push(format!("row {r}: {differ} bytes differ"));
    }
    panic!(
        "{what} of frame {frame} is not the official input: {}",
        report.join(", ")
    );
}

#[test]
fn jpeg_cameras_give_the_official_model_input_bit_for_bit() {
    // The R34 input size; the golden model pools the larger feature map to its anchor grid.
    let opts = PlannerOptions {
        overrides: Overrides {
            image_size: Some(dsup_wgpu::Size::new(2048, 512)),
            ..Default::default()
        },
        ..Default::default()
    };
    let p = Planner::load(engine(), &fixture("weights.safetensors"), &opts).unwrap();
    let frames = dsup_wgpu::io::frames::list_frames(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/frames"),
    )
    .unwrap();
    assert_eq!(frames.len(), 3);
    for entry in &frames {
        let three = dsup_wgpu::io::frames::load_frame(entry, None).unwrap();
        let panorama = dsup_wgpu::io::frames::load_panorama(entry, 0.0).unwrap();
        for (what, frame) in [
            ("three-camera input", three),
            ("0-degree panorama", panorama),
        ] {
            p.plan(std::slice::from_ref(&frame)).unwrap();
            let input = p.read_intermediate(Intermediate::Input).unwrap();
            // The preprocess writes v / 255 for 8-bit v and a zero fourth channel.
            let rgb: Vec<u8> = input
                .chunks_exact(4)
                .flat_map(|px| px[..3].iter().map(|v| (v * 255.0).round() as u8))
                .collect();
            check_official_input(what, &rgb, &entry.id);
        }
    }
}

#[test]
fn two_batches_can_be_in_flight() {
    let cases = cases();
    let frames = cases.frames();
    let p = planner(2, true);
    let want = p.plan(&frames).unwrap();
    let first = p.submit(&frames[..2]).unwrap();
    let second = p.submit(&frames[2..]).unwrap();
    let err = p
        .submit(&frames[..1])
        .err()
        .expect("a third batch must wait");
    assert!(err.to_string().contains("already recorded"), "{err}");
    assert_eq!((first.len(), second.len()), (2, 1));
    // Read in either order; each is its own batch's plans.
    let b = second.wait().unwrap();
    let a = first.wait().unwrap();
    assert_eq!([a, b].concat(), want);
    // An abandoned batch gives its readback back.
    drop(p.submit(&frames[..1]).unwrap());
    let again = p.submit(&frames[1..3]).unwrap();
    let also = p.submit(&frames[..1]).unwrap();
    assert_eq!(also.wait().unwrap()[0], want[0]);
    assert_eq!(again.wait().unwrap(), want[1..3]);
    assert!(p.submit(&frames).is_err(), "more frames than a batch");
    assert!(p.submit(&[]).is_err());
}
