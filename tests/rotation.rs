//! The crop-and-shift kernel against a CPU reference of the official numpy/cv2 pipeline:
//! concatenate the five native crops, slice the window, resize (at 2x and 4x cv2's INTER_LINEAR
//! is the rounded 2x2 mean, checked against OpenCV in tests/kernels/preprocess.rs).

mod common;

use common::{block_mean, preprocess, Rng};
use dsup_wgpu::augment::rotation::{window_offset, window_start};
use dsup_wgpu::camera::{panorama_layout, three_camera_layout, PANORAMA_WIDTH};
use dsup_wgpu::kernels::preprocess::{pack_bytes, Segment, StitchLayout};
use dsup_wgpu::Size;

const W: usize = 1920;
const H: usize = 1080;

fn cameras(seed: u64) -> Vec<Vec<u8>> {
    let mut rng = Rng::new(seed);
    (0..5)
        .map(|_| {
            (0..W * H * 3 / 8)
                .flat_map(|_| rng.next_u64().to_le_bytes())
                .collect()
        })
        .collect()
}

/// `stitched = concat([l1, l0, f0, r0, r1], axis=1)` of the `[28:-28]` (sides `[:, 416:-416]`)
/// crops, then `stitched[:, 1920 - offset : 6016 - offset]`.
fn cpu_window(cams: &[Vec<u8>], theta: f64) -> Vec<u8> {
    let cols = [(0, W), (416, W - 832), (0, W), (416, W - 832), (0, W)];
    let mut pano = Vec::with_capacity(1024 * PANORAMA_WIDTH * 3);
    for y in 28..H - 28 {
        for (cam, &(x0, w)) in cams.iter().zip(&cols) {
            pano.extend_from_slice(&cam[(y * W + x0) * 3..(y * W + x0 + w) * 3]);
        }
    }
    let start = (1920 - window_offset(theta)) as usize;
    (0..1024)
        .flat_map(|y| {
            pano[(y * PANORAMA_WIDTH + start) * 3..(y * PANORAMA_WIDTH + start + 4096) * 3].to_vec()
        })
        .collect()
}

fn gpu(layout: StitchLayout, words: &[u32], w: usize, h: usize) -> Vec<u8> {
    preprocess(layout, words, Size::new(w, h))
        .chunks(4)
        .flat_map(|p| {
            p[..3]
                .iter()
                .map(|v| (v * 255.0).round() as u8)
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn bit_exact_at_several_angles() {
    let cams = cameras(1);
    let words = pack_bytes(&cams.concat());
    // 0.1 and -7.33 truncate (3.34 and -244.99 px), 57.4 is at the edge.
    for theta in [0.0, 0.1, -7.33, 15.0, -30.0, 30.0, 57.4, -57.4] {
        let want = block_mean(&cpu_window(&cams, theta), 4096, 2, 2048, 512);
        let got = gpu(
            panorama_layout(window_start(theta).unwrap()),
            &words,
            2048,
            512,
        );
        let diff = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "theta {theta}: {diff} bytes differ");
    }
    // The ViT input size (4x).
    let want = block_mean(&cpu_window(&cams, -12.0), 4096, 4, 1024, 256);
    assert_eq!(
        gpu(
            panorama_layout(window_start(-12.0).unwrap()),
            &words,
            1024,
            256
        ),
        want
    );
}

#[test]
fn zero_rotation_is_the_plain_three_camera_input() {
    let cams = cameras(2);
    let pano = gpu(
        panorama_layout(window_start(0.0).unwrap()),
        &pack_bytes(&cams.concat()),
        2048,
        512,
    );
    let three = cams[1..4].concat();
    let cam = W * H * 3;
    let side = |i: usize| Segment {
        byte_offset: i * cam,
        image_width: W,
        crop_x0: 416,
        width: W - 832,
    };
    let layout = StitchLayout::new(
        vec![
            side(0),
            Segment {
                byte_offset: cam,
                image_width: W,
                crop_x0: 0,
                width: W,
            },
            side(2),
        ],
        28,
        1024,
    );
    // The planner's three-camera input is exactly this layout.
    assert_eq!(three_camera_layout(), layout);
    assert_eq!(pano, gpu(layout, &pack_bytes(&three), 2048, 512));
}

#[test]
fn out_of_range_angle_is_a_clear_error() {
    assert!(window_start(57.4).is_ok());
    let err = window_start(58.0).unwrap_err().to_string();
    assert!(
        err.contains("58") && err.contains("outside") && err.contains("57.4"),
        "{err}"
    );
    assert!(window_start(-90.0).is_err());
}
