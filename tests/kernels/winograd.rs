use dsup_wgpu::gpu::{encode, Profiler};
use dsup_wgpu::kernels::conv2d::{Conv2d, ConvIo};
use dsup_wgpu::kernels::winograd::{
    transform_weights, Winograd3x3, WinogradIo, WinogradScratch, WinogradTile,
};
use dsup_wgpu::{Engine, Precision, Size};

use crate::common::{assert_close, every_engine, Rng};
use crate::conv2d::reference;

const TILES: [WinogradTile; 2] = [WinogradTile::F2x2, WinogradTile::F4x4];

/// Winograd F(2x2, 3x3) and F(4x4, 3x3) against the direct f64 convolution (3x3, stride 1,
/// padding 1).
/// On the software tuning (texture mirrors, read as storage and as sampled textures) and the GPU
/// one (storage reads, staged GEMMs).
fn check(
    batch: (usize, Option<usize>),
    size: (usize, usize),
    channels: (usize, usize),
    residual: bool,
    seed: u64,
) {
    for e in every_engine() {
        for tile in TILES {
            check_on(
                e,
                tile,
                batch,
                size,
                channels,
                residual,
                seed,
                (false, false),
            );
        }
    }
}

/// The Winograd conv and the direct one (3x3, stride 1, padding 1, ReLU) it must equal.
fn convs(
    tile: WinogradTile,
    batch: usize,
    per_pass: Option<usize>,
    size: Size,
    in_c: usize,
    out_c: usize,
) -> (Conv2d, Winograd3x3) {
    let direct = Conv2d {
        batch,
        input: size,
        in_c,
        out_c,
        kernel: 3,
        stride: 1,
        pad: 1,
        relu: true,
        tiles: None,
        staging: Default::default(),
    };
    let wino = Winograd3x3 {
        tile,
        batch,
        size,
        in_c,
        out_c,
        relu: true,
        max_images_per_pass: per_pass,
    };
    (direct, wino)
}

#[allow(clippy::too_many_arguments)]
fn check_on(
    e: &Engine,
    tile: WinogradTile,
    (batch, per_pass): (usize, Option<usize>),
    (h, w): (usize, usize),
    (in_c, out_c): (usize, usize),
    residual: bool,
    seed: u64,
    (v_texture, m_texture): (bool, bool),
) {
    let mut rng = Rng::new(seed);
    let (direct, wino) = convs(tile, batch, per_pass, Size::new(w, h), in_c, out_c);
    let x = rng.vec(batch * h * w * in_c, -1.0, 1.0);
    let wt = rng.vec(out_c * in_c * 9, -0.5, 0.5);
    let bias = rng.vec(out_c, -1.0, 1.0);
    let out_len = batch * h * w * out_c;
    let res = rng.vec(out_len, -1.0, 1.0);
    let u = transform_weights(tile, &wt, out_c, in_c);
    let tx = e.upload_f32("x", &x, &[x.len()]).unwrap();
    let tu = e
        .upload_weights("u", &u, &[u.len()], Precision::F32)
        .unwrap();
    let tb = e.upload_f32("b", &bias, &[out_c]).unwrap();
    let tr = e.upload_f32("r", &res, &[out_len]).unwrap();
    let to = e.tensor("o", &[out_len]).unwrap();
    let (v_len, m_len) = wino.scratch_len(e);
    let scratch_tensor = |label, len, texture| {
        if texture {
            e.texture_tensor(label, &[len]).unwrap()
        } else {
            e.tensor(label, &[len]).unwrap()
        }
    };
    let scratch = WinogradScratch {
        v: scratch_tensor("v", v_len, v_texture),
        m: scratch_tensor("m", m_len, m_texture),
    };
    let io = WinogradIo {
        conv: ConvIo {
            input: &tx,
            weight: &tu,
            bias: &tb,
            residual: residual.then_some(&tr),
            output: &to,
        },
        scratch: &scratch,
    };
    let work = wino.build(e, io).unwrap();
    e.run(&work.iter().collect::<Vec<_>>()).unwrap();
    let got = e.read_f32(&to).unwrap();
    let want = reference(&direct, &x, &wt, &bias, residual.then_some(&res[..]));
    // The transforms add and subtract up to 16 terms before and after the products.
    let taps = (9 * in_c) as f32;
    assert_close(
        &format!(
            "{wino:?} ({:?}, texture-only v {v_texture}, m {m_texture})",
            e.tuning().class
        ),
        &got,
        &want,
        1e-5 * taps.sqrt(),
        1e-5,
    );
}

