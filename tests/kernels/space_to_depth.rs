use dsup_wgpu::kernels::conv2d::{to_channels_last, Conv2d, ConvIo};
use dsup_wgpu::kernels::space_to_depth::{BlockConv, SpaceToDepth, SpaceToDepthIo};
use dsup_wgpu::{Engine, Size};

use crate::common::{assert_close, every_engine, Rng};
use crate::conv2d::reference;

/// The block conv (space-to-depth, then a stride-1 conv over 2x2 blocks) against the direct
/// f64 stride-2 conv. Input pixels carry 4 lanes, of which only the first `channels` are the
/// image: the others hold noise that must not leak in.
/// On the software tuning (texture mirrors) and the GPU one (storage reads, staged conv).
fn check(
    batch: usize,
    size: (usize, usize),
    channels: usize,
    out_c: usize,
    kernel: usize,
    seed: u64,
) {
    for e in every_engine() {
        check_on(e, batch, size, channels, out_c, kernel, seed);
    }
}

fn check_on(
    e: &Engine,
    batch: usize,
    (h, w): (usize, usize),
    channels: usize,
    out_c: usize,
    kernel: usize,
    seed: u64,
) {
    let mut rng = Rng::new(seed);
    let pad = kernel / 2;
    let bc = BlockConv {
        channels,
        kernel,
        pad,
    };
    let pixels = rng.vec(batch * h * w * 4, -1.0, 1.0);
    let image: Vec<f32> = pixels
        .chunks(4)
        .flat_map(|p| p[..channels].to_vec())
        .collect();
    let weight = rng.vec(out_c * channels * kernel * kernel, -0.5, 0.5);
    let bias = rng.vec(out_c, -1.0, 1.0);
    let size = Size::new(w, h);
    let direct = Conv2d {
        batch,
        input: size,
        in_c: channels,
        out_c,
        kernel,
        stride: 2,
        pad,
        relu: true,
        tiles: None,
        staging: Default::default(),
    };
    let want = reference(&direct, &image, &weight, &bias, None);

    let grid = bc.blocks(size);
    let blocks = Conv2d {
        batch,
        input: grid,
        in_c: bc.block_channels(),
        out_c,
        kernel: bc.block_kernel(),
        stride: 1,
        pad: bc.block_pad(),
        relu: true,
        tiles: None,
        staging: Default::default(),
    };
    assert_eq!(blocks.out_size(), direct.out_size(), "{bc:?} on {size}");
    let (w_blocks, _) = to_channels_last(
        &bc.weights(&weight, out_c),
        out_c,
        bc.block_channels(),
        bc.block_kernel(),
    );
    let tx = e.upload_f32("x", &pixels, &[pixels.len()]).unwrap();
    let tblocks = e
        .tensor("blocks", &[batch * grid.pixels() * bc.block_channels()])
        .unwrap();
    let tw = e.upload_f32("w", &w_blocks, &[w_blocks.len()]).unwrap();
    let tb = e.upload_f32("b", &bias, &[out_c]).unwrap();
    let to = e.tensor("o", &blocks.output_shape()).unwrap();
    let s2d = SpaceToDepth {
        block: bc,
        batch,
        input: size,
    }
    .build(
        e,
        SpaceToDepthIo {
            input: &tx,
            output: &tblocks,
        },
    )
    .unwrap();
    let io = ConvIo {
        input: &tblocks,
        weight: &tw,
        bias: &tb,
        residual: None,
        output: &to,
    };
    let conv = blocks.build(e, io).unwrap();
    e.run(&[&s2d, &conv]).unwrap();
    let got = e.read_f32(&to).unwrap();
    let taps = (kernel * kernel * channels) as f32;
    assert_close(
        &format!("{bc:?} on {batch}x{h}x{w} ({:?})", e.tuning().class),
        &got,
        &want,
        2e-6 * taps.sqrt(),
        1e-5,
    );
}

#[test]
fn block_conv_equals_the_stride_two_conv() {
    // The ResNet stem on odd and even sizes.
    check(1, (37, 53), 3, 16, 7, 1);
    check(2, (16, 20), 3, 8, 7, 2);
    check(1, (5, 4), 3, 4, 7, 3);
    // Other odd kernels (even and odd padding) and channel counts.
    check(1, (11, 9), 1, 4, 3, 4);
    check(1, (13, 14), 4, 12, 5, 5);
    check(1, (1, 1), 2, 4, 3, 6);
}

#[test]
fn only_stride_two_odd_kernels_on_few_channels() {
    assert!(BlockConv::applies(3, 7, 2, 3));
    assert!(!BlockConv::applies(3, 7, 1, 3));
    assert!(!BlockConv::applies(8, 3, 2, 1));
    assert!(!BlockConv::applies(3, 4, 2, 2));
    assert!(!BlockConv::applies(3, 1, 2, 0));
}
