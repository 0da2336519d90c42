//! The V2-99 and ViT-L backbones against the PyTorch reference of tools/make_golden.py and
//! tools/golden_backbones.py (narrow fixtures under tests/fixtures/golden_vov and golden_vit):
//! selected trajectory, top-k set, features, memory and logits; and the ViT's positional
//! table against `torch.nn.functional.interpolate` (tests/fixtures/pos_embed.safetensors).

mod common;

use std::collections::BTreeSet;

use common::golden::{fixture, Cases};
use common::{assert_close, engine};
use dsup_wgpu::model::backbone::pos_embed;
use dsup_wgpu::model::config::BackboneKind;
use dsup_wgpu::model::{Intermediate, Planner, PlannerOptions};
use dsup_wgpu::{Engine, Precision};

fn planner(set: &str, batch: usize, precision: Precision) -> Planner {
    planner_on(engine(), set, batch, precision)
}

fn planner_on(e: &Engine, set: &str, batch: usize, precision: Precision) -> Planner {
    let opts = PlannerOptions {
        batch,
        precision,
        ..Default::default()
    };
    Planner::load(e, &fixture(set, "weights.safetensors"), &opts)
        .unwrap_or_else(|err| panic!("{set} weights load: {err}"))
}

/// Selected vocabulary index, top-k set and trajectory of every frame equal the reference's.
fn selections_match(set: &str, batch: usize, precision: Precision) {
    selections_match_on(engine(), set, batch, precision)
}

fn selections_match_on(e: &Engine, set: &str, batch: usize, precision: Precision) {
    let cases = Cases::load(set);
    let frames = cases.frames();
    let p = planner_on(e, set, batch, precision);
    let plans = p.plan(&frames).expect("plan");
    let (best, topk, traj) = (
        cases.i32("best_index"),
        cases.i32("topk_idx"),
        cases.f32("trajectory"),
    );
    let k = p.config().top_k;
    for (i, plan) in plans.iter().enumerate() {
        let what = format!(
            "{set} {precision:?} batch {batch} frame {i} ({:?} tuning)",
            e.tuning().class
        );
        assert_eq!(plan.vocab_index as i32, best[i], "{what}: selected index");
        let got: BTreeSet<usize> = plan.top_k.iter().map(|c| c.vocab_index).collect();
        let want: BTreeSet<usize> = topk[i * k..(i + 1) * k]
            .iter()
            .map(|&v| v as usize)
            .collect();
        assert_eq!(got, want, "{what}: top-k set");
        let flat: Vec<f32> = plan.trajectory.iter().flatten().copied().collect();
        assert_eq!(
            flat,
            traj[i * flat.len()..(i + 1) * flat.len()],
            "{what}: trajectory"
        );
    }
}

/// Features (against the reference in float64), memory, logits and scores (against float32)
/// of each frame within `tol` (absolute and relative, in that order).
fn intermediates_match(set: &str, tol: [f32; 4]) {
    let cases = Cases::load(set);
    let frames = cases.frames();
    let p = planner(set, 1, Precision::F32);
    let [features, memory, logits, scores] = tol;
    for (i, frame) in frames.iter().enumerate() {
        p.plan(std::slice::from_ref(frame)).unwrap();
        let read = |what| p.read_intermediate(what).unwrap();
        let check = |name: &str, what, tol: f32| {
            assert_close(
                &format!("{set} frame {i} {name}"),
                &read(what),
                &cases.per_frame(name, i, frames.len()),
                tol,
                tol,
            )
        };
        check("features.f64", Intermediate::Features, features);
        check("memory", Intermediate::Memory, memory);
        check("logits", Intermediate::Logits, logits);
        check("scores", Intermediate::Scores, scores);
    }
}

#[test]
fn vov_selects_the_reference_trajectories() {
    let p = planner("golden_vov", 1, Precision::F32);
    assert_eq!(p.config().backbone, BackboneKind::Vov);
    selections_match("golden_vov", 1, Precision::F32);
    // A full and a partial batch.
    selections_match("golden_vov", 2, Precision::F32);
}

#[test]
fn vit_selects_the_reference_trajectories() {
    let p = planner("golden_vit", 1, Precision::F32);
    assert_eq!(p.config().backbone, BackboneKind::Vit);
    selections_match("golden_vit", 1, Precision::F32);
    selections_match("golden_vit", 3, Precision::F32);
}

