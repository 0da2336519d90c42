//! NAVSIM/OpenScene-style frame folders: `<input>/<frame_id>/{CAM_L0,CAM_F0,CAM_R0}.{jpg,png}`
//! and `ego.json`, or `stitched.png` at the model's input size.

use std::path::{Path, PathBuf};

use crate::camera::{CAMERA_SIZE, FRONT_CAMERAS, PANORAMA_CAMERAS};
use crate::error::{Error, Result};
use crate::model::{EgoStatus, Frame, FrameImages, RgbImage};

const EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];

/// One frame folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameEntry {
    pub id: String,
    pub dir: PathBuf,
}

/// The frame folders under `input`, sorted by id.
pub fn list_frames(input: &Path) -> Result<Vec<FrameEntry>> {
    let err = |detail: String| Error::File {
        path: input.to_path_buf(),
        detail,
    };
    let entries = std::fs::read_dir(input).map_err(|e| err(format!("cannot list frames: {e}")))?;
    let mut frames = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| err(format!("cannot list frames: {e}")))?;
        if entry.file_type().map(|t| t.is_dir()).unwrap_or(false) {
            frames.push(FrameEntry {
                id: entry.file_name().to_string_lossy().into_owned(),
                dir: entry.path(),
            });
        }
    }
    if frames.is_empty() {
        return Err(err(
            "no frame folders inside (expected <input>/<frame_id>/CAM_F0.jpg ...)".into(),
        ));
    }
    frames.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(frames)
}

/// The image `<dir>/<stem>.{jpg,jpeg,png}`, if there is one.
pub fn find_image(dir: &Path, stem: &str) -> Option<PathBuf> {
    EXTENSIONS
        .iter()
        .map(|ext| dir.join(format!("{stem}.{ext}")))
        .find(|p| p.is_file())
}

/// JPEG decoders fill a truncated scan with grey and carry on; the official loader (PIL) refuses
/// such a file, and so do we. The end-of-image marker must close the file (trailing padding
/// allowed); inside entropy-coded data 0xFF is always stuffed, so the marker cannot occur early
/// in the last bytes by accident.
fn check_jpeg_complete(path: &Path, bytes: &[u8]) -> Result<()> {
    let is_jpeg = bytes.starts_with(&[0xFF, 0xD8]);
    let tail = &bytes[bytes.len().saturating_sub(64)..];
    if is_jpeg && !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
        return Err(Error::File {
            path: path.to_path_buf(),
            detail: "truncated JPEG (no end-of-image marker)".into(),
        });
    }
    Ok(())
}

pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let err = |detail: String| Error::File {
        path: path.to_path_buf(),
        detail,
    };
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot open: {e}")))?;
    check_jpeg_complete(path, &bytes)?;
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| err(format!("cannot read: {e}")))?;
    let img = reader
        .decode()
        .map_err(|e| err(format!("not a readable image: {e}")))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    RgbImage::new(w as usize, h as usize, img.into_raw())
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct EgoJson {
    driving_command: Vec<f32>,
    velocity: Vec<f32>,
    acceleration: Vec<f32>,
}

/// Reads `ego.json`: `{"driving_command":[l,s,r,u], "velocity":[vx,vy], "acceleration":[ax,ay]}`.
pub fn read_ego(path: &Path) -> Result<EgoStatus> {
    let err = |detail: String| Error::File {
        path: path.to_path_buf(),
        detail,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read: {e}")))?;
    let ego: EgoJson =
        serde_json::from_str(&text).map_err(|e| err(format!("malformed ego status: {e}")))?;
    let fixed = |name: &str, v: &[f32], n: usize| -> Result<Vec<f32>> {
        if v.len() != n {
            return Err(err(format!(
                "'{name}' has {} values, expected {n}",
                v.len()
            )));
        }
        if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
            return Err(err(format!("'{name}' has a non-finite value {bad}")));
        }
        Ok(v.to_vec())
    };
    let c = fixed("driving_command", &ego.driving_command, 4)?;
    let v = fixed("velocity", &ego.velocity, 2)?;
    let a = fixed("acceleration", &ego.acceleration, 2)?;
    Ok(EgoStatus {
        driving_command: [c[0], c[1], c[2], c[3]],
        velocity: [v[0], v[1]],
        acceleration: [a[0], a[1]],
    })
}

