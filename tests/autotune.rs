//! The tile tuner on lavapipe, with its own kernels and with the GPU ones (`--tuning gpu`): a
//! load measures the shapes the model needs and keeps the winners on disk, a later load reuses
//! them without measuring, the plans equal the reference model's either way, and a table that
//! names tiles the kernels do not offer is not followed.

mod common;

use common::golden::{fixture, Cases};
use dsup_wgpu::gpu::{AutotuneMode, GemmShape, TuneShape};
use dsup_wgpu::kernels::attention::AttentionBackward;
use dsup_wgpu::kernels::matmul::{BLayout, Tiles};
use dsup_wgpu::model::{Planner, PlannerOptions};
use dsup_wgpu::{AdapterClass, Engine, EngineOptions};

/// A fresh engine (measured choices are set before anything is built) keeping its table in
/// `dir`.
fn engine(class: AdapterClass, mode: AutotuneMode, dir: &std::path::Path) -> Engine {
    Engine::new(&EngineOptions {
        tuning: Some(class),
        pipeline_cache_dir: Some(dir.to_path_buf()),
        autotune: mode,
        ..Default::default()
    })
    .expect("a wgpu adapter (install lavapipe)")
}

/// Plans the R34 golden frames and checks the selected trajectories against the reference's.
fn plans_match_the_reference(e: &Engine) -> Planner {
    let cases = Cases::load("golden");
    let planner = Planner::load(
        e,
        &fixture("golden", "weights.safetensors"),
        &PlannerOptions::default(),
    )
    .expect("golden weights load");
    let best = cases.i32("best_index");
    for (i, plan) in planner
        .plan(&cases.frames())
        .expect("plan")
        .iter()
        .enumerate()
    {
        assert_eq!(
            plan.vocab_index as i32, best[i],
            "frame {i}: selected index"
        );
    }
    planner
}

fn measures_persists_and_reuses(class: AdapterClass) {
    let dir = tempfile::tempdir().unwrap();
    let first = engine(class, AutotuneMode::Measure, dir.path());
    plans_match_the_reference(&first);
    let table = first.autotune().expect("a table");
    let choices = table.choices();
    let kinds = |prefix: &str| choices.keys().filter(|k| k.starts_with(prefix)).count();
    assert!(
        kinds("gemm ") >= 5 && kinds("attention ") >= 2,
        "{class:?}: shapes measured {:?}",
        choices.keys()
    );
    assert!(
        table.candidates_measured() > choices.len(),
        "{class:?}: candidates timed"
    );
    let path = table.path().expect("kept on disk").to_path_buf();
    let on_disk: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(
        on_disk["choices"].as_object().map(|o| o.len()),
        Some(choices.len()),
        "{}",
        path.display()
    );

    // A second process on the same adapter: every shape is in the table, nothing is timed.
    for mode in [AutotuneMode::Measure, AutotuneMode::Reuse] {
        let again = engine(class, mode, dir.path());
        plans_match_the_reference(&again);
        let reused = again.autotune().unwrap();
        assert_eq!(reused.candidates_measured(), 0, "{class:?} {mode:?}");
        assert_eq!(reused.choices(), choices, "{class:?} {mode:?}");
    }

    // Another tuning is another table: the GPU kernels never take llvmpipe's tiles.
    let other = match class {
        AdapterClass::Gpu => AdapterClass::Llvmpipe,
        _ => AdapterClass::Gpu,
    };
    let foreign = engine(other, AutotuneMode::Reuse, dir.path());
    assert!(foreign.autotune().unwrap().choices().is_empty());
}

#[test]
fn llvmpipe_tiles_are_measured_kept_and_reused() {
    measures_persists_and_reuses(AdapterClass::Llvmpipe);
}

#[test]
fn gpu_tiles_are_measured_kept_and_reused() {
    measures_persists_and_reuses(AdapterClass::Gpu);
}

/// A table whose choice is not among the candidates (an older build's, or edited by hand) is
/// ignored for that shape: the built-in rules decide.
#[test]
fn a_choice_outside_the_candidates_is_not_followed() {
    let dir = tempfile::tempdir().unwrap();
    let e = engine(AdapterClass::Llvmpipe, AutotuneMode::Measure, dir.path());
    let shape = GemmShape {
        m: 300,
        n: 64,
        k: 32,
        batch: 1,
        row_major_b: true,
    };
    let table = e.autotune().unwrap();
    table.set_choice(&TuneShape::Gemm(shape), [3, 5, 7, 1], Vec::new());
    let product = dsup_wgpu::kernels::matmul::Matmul::new(300, 64, 32).b_layout(BLayout::RowMajor);
    let rules = Tiles::for_problem(&e, BLayout::RowMajor, 300, 64);
    assert_eq!(product.effective_tiles(&e), rules);
    let other = Tiles::candidates(&e, &shape)
        .into_iter()
        .find(|t| *t != rules)
        .expect("more than one candidate");
    table.set_choice(
        &TuneShape::Gemm(shape),
        [other.tm, other.tn, other.wg_x, other.wg_y],
        Vec::new(),
    );
    assert_eq!(product.effective_tiles(&e), other);

    // Attention's backward likewise: rows per invocation it does not offer are not taken.
    let backward = AttentionBackward::packed(40, 24, 2, 16, 1);
    let shape = TuneShape::AttentionBackward(backward.tune_shape());
    let rules = AttentionBackward::rows_per_invocation(&e, 16);
    table.set_choice(&shape, [5, 0, 0, 0], Vec::new());
    assert_eq!(backward.effective_rows(&e), rules);
    let other = AttentionBackward::candidates(&e, &backward.tune_shape())[1];
    table.set_choice(&shape, [other as u32, 0, 0, 0], Vec::new());
    assert_eq!(backward.effective_rows(&e), other);
}

/// A product larger than one binding (a head's hidden layer, whose C is never stored) is timed
/// on the rows that fit one, and gets a choice like any other.
#[test]
fn products_past_one_binding_are_measured_on_the_rows_that_fit() {
    let dir = tempfile::tempdir().unwrap();
    let e = engine(AdapterClass::Llvmpipe, AutotuneMode::Measure, dir.path());
    let limit = e.limits().max_storage_buffer_binding_size as usize;
    let shape = GemmShape {
        m: limit / (4 * 512) + 4096,
        n: 512,
        k: 8,
        batch: 1,
        row_major_b: true,
    };
    let table = e.autotune().unwrap();
    assert_eq!(table.choice(&TuneShape::Gemm(shape)), None);
    let measured = dsup_wgpu::kernels::tune::measure_missing(&e).unwrap();
    assert_eq!(measured.len(), 1);
    assert!(measured[0].chosen.is_some(), "{:?}", measured[0].error);
    assert!(table.failures().is_empty());
    assert!(table.choice(&TuneShape::Gemm(shape)).is_some());
}
