//! The workgroup-memory GEMM that GPUs run (`shaders/matmul_staged.wgsl`), forced on this
//! adapter, against the CPU reference: the tiles the GPU policy picks and an awkward one, every
//! staging depth, K that is not a multiple of the depth, ragged M and N, strided views, batches,
//! the epilogues and the row partials; the f16 variant against the reference on f16-rounded
//! operands. Tolerance: f32 as the register kernel (1e-5 * sqrt(K) absolute plus 1e-5
//! relative); f16 below.

use dsup_wgpu::kernels::matmul::{BLayout, Matmul, MatmulIo, Staging, Tiles};
use dsup_wgpu::{AdapterClass, Precision};

use super::matmul::{check, check_row_partials};
use crate::common::reference;
use crate::common::{assert_close, engine, gpu_tuned_engine, Rng};

fn tiles(tm: u32, tn: u32, wg_x: u32, wg_y: u32) -> Tiles {
    Tiles { tm, tn, wg_x, wg_y }
}

/// The GPU policy's two tiles (see `Tiles::for_problem`) and one with odd rows and a small
/// workgroup, whose tiles do not divide the staging loops evenly.
fn staged_tiles() -> [Tiles; 3] {
    [tiles(4, 4, 16, 16), tiles(8, 8, 16, 16), tiles(3, 8, 4, 2)]
}

fn staged(bk4: u32) -> Staging {
    Staging::Workgroup { bk4, f16: false }
}

#[test]
fn every_tile_and_depth_equals_the_reference() {
    let shapes = [(1, 4, 4), (45, 72, 132), (130, 200, 36), (300, 36, 260)];
    let mut seed = 700;
    for t in staged_tiles() {
        for bk4 in [1, 2, 4] {
            for (i, &(m, n, k)) in shapes.iter().enumerate() {
                let p = Matmul::new(m, n, k)
                    .b_layout(BLayout::RowMajor)
                    .with_tiles(t)
                    .with_staging(staged(bk4))
                    .relu(i % 2 == 1);
                check(p, i != 2, seed);
                seed += 1;
            }
        }
    }
}

#[test]
fn epilogues_views_and_batches() {
    let t = tiles(4, 4, 16, 16);
    let base = |m, n, k| {
        Matmul::new(m, n, k)
            .b_layout(BLayout::RowMajor)
            .with_tiles(t)
            .with_staging(staged(Staging::depth_for(t)))
    };
    // GELU's tails; a column slice of a wider A into a slice of a wider C (C unaligned, so the
    // stores go column by column); three problems with their own A and C and a shared B.
    check(base(77, 140, 36).gelu(true), true, 720);
    check(base(40, 24, 32).a_view(96, 64).c_view(50, 9), true, 721);
    check(base(11, 12, 16).batched(3, 176, 0, 133), true, 722);
    check(base(11, 12, 16).batched(2, 176, 192, 132), false, 723);

    // A residual shared by every problem, then ReLU.
    let e = engine();
    let mut rng = Rng::new(724);
    let (m, n, k, batch) = (70, 36, 20, 3);
    let a = rng.vec(batch * m * k, -1.0, 1.0);
    let b = rng.vec(k * n, -1.0, 1.0);
    let bias = rng.vec(n, -1.0, 1.0);
    let r = rng.vec(m * n, -1.0, 1.0);
    let up = |v: &[f32]| e.upload_f32("t", v, &[v.len()]).unwrap();
    let c = e.tensor("c", &[batch * m * n]).unwrap();
    let p = base(m, n, k).batched(batch, m * k, 0, m * n);
    let (ta, tb, tbias, tr) = (up(&a), up(&b), up(&bias), up(&r));
    let io = MatmulIo::new(&ta, &tb, &c).bias(Some(&tbias)).addend(&tr);
    let d = p.relu(true).build(e, io).unwrap();
    e.run(&[&d]).unwrap();
    let mut want = vec![0.0; batch * m * n];
    reference::matmul(&p, &a, &b, Some(&bias), &mut want);
    for (i, w) in want.iter_mut().enumerate() {
        *w = (*w + r[i % (m * n)]).max(0.0);
    }
    let got = e.read_f32(&c).unwrap();
    assert_close("staged matmul + addend", &got, &want, 1e-4, 1e-5);
}

#[test]
fn row_partials_match_the_register_layout() {
    for (i, t) in staged_tiles().into_iter().enumerate() {
        let seed = 740 + i as u64;
        // Groups of 32 columns: whole partials for tiles 4 and 8 columns wide.
        check_row_partials(150, 36, 32, 3, Some(t), staged(Staging::depth_for(t)), seed);
    }
}

#[test]
fn what_cannot_be_staged_is_an_error() {
    let e = engine();
    let t = e.tensor("t", &[4096]).unwrap();
    let w = e
        .upload_weights("w", &[0.5; 64], &[64], Precision::F32)
        .unwrap();
    let forced = |m, n, k| {
        Matmul::new(m, n, k)
            .b_layout(BLayout::RowMajor)
            .with_staging(staged(2))
    };
    for (what, p, a) in [
        ("K not a multiple of 4", forced(4, 4, 6), &t),
        (
            "a transposed B",
            forced(4, 4, 4).b_layout(BLayout::Transposed),
            &t,
        ),
        ("A without a buffer", forced(4, 4, 4), &w),
    ] {
        let err = p
            .build(e, MatmulIo::new(a, &t, &t))
            .unwrap_err()
            .to_string();
        assert!(err.contains("workgroup staging"), "{what}: {err}");
    }
}