#[test]
fn matches_direct_convolution_on_odd_and_even_sizes() {
    check((1, None), (8, 8), (4, 4), false, 1);
    check((2, None), (7, 9), (8, 12), true, 2);
    check((1, None), (1, 1), (4, 8), true, 3);
    check((1, None), (13, 2), (16, 4), false, 4);
    check((1, None), (6, 37), (12, 20), true, 5);
}

/// The products (M) as a texture-only tensor, stored into as textures by the GEMM and read as
/// mirrors by the output transform (llvmpipe's ResNet): the same convolution on both mirror
/// reads; a typed error where the tuning reads activations from storage buffers, and for a
/// texture-only transformed input (V), which its transform does not store into.
#[test]
fn texture_only_scratch_is_stored_into_and_read_as_textures() {
    for e in [crate::common::engine(), crate::common::sampled_engine()] {
        for tile in TILES {
            check_on(e, tile, (1, None), (7, 9), (8, 12), true, 8, (false, true));
            check_on(
                e,
                tile,
                (3, Some(2)),
                (5, 6),
                (4, 8),
                false,
                9,
                (false, true),
            );
        }
    }
    // Storage reads cannot feed texture-only products; a texture-only V is never stored into.
    let err = texture_scratch_error(crate::common::gpu_tuned_engine(), (false, true));
    assert!(err.contains("texture-only products"), "{err}");
    let err = texture_scratch_error(crate::common::engine(), (true, false));
    assert!(err.contains("transformed input needs a buffer"), "{err}");
}

/// The error of a 4x4 convolution whose scratch V and M are texture-only as `textures` says.
fn texture_scratch_error(e: &Engine, (v_texture, m_texture): (bool, bool)) -> String {
    let wino = Winograd3x3 {
        tile: WinogradTile::F4x4,
        batch: 1,
        size: Size::new(4, 4),
        in_c: 4,
        out_c: 4,
        relu: false,
        max_images_per_pass: None,
    };
    let (v_len, m_len) = wino.scratch_len(e);
    let scratch_tensor = |label, len, texture| {
        if texture {
            e.texture_tensor(label, &[len]).unwrap()
        } else {
            e.tensor(label, &[len]).unwrap()
        }
    };
    let x = e.tensor("x", &[64]).unwrap();
    let u = e.tensor("u", &[36 * 16]).unwrap();
    let b = e.tensor("b", &[4]).unwrap();
    let o = e.tensor("o", &[64]).unwrap();
    let scratch = WinogradScratch {
        v: scratch_tensor("v", v_len, v_texture),
        m: scratch_tensor("m", m_len, m_texture),
    };
    let io = WinogradIo {
        conv: ConvIo {
            input: &x,
            weight: &u,
            bias: &b,
            residual: None,
            output: &o,
        },
        scratch: &scratch,
    };
    wino.build(e, io)
        .map(|_| ())
        .expect_err("texture-only scratch the kernels cannot use")
        .to_string()
}

#[test]
fn batches_split_into_passes() {
    // Three images, one per pass, as when one image's transform fills a storage binding.
    check((3, Some(1)), (5, 6), (8, 8), true, 6);
    check((3, Some(2)), (4, 3), (4, 8), false, 7);
}

/// Scratch and activation buffers sized for a larger conv (as the ResNet's ring and shared
/// scratch are): the result is the same, and the mirror refreshes before the kernels copy only
/// this conv's extents (profiled copy bytes), not the buffers' whole length.
#[test]
fn oversized_buffers_refresh_only_the_extent_read() {
    for tile in TILES {
        check_extents(tile, 1, None);
        // Three images in passes of two and one: each pass refreshes its own scratch extent.
        check_extents(tile, 3, Some(2));
    }
}

