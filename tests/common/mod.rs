//! Helpers shared by the GPU test binaries: one engine per process, a seeded generator and a
//! tolerance check that names the worst element.
#![allow(dead_code)]

pub mod cli;
pub mod golden;
pub mod reference;

#[allow(unused_imports)] // Not every test binary uses both.
pub use reference::{assert_close, Rng};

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

/// A second engine on the same adapter, tuned as a GPU (`AdapterClass::Gpu`): the kernels GPUs
/// run, here on lavapipe, which has SUBGROUP and SHADER_F16 as well.
pub fn gpu_tuned_engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| {
        let e = Engine::new(&EngineOptions {
            tuning: Some(dsup_wgpu::AdapterClass::Gpu),
            ..Default::default()
        })
        .expect("a wgpu adapter (install lavapipe)");
        let t = e.tuning();
        assert!(
            t.subgroups && t.f16_arithmetic,
            "{}: the GPU kernels need SUBGROUP and SHADER_F16 to be tested (lavapipe has both)",
            e.adapter_description()
        );
        e
    })
}

/// The engine the tests ran on first, and the GPU-tuned one: every kernel test that has a GPU
/// variant runs on both.
pub fn both_engines() -> [&'static Engine; 2] {
    [engine(), gpu_tuned_engine()]
}

/// A third engine on the same adapter, tuned as the first but reading texture mirrors as
/// sampled textures, as adapters other than lavapipe do (the first reads them as storage
/// textures on lavapipe; where it already samples them, this is the first).
pub fn sampled_engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| {
        let first = engine().tuning();
        let info = engine().adapter_info();
        if !first.storage_mirrors {
            assert!(
                !(info.name.contains("llvmpipe") && info.backend == wgpu::Backend::Vulkan),
                "{}: lavapipe reads mirrors as storage textures",
                engine().adapter_description()
            );
            return engine().clone();
        }
        let sampled = dsup_wgpu::gpu::Tuning {
            storage_mirrors: false,
            ..first
        };
        Engine::new(&EngineOptions::default())
            .and_then(|e| e.with_tuning(sampled))
            .expect("a wgpu adapter (install lavapipe)")
    })
}

/// `run` on the first engine and on [`sampled_engine`]: the results must be equal (the two read
/// the same bits); returns the first's.
pub fn on_both_mirror_reads<T: PartialEq + std::fmt::Debug>(run: impl Fn(&Engine) -> T) -> T {
    let storage = run(engine());
    assert_eq!(run(sampled_engine()), storage, "sampled mirror reads");
    storage
}

/// The engines that read mirrors, storage and sampled, and the GPU-tuned one.
pub fn every_engine() -> [&'static Engine; 3] {
    [engine(), sampled_engine(), gpu_tuned_engine()]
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
