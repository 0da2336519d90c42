//! The PyTorch golden fixtures of tools/make_golden.py: `tests/fixtures/<set>/{weights,cases}`.

use std::path::PathBuf;

use dsup_wgpu::model::{EgoStatus, Frame, FrameImages, RgbImage};
use safetensors::SafeTensors;

pub fn fixture(set: &str, name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(set)
        .join(name)
}

/// The inputs and the reference's outputs of one fixture set.
pub struct Cases {
    bytes: Vec<u8>,
}

impl Cases {
    pub fn load(set: &str) -> Self {
        Self {
            bytes: std::fs::read(fixture(set, "cases.safetensors")).expect("golden cases"),
        }
    }

    pub fn tensor(&self, name: &str) -> (Vec<usize>, Vec<u8>) {
        let st = SafeTensors::deserialize(&self.bytes).expect("valid safetensors");
        let t = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("golden tensor {name}"));
        (t.shape().to_vec(), t.data().to_vec())
    }

    /// An F32 tensor, or an F64 one rounded to f32.
    pub fn f32(&self, name: &str) -> Vec<f32> {
        let st = SafeTensors::deserialize(&self.bytes).expect("valid safetensors");
        let t = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("golden tensor {name}"));
        match t.dtype() {
            safetensors::Dtype::F64 => bytemuck::pod_collect_to_vec::<u8, f64>(t.data())
                .into_iter()
                .map(|v| v as f32)
                .collect(),
            _ => bytemuck::pod_collect_to_vec(t.data()),
        }
    }

    pub fn i32(&self, name: &str) -> Vec<i32> {
        bytemuck::pod_collect_to_vec(&self.tensor(name).1)
    }

    /// Frame `i`'s share of a tensor whose first axis is the frame.
    pub fn per_frame(&self, name: &str, i: usize, frames: usize) -> Vec<f32> {
        let all = self.f32(name);
        let n = all.len() / frames;
        all[i * n..(i + 1) * n].to_vec()
    }

    /// The fixture's frames: stitched images at the model's input size, and the ego status.
    pub fn frames(&self) -> Vec<Frame> {
        let (shape, images) = self.tensor("input.images");
        let (n, h, w) = (shape[0], shape[1], shape[2]);
        let status = self.f32("input.status");
        (0..n)
            .map(|i| {
                let s = &status[i * 8..i * 8 + 8];
                Frame {
                    images: FrameImages::Stitched(
                        RgbImage::new(w, h, images[i * h * w * 3..(i + 1) * h * w * 3].to_vec())
                            .unwrap(),
                    ),
                    status: EgoStatus {
                        driving_command: [s[0], s[1], s[2], s[3]],
                        velocity: [s[4], s[5]],
                        acceleration: [s[6], s[7]],
                    },
                }
            })
            .collect()
    }
}
