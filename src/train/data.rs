//! Training data on disk: a folder of sample folders, each a frame folder with all five
//! cameras (`CAM_L1`, `CAM_L0`, `CAM_F0`, `CAM_R0`, `CAM_R1`, JPEG or PNG), `ego.json`,
//! `gt_trajectory.json` (the official 8 poses, 0.5 s apart), `scores.safetensors` (one label
//! tensor of the vocabulary's length per metric, f16 or f32, the official key names) and
//! `rotations.json` (`[{"rot": degrees, "scores": "<file beside it>"}, ...]`, one entry per
//! rotated view). [`validate`] checks the whole folder before a run starts and names every
//! sample that is wrong and how.

use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

use crate::augment::rotation::{into_rotated_frame, max_angle_deg};
use crate::camera::CAMERA_SIZE;
use crate::error::{Error, Result};
use crate::files::{is_temporary_name, read_regular};
use crate::io::frames::{find_image, image_size, read_ego, read_trajectory};
use crate::train::head::HEADS;

/// The five cameras of the panorama, left to right.
pub const CAMERAS: [&str; 5] = ["CAM_L1", "CAM_L0", "CAM_F0", "CAM_R0", "CAM_R1"];
/// Poses of a ground truth: 4 s at 2 Hz.
pub const GROUND_TRUTH_POSES: usize = 8;
/// The largest label file read (9 metrics of 8192 f32 are 300 KB).
const MAX_SCORES_BYTES: u64 = 64 << 20;
/// The largest `rotations.json` read.
const MAX_ROTATIONS_BYTES: u64 = 1 << 20;
/// Below this many radians the official targets keep the original trajectory.
const NO_ROTATION_RAD: f64 = 1e-5;

/// One rotated view of a sample: its angle and its labels.
#[derive(Clone, Debug, PartialEq)]
pub struct Rotation {
    /// Degrees, positive turning left, within the panorama's reach.
    pub degrees: f64,
    /// The rotated scene's labels.
    pub scores: PathBuf,
}

/// A sample folder that passed [`validate`].
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// The folder.
    pub dir: PathBuf,
    /// Its rotated views, in `rotations.json` order.
    pub rotations: Vec<Rotation>,
}

impl Sample {
    /// The ground truth, `[8, 3]`.
    pub fn ground_truth(&self) -> Result<Vec<[f32; 3]>> {
        read_trajectory(&self.dir.join("gt_trajectory.json"))
    }

    /// The ground truth in rotated view `r`'s frame: rotated by minus its angle, as the
    /// official targets are (the original below 1e-5 rad).
    pub fn rotated_ground_truth(&self, r: usize) -> Result<Vec<[f32; 3]>> {
        let gt = self.ground_truth()?;
        let degrees = self.rotations.get(r).map_or(0.0, |rot| rot.degrees);
        Ok(if degrees.to_radians().abs() > NO_ROTATION_RAD {
            into_rotated_frame(&gt, degrees)
        } else {
            gt
        })
    }
}

/// Every sample folder of `root`, in name order, each checked: the cameras there, the ego
/// status and the 8-pose ground truth readable, every label file with the 8 metrics of
/// `vocab_size` each, `rotations` rotated views within the panorama. Fails naming every bad
/// sample (at most 20, then a count), so one run fixes them all.
pub fn validate(root: &Path, vocab_size: usize, rotations: usize) -> Result<Vec<Sample>> {
    let entries = std::fs::read_dir(root).map_err(|e| Error::File {
        path: root.to_path_buf(),
        detail: format!("cannot list the training data: {e}"),
    })?;
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| !is_temporary_name(&e.file_name()))
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .map(|e| e.path())
        .collect();
    dirs.sort();
    if dirs.is_empty() {
        return Err(Error::File {
            path: root.to_path_buf(),
            detail: "no sample folders in the training data".into(),
        });
    }
    let mut samples = Vec::with_capacity(dirs.len());
    let mut problems = Vec::new();
    for dir in dirs {
        match check_sample(&dir, vocab_size, rotations) {
            Ok(s) => samples.push(s),
            Err(e) => problems.push(e.to_string()),
        }
    }
    if problems.is_empty() {
        return Ok(samples);
    }
    let shown = problems.len().min(20);
    let mut detail = format!(
        "{} of {} samples are unusable:\n  ",
        problems.len(),
        samples.len() + problems.len()
    );
    detail.push_str(&problems[..shown].join("\n  "));
    if problems.len() > shown {
        detail.push_str(&format!("\n  ... and {} more", problems.len() - shown));
    }
    Err(Error::File {
        path: root.to_path_buf(),
        detail,
    })
}

fn sample_error(dir: &Path, detail: impl Into<String>) -> Error {
    Error::File {
        path: dir.to_path_buf(),
        detail: detail.into(),
    }
}

