use dsup_wgpu::kernels::preprocess::{pack_bytes, Preprocess, Segment, StitchLayout};
use dsup_wgpu::Size;

use crate::common::{block_mean, engine, preprocess, Rng};

/// Runs the kernel over one plain image (a single full-width segment) and returns u8 levels.
fn resize_gpu(src: &[u8], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<u8> {
    let layout = StitchLayout::new(
        vec![Segment {
            byte_offset: 0,
            image_width: sw,
            crop_x0: 0,
            width: sw,
        }],
        0,
        sh,
    );
    run(layout, &pack_bytes(src), dw, dh)
}

fn run(layout: StitchLayout, words: &[u32], dw: usize, dh: usize) -> Vec<u8> {
    preprocess(layout, words, Size::new(dw, dh))
        .chunks(4)
        .flat_map(|p| {
            assert_eq!(p[3], 0.0, "padding channel must be zero");
            p[..3]
                .iter()
                .map(|&x| {
                    let level = (x * 255.0).round();
                    assert_eq!(level / 255.0, x, "output must be exactly level/255");
                    level as u8
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// (src_w, src_h, dst_w, dst_h, src, dst)
type Case = (usize, usize, usize, usize, Vec<u8>, Vec<u8>);

fn golden_cases() -> Vec<Case> {
    let bytes = include_bytes!("../fixtures/cv2_resize.bin");
    let mut cases = Vec::new();
    let mut at = 0;
    let word = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().unwrap()) as usize;
    while at < bytes.len() {
        let (sw, sh, dw, dh) = (word(at), word(at + 4), word(at + 8), word(at + 12));
        at += 16;
        let src = bytes[at..at + sw * sh * 3].to_vec();
        at += sw * sh * 3;
        let dst = bytes[at..at + dw * dh * 3].to_vec();
        at += dw * dh * 3;
        cases.push((sw, sh, dw, dh, src, dst));
    }
    cases
}

#[test]
fn matches_opencv_golden() {
    let cases = golden_cases();
    assert!(cases.len() >= 6);
    for (sw, sh, dw, dh, src, want) in cases {
        let got = resize_gpu(&src, sw, sh, dw, dh);
        let integer =
            sw % dw == 0 && sh % dh == 0 && sw / dw == sh / dh && [2, 4, 8].contains(&(sw / dw));
        let worst = got
            .iter()
            .zip(&want)
            .map(|(&g, &w)| (i32::from(g) - i32::from(w)).abs())
            .max()
            .unwrap();
        let limit = if integer { 0 } else { 1 };
        assert!(
            worst <= limit,
            "{sw}x{sh} -> {dw}x{dh}: off by {worst} grey levels (limit {limit})"
        );
        if integer {
            assert_eq!(
                got,
                block_mean(&src, sw, sw / dw, dw, dh),
                "{sw}x{sh} -> {dw}x{dh} block mean"
            );
        }
    }
}

#[test]
fn three_camera_crop_and_stitch() {
    // Scaled-down NAVSIM geometry: side cameras cropped in x, all cropped in y, stitched, 2x.
    let (w, h, side_crop, top) = (40usize, 24usize, 8usize, 2usize);
    let mut rng = Rng::new(7);
    let cams: Vec<Vec<u8>> = (0..3)
        .map(|_| (0..w * h * 3).map(|_| rng.below(256) as u8).collect())
        .collect();
    let bytes: Vec<u8> = cams.concat();
    let cam_bytes = w * h * 3;
    let segs = vec![
        Segment {
            byte_offset: 0,
            image_width: w,
            crop_x0: side_crop,
            width: w - 2 * side_crop,
        },
        Segment {
            byte_offset: cam_bytes,
            image_width: w,
            crop_x0: 0,
            width: w,
        },
        Segment {
            byte_offset: 2 * cam_bytes,
            image_width: w,
            crop_x0: side_crop,
            width: w - 2 * side_crop,
        },
    ];
    let crop_h = h - 2 * top;
    let layout = StitchLayout::new(segs.clone(), top, crop_h);
    let sw = layout.strip_width();
    // CPU stitch, then the block mean.
    let mut stitched = Vec::with_capacity(sw * crop_h * 3);
    for y in top..h - top {
        for (cam, s) in segs.iter().enumerate() {
            let row = &cams[cam][(y * w + s.crop_x0) * 3..(y * w + s.crop_x0 + s.width) * 3];
            stitched.extend_from_slice(row);
        }
    }
    let got = run(layout.clone(), &pack_bytes(&bytes), sw / 2, crop_h / 2);
    assert_eq!(got, block_mean(&stitched, sw, 2, sw / 2, crop_h / 2));

    // A shifted window over the same strip equals resizing the shifted crop.
    let mut shifted = layout;
    shifted.x_origin = 6;
    shifted.window_width = sw - 12;
    let got = run(shifted, &pack_bytes(&bytes), (sw - 12) / 2, crop_h / 2);
    let window: Vec<u8> = (0..crop_h)
        .flat_map(|y| stitched[(y * sw + 6) * 3..(y * sw + sw - 6) * 3].to_vec())
        .collect();
    assert_eq!(
        got,
        block_mean(&window, sw - 12, 2, (sw - 12) / 2, crop_h / 2)
    );
}

#[test]
fn window_outside_the_strip_is_an_error() {
    let layout = StitchLayout {
        segments: vec![Segment {
            byte_offset: 0,
            image_width: 10,
            crop_x0: 0,
            width: 10,
        }],
        crop_y0: 0,
        height: 4,
        x_origin: 4,
        window_width: 8,
    };
    let err = Preprocess::new(engine(), layout, Size::new(4, 2), 0)
        .err()
        .expect("must fail");
    assert!(err.to_string().contains("outside"), "{err}");
}