/// Both backbones through the kernels a GPU runs (workgroup-memory GEMMs, convs and attention,
/// subgroup reductions), here on lavapipe.
#[test]
fn gpu_tuned_kernels_select_the_reference_trajectories() {
    let gpu = common::gpu_tuned_engine();
    selections_match_on(gpu, "golden_vov", 2, Precision::F32);
    selections_match_on(gpu, "golden_vit", 2, Precision::F32);
    let compiled = gpu.pipelines_per_kernel();
    for kernel in ["conv2d_staged", "matmul_staged", "attention_staged"] {
        assert!(compiled.contains_key(kernel), "{kernel}: {compiled:?}");
    }
}

/// f16 weight storage moves a backbone's features by what rounding its weights to f16 moves
/// them in PyTorch (the fixture's `features.f16_weights`), give or take: at most 1.5x that. The
/// random V2-99 is very sensitive to its weights (f16 rounding moves its features by 0.36, at a
/// standard deviation of 0.66), so only the ViT's selections are expected to survive f16.
#[test]
fn f16_weights_move_features_as_far_as_pytorch_says() {
    for set in ["golden_vov", "golden_vit"] {
        let cases = Cases::load(set);
        let frames = cases.frames();
        let p = planner(set, 1, Precision::F16);
        let worst = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max)
        };
        for (i, frame) in frames.iter().enumerate() {
            p.plan(std::slice::from_ref(frame)).unwrap();
            let got = p.read_intermediate(Intermediate::Features).unwrap();
            let f32_ref = cases.per_frame("features", i, frames.len());
            let f16_ref = cases.per_frame("features.f16_weights", i, frames.len());
            let (ours, theirs) = (worst(&got, &f32_ref), worst(&f16_ref, &f32_ref));
            assert!(
                ours.is_finite() && ours <= 1.5 * theirs + 1e-5,
                "{set} frame {i}: f16 weights moved the features by {ours}, PyTorch's by {theirs}"
            );
        }
    }
    selections_match("golden_vit", 2, Precision::F16);
}

/// The V2-99 fixture's input (360x104) is not a multiple of 32: its ceil-mode pools see odd
/// sizes (90x26 -> 45x13 -> 22x6 -> 11x3), and its stem sees BGR. Its 45-conv chains amplify
/// rounding: PyTorch's own float32 features are 2.5e-4 from float64, its scores 3.9e-3 (the
/// 6 x log of the sigmoid mix scales differences), so the bounds sit just above those.
#[test]
fn vov_intermediates_match_pytorch() {
    intermediates_match("golden_vov", [4e-4, 5e-4, 2e-3, 5e-3]);
}

/// Measured: features 1.9e-6 from float64, logits 3.1e-5, scores 1e-5.
#[test]
fn vit_intermediates_match_pytorch() {
    intermediates_match("golden_vit", [1e-5, 1e-5, 1e-4, 1e-4]);
}