fn check_extents(tile: WinogradTile, batch: usize, per_pass: Option<usize>) {
    let e = crate::common::engine();
    assert!(
        !e.tuning().storage_activations && e.has_timestamps_between_commands(),
        "lavapipe reads activations through mirrors and times their refreshes"
    );
    let (h, w, in_c, out_c) = (6, 10, 8, 12);
    let (direct, wino) = convs(tile, batch, per_pass, Size::new(w, h), in_c, out_c);
    let mut rng = Rng::new(11);
    let (x_len, out_len) = (batch * h * w * in_c, batch * h * w * out_c);
    let x = rng.vec(x_len, -1.0, 1.0);
    let wt = rng.vec(out_c * in_c * 9, -0.5, 0.5);
    let bias = rng.vec(out_c, -1.0, 1.0);
    let res = rng.vec(out_len, -1.0, 1.0);
    // Three times the lengths. The copied bytes test the views; the tails check that no kernel
    // reads past them.
    let padded = |v: &[f32]| {
        let mut p = v.to_vec();
        p.resize(3 * v.len(), 1e6);
        p
    };
    let u = transform_weights(tile, &wt, out_c, in_c);
    let tx = e.upload_f32("x", &padded(&x), &[3 * x_len]).unwrap();
    let tu = e
        .upload_weights("u", &u, &[u.len()], Precision::F32)
        .unwrap();
    let tb = e.upload_f32("b", &bias, &[out_c]).unwrap();
    let tr = e.upload_f32("r", &padded(&res), &[3 * out_len]).unwrap();
    let to = e.tensor("o", &[3 * out_len]).unwrap();
    let (v_len, m_len) = wino.scratch_len(e);
    let scratch = WinogradScratch {
        v: e.tensor("v", &[3 * v_len]).unwrap(),
        m: e.tensor("m", &[3 * m_len]).unwrap(),
    };
    let views = |t: &dsup_wgpu::GpuTensor, len| t.leading(&[len]).unwrap();
    let (vx, vr, vo) = (views(&tx, x_len), views(&tr, out_len), views(&to, out_len));
    let io = WinogradIo {
        conv: ConvIo {
            input: &vx,
            weight: &tu,
            bias: &tb,
            residual: Some(&vr),
            output: &vo,
        },
        scratch: &scratch,
    };
    let work = wino.build(e, io).unwrap();
    let mut profiler = Profiler::with_copies(e, work.len() as u32).expect("timestamps");
    let mut encoder = e.device().create_command_encoder(&Default::default());
    encode(e, &mut encoder, work.iter(), Some(&mut profiler)).unwrap();
    e.queue().submit([encoder.finish()]);
    let copied: f64 = profiler.finish(e).unwrap().iter().map(|t| t.bytes).sum();
    let texel_bytes = |len: usize| (len.div_ceil(4) * 16) as f64;
    // x and the residual once; each pass's own V and M (16 or 36 transformed elements per
    // tile).
    let (side, xi) = match tile {
        WinogradTile::F2x2 => (2, 16),
        WinogradTile::F4x4 => (4, 36),
    };
    let tiles_per_image = h.div_ceil(side) * w.div_ceil(side);
    let per_pass = per_pass.unwrap_or(batch);
    let scratch_bytes: f64 = (0..batch)
        .step_by(per_pass)
        .map(|first| {
            let tiles = per_pass.min(batch - first) * tiles_per_image;
            texel_bytes(xi * tiles * in_c) + texel_bytes(xi * tiles * out_c)
        })
        .sum();
    assert_eq!(
        copied,
        texel_bytes(x_len) + texel_bytes(out_len) + scratch_bytes,
        "refreshes of x, the residual, and each pass's v and m"
    );
    let got = e.read_f32(&vo).unwrap();
    let want = reference(&direct, &x, &wt, &bias, Some(&res));
    assert_close(
        "oversized buffers",
        &got,
        &want,
        1e-5 * (9.0 * in_c as f32).sqrt(),
        1e-5,
    );
    let err = tx.leading(&[3 * x_len + 1]).unwrap_err().to_string();
    assert!(
        err.contains(&format!("needs {} elements", 3 * x_len + 1)),
        "{err}"
    );
}