/// Loads one frame: the three cameras (or `stitched.png` when `stitched`) and `ego.json`.
pub fn load_frame(entry: &FrameEntry, stitched: bool) -> Result<Frame> {
    let status = read_ego(&entry.dir.join("ego.json"))?;
    let missing = |stem: &str| Error::File {
        path: entry.dir.clone(),
        detail: format!("no {stem}.jpg, {stem}.jpeg or {stem}.png"),
    };
    let images = if stitched {
        let path = find_image(&entry.dir, "stitched").ok_or_else(|| missing("stitched"))?;
        FrameImages::Stitched(read_rgb(&path)?)
    } else {
        let mut cams = Vec::with_capacity(3);
        for stem in FRONT_CAMERAS {
            let path = find_image(&entry.dir, stem).ok_or_else(|| missing(stem))?;
            let img = read_rgb(&path)?;
            if (img.width, img.height) != (CAMERA_SIZE.width, CAMERA_SIZE.height) {
                return Err(Error::File {
                    path,
                    detail: format!(
                        "{}x{} image; the official crop is defined for {CAMERA_SIZE} (use --stitched for pre-stitched input)",
                        img.width, img.height
                    ),
                });
            }
            cams.push(img);
        }
        let right = cams.pop();
        let front = cams.pop();
        let left = cams.pop();
        match (left, front, right) {
            (Some(left), Some(front), Some(right)) => FrameImages::Cameras { left, front, right },
            _ => return Err(missing("CAM_L0")),
        }
    };
    Ok(Frame { images, status })
}

/// Loads the five cameras of a frame for the crop-and-shift view rotated by `angle_deg`.
pub fn load_panorama(entry: &FrameEntry, angle_deg: f64) -> Result<Frame> {
    let status = read_ego(&entry.dir.join("ego.json"))?;
    let mut cams = Vec::with_capacity(5);
    for stem in PANORAMA_CAMERAS {
        let path = find_image(&entry.dir, stem).ok_or_else(|| Error::File {
            path: entry.dir.clone(),
            detail: format!("no {stem}.jpg, {stem}.jpeg or {stem}.png (the rotated view needs all five cameras)"),
        })?;
        let img = read_rgb(&path)?;
        if (img.width, img.height) != (CAMERA_SIZE.width, CAMERA_SIZE.height) {
            return Err(Error::File {
                path,
                detail: format!(
                    "{}x{} image; the panorama is defined for {CAMERA_SIZE}",
                    img.width, img.height
                ),
            });
        }
        cams.push(img);
    }
    let cameras: Box<[RgbImage; 5]> = cams
        .into_boxed_slice()
        .try_into()
        .map_err(|_| Error::Input("five cameras expected".into()))?;
    Ok(Frame {
        images: FrameImages::Panorama { cameras, angle_deg },
        status,
    })
}

/// Reads a ground-truth trajectory: a JSON array of `[x, y, heading]`, or an object with such an
/// array under `"trajectory"`.
pub fn read_trajectory(path: &Path) -> Result<Vec<[f32; 3]>> {
    let err = |detail: String| Error::File {
        path: path.to_path_buf(),
        detail,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read: {e}")))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| err(format!("malformed JSON: {e}")))?;
    let poses = v.get("trajectory").unwrap_or(&v);
    serde_json::from_value::<Vec<[f32; 3]>>(poses.clone())
        .map_err(|e| err(format!("expected [[x, y, heading], ...]: {e}")))
}