/// The positional table resized on the CPU at load equals PyTorch's bicubic `interpolate` with
/// DINOv2's scale factors: down (37 -> 16, 8, 5) and up (37 -> 40, 50; 9 -> 16), the table's own
/// square kept as it is, and a 1x1 grid. PyTorch in float64 to the last f32 bit; the official
/// float32 interpolation, whose coordinate rounding alone is worth 1.1e-5, within 2e-5.
#[test]
fn positional_table_resize_matches_torch_interpolate() {
    let bytes = std::fs::read(fixture("", "pos_embed.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let get = |name: &str| -> (Vec<usize>, Vec<f32>) {
        let t = st.tensor(name).unwrap();
        let data = match t.dtype() {
            safetensors::Dtype::F64 => bytemuck::pod_collect_to_vec::<u8, f64>(t.data())
                .into_iter()
                .map(|v| v as f32)
                .collect(),
            _ => bytemuck::pod_collect_to_vec(t.data()),
        };
        (t.shape().to_vec(), data)
    };
    let mut checked = 0;
    for name in st.names() {
        let Some((table, grid)) = name.split_once('.') else {
            continue;
        };
        let (grid, f64_reference) = match grid.strip_suffix(".f64") {
            Some(g) => (g, true),
            None => (grid, false),
        };
        let (rows, cols) = grid.split_once('x').unwrap();
        let (rows, cols): (usize, usize) = (rows.parse().unwrap(), cols.parse().unwrap());
        let (shape, data) = get(table);
        let dim = shape[2];
        let side = pos_embed::grid_side(shape[1]).unwrap();
        let got = pos_embed::resize(&data, side, dim, (rows, cols));
        let (want_shape, want) = get(name);
        assert_eq!(want_shape, [1, 1 + rows * cols, dim], "{name}");
        let tol = if f64_reference { 1e-7 } else { 2e-5 };
        assert_close(name, &got, &want, tol, tol);
        checked += 1;
    }
    assert_eq!(checked, 14);
}

/// Prints each fixture's worst differences (the tolerances above come from these).
#[test]
#[ignore]
fn report_intermediate_errors() {
    for (set, precision) in [
        ("golden_vov", Precision::F32),
        ("golden_vit", Precision::F32),
        ("golden_vov", Precision::F16),
        ("golden_vit", Precision::F16),
    ] {
        let cases = Cases::load(set);
        let frames = cases.frames();
        let p = planner(set, 1, precision);
        for (i, frame) in frames.iter().enumerate() {
            p.plan(std::slice::from_ref(frame)).unwrap();
            for (name, what) in [
                ("features", Intermediate::Features),
                ("features.f64", Intermediate::Features),
                ("memory", Intermediate::Memory),
                ("logits", Intermediate::Logits),
                ("scores", Intermediate::Scores),
            ] {
                let got = p.read_intermediate(what).unwrap();
                let want = cases.per_frame(name, i, frames.len());
                let worst = got
                    .iter()
                    .zip(&want)
                    .filter(|(a, b)| a.is_finite() && b.is_finite())
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                eprintln!("{set} {precision:?} frame {i} {name}: max abs difference {worst:.3e}");
            }
        }
    }
}

/// The command line on V2-99 and ViT weights: camera frames in batches of 1 and 2 (the same
/// plans), f16, `--rotate`, `augment` views planned with `--stitched` (the 0-degree view is the
/// official input, so the same plans), and `robustness`.
#[test]
fn every_command_runs_on_every_backbone() {
    use common::cli::{dsup, scratch, text};
    let parse = |o: &std::process::Output| -> Vec<serde_json::Value> {
        assert!(o.status.success(), "{}", text(&o.stderr));
        text(&o.stdout)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    for set in ["golden_vov", "golden_vit"] {
        let weights = fixture(set, "weights.safetensors");
        let w = weights.to_str().unwrap();
        let cfg = planner(set, 1, Precision::F32).config().clone();
        let size = format!("{}x{}", cfg.image_width, cfg.image_height);
        let infer = |extra: &[&str]| {
            let mut args = vec!["infer", "examples/frames", "--weights", w];
            args.extend_from_slice(extra);
            parse(&dsup(&args))
        };
        let one = infer(&[]);
        assert_eq!(one.len(), 3, "{set}");
        let two = infer(&["--batch", "2"]);
        for (a, b) in one.iter().zip(&two) {
            assert_eq!(a["vocab_index"], b["vocab_index"], "{set}: batch 2");
            assert_eq!(a["score"], b["score"], "{set}: batch 2");
        }
        assert_eq!(infer(&["--precision", "f16"]).len(), 3, "{set}: f16");
        let rotated = infer(&["--rotate", "10"]);
        assert!(rotated.iter().all(|r| r["trajectory_original"].is_array()));

        let out = scratch(&format!("backbone-{set}"));
        let views = out.join("views");
        let o = dsup(&[
            "augment",
            "examples/frames",
            "--angle",
            "0",
            "--image-size",
            &size,
            "--output",
            views.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{set} augment: {}", text(&o.stderr));
        let stitched = parse(&dsup(&[
            "infer",
            views.to_str().unwrap(),
            "--stitched",
            "--weights",
            w,
        ]));
        for (a, b) in one.iter().zip(&stitched) {
            assert_eq!(a["vocab_index"], b["vocab_index"], "{set}: 0-degree view");
            assert_eq!(a["score"], b["score"], "{set}: 0-degree view");
        }
        let report = out.join("robustness");
        let o = dsup(&[
            "robustness",
            "examples/frames",
            "--angles",
            "-10,0,10",
            "--weights",
            w,
            "--output",
            report.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{set} robustness: {}", text(&o.stderr));
        assert!(report.join("robustness.json").is_file());
    }
}
