//! Helpers shared by the GPU test binaries: one engine per process, a seeded generator and a
//! tolerance check that names the worst element.
#![allow(dead_code)]

pub mod cli;
pub mod golden;

use std::sync::OnceLock;

use dsup_wgpu::kernels::preprocess::{Preprocess, PreprocessIo, StitchLayout};
use dsup_wgpu::{Engine, EngineOptions, Size};

/// The engine on whatever adapter this machine has (lavapipe on CI). A machine without any
/// adapter fails the GPU tests rather than skipping them.
pub fn engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| {
        let e = Engine::new(&EngineOptions::default()).expect("a wgpu adapter (install lavapipe)");
        eprintln!("adapter: {}", e.adapter_description());
        e
    })
}

/// SplitMix64: small, seeded, and identical on every platform.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
}

/// Asserts `|got - want| <= atol + rtol * |want|` everywhere; equal infinities match, and NaN
/// matches only NaN. On failure reports the worst element and how many failed.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst: Option<(usize, f32)> = None;
    let mut failures = 0usize;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let ok = if w.is_nan() || g.is_nan() {
            w.is_nan() && g.is_nan()
        } else if w.is_infinite() || g.is_infinite() {
            g == w
        } else {
            (g - w).abs() <= atol + rtol * w.abs()
        };
        if !ok {
            failures += 1;
            let excess = if (g - w).is_finite() {
                (g - w).abs() - (atol + rtol * w.abs())
            } else {
                f32::INFINITY
            };
            if worst.is_none_or(|(_, e)| excess > e) {
                worst = Some((i, excess));
            }
        }
    }
    if let Some((i, _)) = worst {
        panic!(
            "{what}: {failures} of {} elements outside atol={atol} rtol={rtol}; worst at {i}: got {} want {}",
            got.len(),
            got[i],
            want[i]
        );
    }
}

/// What cv2.resize (INTER_LINEAR, uint8) gives at an integer ratio r in {2, 4, 8}, as measured
/// against OpenCV: the rounded mean of the 2x2 block at rows/columns (r*i + r/2 - 1, r*i + r/2).
pub fn block_mean(src: &[u8], sw: usize, r: usize, dw: usize, dh: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(dw * dh * 3);
    for oy in 0..dh {
        for ox in 0..dw {
            let (y, x) = (oy * r + r / 2 - 1, ox * r + r / 2 - 1);
            for c in 0..3 {
                let at = |yy: usize, xx: usize| u32::from(src[(yy * sw + xx) * 3 + c]);
                out.push(
                    ((at(y, x) + at(y, x + 1) + at(y + 1, x) + at(y + 1, x + 1) + 2) >> 2) as u8,
                );
            }
        }
    }
    out
}

/// Runs the preprocess kernel over packed RGB `words` with `layout`, resizing to `out`: the
/// `[h, w, 4]` floats it writes.
pub fn preprocess(layout: StitchLayout, words: &[u32], out: Size) -> Vec<f32> {
    let e = engine();
    let pre = Preprocess::new(e, layout, out, 0).unwrap();
    let px = e.upload_u32("pixels", words, &[words.len()]).unwrap();
    let dst = e.tensor("out", &[out.height, out.width, 4]).unwrap();
    let io = PreprocessIo {
        pixels: &px,
        out: &dst,
    };
    e.run(&[&pre.build(e, io).unwrap()]).unwrap();
    e.read_f32(&dst).unwrap()
}

/// One tensor of a safetensors file: name, dtype, shape, bytes.
pub type TensorEntry = (String, safetensors::Dtype, Vec<usize>, Vec<u8>);

/// Writes `src` (a safetensors file) to `out` after `edit` changed its tensors and metadata.
pub fn edit_safetensors(
    src: &std::path::Path,
    out: &std::path::Path,
    edit: impl FnOnce(&mut Vec<TensorEntry>, &mut std::collections::HashMap<String, String>),
) {
    use safetensors::SafeTensors;
    let bytes = std::fs::read(src).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut metadata = SafeTensors::read_metadata(&bytes)
        .unwrap()
        .1
        .metadata()
        .clone()
        .unwrap_or_default();
    let mut list: Vec<TensorEntry> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    edit(&mut list, &mut metadata);
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = list
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, Some(metadata), out).unwrap();
}

/// Sets f32 element `index` of tensor `name` to `value`.
pub fn set_f32(list: &mut [TensorEntry], name: &str, index: usize, value: f32) {
    let t = list
        .iter_mut()
        .find(|t| t.0 == name)
        .unwrap_or_else(|| panic!("no tensor {name}"));
    t.3[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
}