fn check_sample(dir: &Path, vocab_size: usize, rotations: usize) -> Result<Sample> {
    let missing: Vec<&str> = CAMERAS
        .iter()
        .copied()
        .filter(|c| find_image(dir, c).is_none())
        .collect();
    if !missing.is_empty() {
        return Err(sample_error(
            dir,
            format!(
                "no {} image (.jpg, .jpeg or .png): a sample needs all five cameras",
                missing.join(", ")
            ),
        ));
    }
    for camera in CAMERAS {
        let path = find_image(dir, camera).unwrap_or_else(|| dir.join(camera));
        let size = image_size(&path)?;
        if size != CAMERA_SIZE {
            return Err(sample_error(
                &path,
                format!("a {size} image; the panorama is defined for {CAMERA_SIZE} cameras"),
            ));
        }
    }
    read_ego(&dir.join("ego.json"))?;
    let gt = read_trajectory(&dir.join("gt_trajectory.json"))?;
    if gt.len() != GROUND_TRUTH_POSES || gt.iter().flatten().any(|v| !v.is_finite()) {
        return Err(sample_error(
            &dir.join("gt_trajectory.json"),
            format!(
                "{} poses, expected {GROUND_TRUTH_POSES} finite [x, y, heading] (4 s at 2 Hz)",
                gt.len()
            ),
        ));
    }
    read_scores(&dir.join("scores.safetensors"), vocab_size)?;
    let path = dir.join("rotations.json");
    let bytes = read_regular(&path, MAX_ROTATIONS_BYTES)?;
    let list: Vec<serde_json::Value> = serde_json::from_slice(&bytes).map_err(|e| {
        sample_error(
            &path,
            format!("expected [{{\"rot\": degrees, \"scores\": file}}, ...]: {e}"),
        )
    })?;
    if list.len() != rotations {
        return Err(sample_error(
            &path,
            format!(
                "{} rotated views listed, training takes {rotations}",
                list.len()
            ),
        ));
    }
    let max = max_angle_deg();
    let mut views = Vec::with_capacity(list.len());
    for (i, v) in list.iter().enumerate() {
        let degrees = v.get("rot").and_then(serde_json::Value::as_f64);
        let scores = v.get("scores").and_then(serde_json::Value::as_str);
        let (Some(degrees), Some(scores)) = (degrees, scores) else {
            return Err(sample_error(
                &path,
                format!("entry {i}: expected {{\"rot\": degrees, \"scores\": file}}"),
            ));
        };
        if !degrees.is_finite() || degrees.abs() > max {
            return Err(sample_error(
                &path,
                format!("entry {i}: rotation {degrees} deg moves the window outside the panorama (at most {max:.2} deg)"),
            ));
        }
        // A file beside it: no folders, no way out of the sample.
        if scores.is_empty() || scores.contains(['/', '\\']) || scores == "." || scores == ".." {
            return Err(sample_error(
                &path,
                format!("entry {i}: scores {scores:?} must name a file in the sample folder"),
            ));
        }
        let file = dir.join(scores);
        read_scores(&file, vocab_size)?;
        views.push(Rotation {
            degrees,
            scores: file,
        });
    }
    Ok(Sample {
        dir: dir.to_path_buf(),
        rotations: views,
    })
}

/// The 8 metrics' labels of a label file, `[8, n]` in [`HEADS`] order, as f32; `pdm_score`
/// may be there and is not read.
pub fn read_scores(path: &Path, n: usize) -> Result<Vec<f32>> {
    let bytes = read_regular(path, MAX_SCORES_BYTES)?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| sample_error(path, format!("not a safetensors file: {e}")))?;
    let mut out = Vec::with_capacity(8 * n);
    for key in &HEADS[..8] {
        let t = st
            .tensor(key)
            .map_err(|_| sample_error(path, format!("no {key} labels")))?;
        let len: usize = t.shape().iter().product();
        if len != n || t.shape().len() != 1 {
            return Err(sample_error(
                path,
                format!(
                    "{key} has shape {:?}, expected [{n}] (the vocabulary's length)",
                    t.shape()
                ),
            ));
        }
        let values: Vec<f32> = match t.dtype() {
            Dtype::F32 => bytemuck::pod_collect_to_vec(t.data()),
            Dtype::F16 => bytemuck::pod_collect_to_vec::<u8, half::f16>(t.data())
                .into_iter()
                .map(f32::from)
                .collect(),
            other => {
                return Err(sample_error(
                    path,
                    format!("{key} is {other:?}, expected F16 or F32"),
                ));
            }
        };
        if values.iter().any(|v| !v.is_finite()) {
            return Err(sample_error(
                path,
                format!("{key} has a value that is not finite"),
            ));
        }
        out.extend(values);
    }
    Ok(out)
}