#[test]
fn the_gpu_tuning_stages_and_multiplies_in_f16_when_asked() {
    let e = gpu_tuned_engine();
    let tuning = e.tuning();
    assert_eq!(tuning.class, AdapterClass::Gpu);
    assert!(tuning.workgroup_memory);
    let a = e.tensor("a", &[64 * 32]).unwrap();
    let c = e.tensor("c", &[64 * 16]).unwrap();
    let p = Matmul::new(64, 16, 32).b_layout(BLayout::RowMajor);
    let choice = |b| p.effective_staging(e, &MatmulIo::new(&a, b, &c)).unwrap();
    let w32 = e
        .upload_weights("w32", &[0.25; 512], &[32, 16], Precision::F32)
        .unwrap();
    let w16 = e
        .upload_weights("w16", &[0.25; 512], &[32, 16], Precision::F16)
        .unwrap();
    let w16_arithmetic = e
        .upload_weights("w16a", &[0.25; 512], &[32, 16], Precision::F16Arithmetic)
        .unwrap();
    let depth = Staging::depth_for(p.effective_tiles(e));
    assert_eq!(
        choice(&w32),
        Staging::Workgroup {
            bk4: depth,
            f16: false
        }
    );
    // f16 storage alone keeps f32 arithmetic; F16Arithmetic opts into f16 multiplies.
    assert_eq!(
        choice(&w16),
        Staging::Workgroup {
            bk4: depth,
            f16: false
        }
    );
    assert!(tuning.f16_arithmetic);
    assert_eq!(
        choice(&w16_arithmetic),
        Staging::Workgroup {
            bk4: depth,
            f16: true
        }
    );
    // The software tuning of the shared engine keeps register tiles.
    let sw = engine();
    let (a2, c2) = (
        sw.tensor("a", &[64 * 32]).unwrap(),
        sw.tensor("c", &[64 * 16]).unwrap(),
    );
    let w = sw
        .upload_weights("w", &[0.25; 512], &[32, 16], Precision::F32)
        .unwrap();
    let io = MatmulIo::new(&a2, &w, &c2);
    assert_eq!(p.effective_staging(sw, &io).unwrap(), Staging::Registers);
}

/// f16 staging: A rounded to f16 on staging, B stored as f16 weights, four products summed in
/// f16, the running sums in f32. The reference sums the same f16-rounded operands in f64; each
/// element may differ by the f16 rounding of the four-product sums, bounded by
/// 2^-9 * sum_k |a_k b_k| (three f16 roundings of at most half an ulp, 2^-11 each, with room),
/// plus the f32 terms.
#[test]
fn f16_staging_is_within_f16_rounding_of_the_reference() {
    let e = engine();
    if !e.features().contains(wgpu::Features::SHADER_F16) {
        panic!("this adapter has no SHADER_F16 (lavapipe has it): the f16 kernel is untested");
    }
    let round =
        |v: &[f32]| -> Vec<f32> { v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect() };
    for (i, &(m, n, k, t)) in [
        (45, 72, 132, tiles(4, 4, 16, 16)),
        (130, 136, 68, tiles(8, 8, 16, 16)),
        (9, 40, 260, tiles(3, 8, 4, 2)),
    ]
    .iter()
    .enumerate()
    {
        let mut rng = Rng::new(760 + i as u64);
        let a = rng.vec(m * k, -2.0, 2.0);
        let b = rng.vec(k * n, -1.0, 1.0);
        let bias = rng.vec(n, -1.0, 1.0);
        let ta = e.upload_f32("a", &a, &[m * k]).unwrap();
        let tb = e.upload_weights("b", &b, &[k, n], Precision::F16).unwrap();
        let tbias = e.upload_f32("bias", &bias, &[n]).unwrap();
        let c = e.tensor("c", &[m * n]).unwrap();
        let p = Matmul::new(m, n, k)
            .b_layout(BLayout::RowMajor)
            .with_tiles(t)
            .with_staging(Staging::Workgroup {
                bk4: Staging::depth_for(t),
                f16: true,
            });
        let d = p
            .build(e, MatmulIo::new(&ta, &tb, &c).bias(Some(&tbias)))
            .unwrap();
        e.run(&[&d]).unwrap();
        let got = e.read_f32(&c).unwrap();
        let (a16, b16) = (round(&a), round(&b));
        let mut off_unrounded = 0.0f64;
        for r in 0..m {
            for col in 0..n {
                let terms = (0..k).map(|q| f64::from(a16[r * k + q]) * f64::from(b16[q * n + col]));
                let exact: f64 = terms.clone().sum::<f64>() + f64::from(bias[col]);
                let magnitude: f64 = terms.map(f64::abs).sum();
                let bound = magnitude * 2f64.powi(-9) + 1e-5 * (k as f64).sqrt();
                let err = (f64::from(got[r * n + col]) - exact).abs();
                assert!(
                    err <= bound,
                    "{m}x{n}x{k} {t:?}: C[{r},{col}] = {} against {exact} (error {err:e}, bound {bound:e})",
                    got[r * n + col]
                );
                let unrounded: f64 = (0..k)
                    .map(|q| f64::from(a[r * k + q]) * f64::from(b16[q * n + col]))
                    .sum::<f64>()
                    + f64::from(bias[col]);
                off_unrounded = off_unrounded.max((f64::from(got[r * n + col]) - unrounded).abs());
            }
        }
        // A rounded to f16 moves outputs by ~1e-3 here, far beyond f32 rounding: the f16 path
        // ran, not the f32 one.
        assert!(
            off_unrounded > 1e-4,
            "{m}x{n}x{k}: within {off_unrounded:e} of f32 arithmetic on unrounded A"
        );
    }
}
