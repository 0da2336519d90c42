//! The photometric augmentation against torchvision's tensor functions (golden tensors from
//! tools/make_photometric_golden.py: jitter in several orders, greyscale, blur, solarize, on
//! awkward sizes with flat and saturated pixels), and the identity draw giving its image back
//! bit for bit beside an augmented one in the same batch.

use dsup_wgpu::kernels::photometric::{PhotoDraw, Photometric, PhotometricIo, MEAN_CHUNKS};
use dsup_wgpu::train::init::InitRng;
use safetensors::SafeTensors;

use crate::common::engine;

/// Absolute tolerance on [0, 1] values: float32 rounding of the blur's separable sums against
/// torch's 81-tap convolution, and of the contrast's mean.
const TOLERANCE: f32 = 2e-6;

fn rgba(rgb: &[f32]) -> Vec<f32> {
    rgb.chunks(3)
        .flat_map(|c| [c[0], c[1], c[2], 0.0])
        .collect()
}

fn draw_of(v: &serde_json::Value) -> PhotoDraw {
    PhotoDraw {
        jitter: v["jitter"].as_bool().unwrap(),
        order: serde_json::from_value(v["order"].clone()).unwrap(),
        factors: serde_json::from_value(v["factors"].clone()).unwrap(),
        grey: v["grey"].as_bool().unwrap(),
        blur_sigma: v["sigma"].as_f64().map(|s| s as f32),
        solarize: v["solarize"].as_bool().unwrap(),
    }
}

/// Runs the augmentation of `images` (`[n, h, w, 4]`) with `draws` from draw 1 on.
fn augment(h: usize, w: usize, images: &[f32], draws: &[PhotoDraw]) -> Vec<f32> {
    let e = engine();
    let n = draws.len();
    let mut words: Vec<f32> = PhotoDraw::IDENTITY.words().to_vec();
    for d in draws {
        words.extend(d.words());
    }
    let aug = Photometric {
        width: w,
        height: h,
        images: n,
    };
    let floats = aug.floats();
    let t = e.upload_f32("images", images, &[floats]).unwrap();
    let draws_t = e.upload_f32("draws", &words, &[words.len()]).unwrap();
    let scratch = [
        e.tensor("a", &[floats]).unwrap(),
        e.tensor("b", &[floats]).unwrap(),
    ];
    let partials = e.tensor("partials", &[n * MEAN_CHUNKS]).unwrap();
    let work = aug
        .build(
            e,
            PhotometricIo {
                draws: &draws_t,
                draw_offset: 1,
                images: &t,
                scratch: [&scratch[0], &scratch[1]],
                partials: &partials,
            },
        )
        .unwrap();
    e.run(&work.iter().collect::<Vec<_>>()).unwrap();
    e.read_f32(&t).unwrap()
}

#[test]
fn photometric_augmentation_matches_torchvision() {
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/training/photometric.safetensors"
    ))
    .unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let draws: Vec<serde_json::Value> =
        serde_json::from_str(&meta.metadata().as_ref().unwrap()["draws"]).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let f32s = |name: &str| -> (Vec<usize>, Vec<f32>) {
        let t = st.tensor(name).unwrap();
        (t.shape().to_vec(), bytemuck::pod_collect_to_vec(t.data()))
    };
    for (i, d) in draws.iter().enumerate() {
        let draw = draw_of(d);
        let (shape, input) = f32s(&format!("input.{i}"));
        let (_, want) = f32s(&format!("output.{i}"));
        let (h, w) = (shape[0], shape[1]);
        // The case's image, then the same image with no augmentation.
        let mut images = rgba(&input);
        images.extend(rgba(&input));
        let got = augment(h, w, &images, &[draw, PhotoDraw::IDENTITY]);
        let (first, second) = got.split_at(h * w * 4);
        let worst = first
            .chunks(4)
            .zip(want.chunks(3))
            .flat_map(|(g, t)| (0..3).map(move |c| (g[c] - t[c]).abs()))
            .fold(0f32, f32::max);
        assert!(
            worst <= TOLERANCE,
            "case {i} ({draw:?}): worst error {worst}"
        );
        assert_eq!(
            second,
            rgba(&input).as_slice(),
            "case {i}: the identity draw changed its image"
        );
    }
}

#[test]
fn draws_follow_the_official_probabilities() {
    let mut rng = InitRng::new(3);
    let (n, mut jitter, mut grey, mut blur_ori, mut solar) = (4000, 0, 0, 0, 0);
    for _ in 0..n {
        let d = PhotoDraw::sample(|| rng.unit(), true);
        jitter += usize::from(d.jitter);
        grey += usize::from(d.grey);
        blur_ori += usize::from(d.blur_sigma.is_some());
        solar += usize::from(d.solarize);
        let mut order = d.order;
        order.sort_unstable();
        assert_eq!(order, [0, 1, 2, 3]);
        assert!((0.6..=1.4).contains(&d.factors[0]) && (-0.1..=0.1).contains(&d.factors[3]));
        assert!(d.blur_sigma.is_none_or(|s| (0.1..=2.0).contains(&s)));
    }
    let rate = |k: usize| k as f64 / n as f64;
    assert!((rate(jitter) - 0.8).abs() < 0.03, "jitter {}", rate(jitter));
    assert!((rate(grey) - 0.2).abs() < 0.03, "grey {}", rate(grey));
    assert!(
        (rate(blur_ori) - 0.9).abs() < 0.03,
        "blur {}",
        rate(blur_ori)
    );
    assert!((rate(solar) - 0.2).abs() < 0.03, "solarize {}", rate(solar));
    let rotated: usize = (0..n)
        .map(|_| PhotoDraw::sample(|| rng.unit(), false))
        .map(|d| {
            assert!(!d.solarize);
            usize::from(d.blur_sigma.is_some())
        })
        .sum();
    assert!(
        (rate(rotated) - 0.5).abs() < 0.03,
        "rotated blur {}",
        rate(rotated)
    );
}
