//! NAVSIM/OpenScene-style frame folders: `<input>/<frame_id>/{CAM_L0,CAM_F0,CAM_R0}.{jpg,png}`
//! and `ego.json`, or `stitched.png` at the model's input size.

use std::path::{Path, PathBuf};

use crate::camera::{CAMERA_SIZE, FRONT_CAMERAS, PANORAMA_CAMERAS};
use crate::error::{Error, Result};
use crate::files;
use crate::io::jpeg;
use crate::model::{EgoStatus, Frame, FrameImages, RgbImage};
use crate::Size;

const EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];

/// One frame folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameEntry {
    /// The folder's name as a frame id (see [`frame_id`]).
    pub id: String,
    /// The folder itself, under the input folder.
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
        // A symlinked frame folder counts; a symlink to anything else does not, nor an
        // interrupted run's temporary folder.
        if std::fs::metadata(entry.path()).is_ok_and(|m| m.is_dir())
            && !files::is_temporary_name(&entry.file_name())
        {
            frames.push(FrameEntry {
                id: frame_id(&entry.file_name()),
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
    if let Some(w) = frames.windows(2).find(|w| w[0].id == w[1].id) {
        return Err(err(format!(
            "two frame folders have the id '{}': {} and {}",
            w[0].id,
            w[0].dir.display(),
            w[1].dir.display()
        )));
    }
    Ok(frames)
}

/// A folder name as a frame id: UTF-8 names as they are, other bytes written `\xNN`, so two
/// different names never share an id by accident (a UTF-8 name spelling out such an escape can;
/// [`list_frames`] refuses the pair).
pub fn frame_id(name: &std::ffi::OsStr) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let mut id = String::new();
        for chunk in name.as_bytes().utf8_chunks() {
            id.push_str(chunk.valid());
            for b in chunk.invalid() {
                id.push_str(&format!("\\x{b:02x}"));
            }
        }
        id
    }
    #[cfg(not(unix))]
    {
        name.to_string_lossy().into_owned()
    }
}

/// The image `<dir>/<stem>.{jpg,jpeg,png}`, if there is one.
/// Anything of that name counts (a directory, a FIFO, a broken symlink): reading it then says
/// what is wrong with it, rather than that it is missing.
pub fn find_image(dir: &Path, stem: &str) -> Option<PathBuf> {
    EXTENSIONS
        .iter()
        .map(|ext| dir.join(format!("{stem}.{ext}")))
        .find(|p| std::fs::symlink_metadata(p).is_ok())
}

/// The largest JSON side file read (ego status, ground truth).
pub const MAX_JSON_BYTES: u64 = 1 << 20;

/// A small UTF-8 text file (a BOM is allowed).
fn read_json_text(path: &Path) -> Result<String> {
    let bytes = files::read_regular(path, MAX_JSON_BYTES)?;
    let text = String::from_utf8(bytes).map_err(|e| Error::File {
        path: path.to_path_buf(),
        detail: format!("not UTF-8 text: {e}"),
    })?;
    Ok(match text.strip_prefix('\u{feff}') {
        Some(rest) => rest.to_string(),
        None => text,
    })
}

/// The most pixels any image may have: a file claiming more is refused from its header.
pub const MAX_IMAGE_PIXELS: usize = 4096 * 4096;
/// The largest image file read (a 1920x1080 camera JPEG is a few MB even at quality 100).
pub const MAX_IMAGE_FILE_BYTES: u64 = 64 << 20;

/// The RGB image at `path` (JPEG through [`jpeg::decode`], PNG through the `image` crate).
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    read_image(path, |_| Ok(()))
}

/// As [`read_rgb`], for an image that must be `size`; `why` ends the error when it is not.
pub fn read_rgb_sized(path: &Path, size: Size, why: &str) -> Result<RgbImage> {
    read_image(path, |got| {
        if got == size {
            Ok(())
        } else {
            Err(Error::File {
                path: path.to_path_buf(),
                detail: format!("{got} image; {why}"),
            })
        }
    })
}

fn read_image(path: &Path, check: impl FnOnce(Size) -> Result<()>) -> Result<RgbImage> {
    let err = |detail: String| Error::File {
        path: path.to_path_buf(),
        detail,
    };
    let bytes = files::read_regular(path, MAX_IMAGE_FILE_BYTES)?;
    let check = |size: Size| {
        if size.pixels() == 0 || size.pixels() > MAX_IMAGE_PIXELS {
            return Err(err(format!(
                "{size} image: outside 1 to {MAX_IMAGE_PIXELS} pixels"
            )));
        }
        check(size)
    };
    if jpeg::is_jpeg(&bytes) {
        return jpeg::decode(path, &bytes, check);
    }
    let reader = || {
        image::ImageReader::new(std::io::Cursor::new(&bytes))
            .with_guessed_format()
            .map_err(|e| err(format!("cannot read: {e}")))
    };
    let (w, h) = reader()?
        .into_dimensions()
        .map_err(|e| err(format!("not a readable image: {e}")))?;
    check(Size::new(w as usize, h as usize))?;
    let mut decoder = reader()?;
    let side = Some(MAX_IMAGE_PIXELS.isqrt() as u32);
    let mut limits = image::Limits::default();
    (limits.max_image_width, limits.max_image_height) = (side, side);
    // 16-bit RGBA at the largest size, with room for one conversion.
    limits.max_alloc = Some(2 * 8 * MAX_IMAGE_PIXELS as u64);
    decoder.limits(limits);
    let img = decoder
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
    parse_ego(&read_json_text(path)?, path)
}

/// Parses the text of an `ego.json` (see [`read_ego`]); `origin` names it in errors.
pub fn parse_ego(text: &str, origin: &Path) -> Result<EgoStatus> {
    let err = |detail: String| Error::File {
        path: origin.to_path_buf(),
        detail,
    };
    let ego: EgoJson =
        serde_json::from_str(text).map_err(|e| err(format!("malformed ego status: {e}")))?;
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

/// Loads one frame: the three cameras, or with `stitched` set `stitched.png`, which must be of
/// that size (checked from its header, before decoding), and `ego.json`.
pub fn load_frame(entry: &FrameEntry, stitched: Option<Size>) -> Result<Frame> {
    let status = read_ego(&entry.dir.join("ego.json"))?;
    let missing = |stem: &str| Error::File {
        path: entry.dir.clone(),
        detail: format!("no {stem}.jpg, {stem}.jpeg or {stem}.png"),
    };
    let images = if let Some(size) = stitched {
        let path = find_image(&entry.dir, "stitched").ok_or_else(|| missing("stitched"))?;
        FrameImages::Stitched(read_rgb_sized(
            &path,
            size,
            &format!("the model's input is {size}"),
        )?)
    } else {
        let mut cams = Vec::with_capacity(3);
        for stem in FRONT_CAMERAS {
            let path = find_image(&entry.dir, stem).ok_or_else(|| missing(stem))?;
            let img = read_rgb_sized(
                &path,
                CAMERA_SIZE,
                &format!(
                    "the official crop is defined for {CAMERA_SIZE} (use --stitched for pre-stitched input)"
                ),
            )?;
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
        let img = read_rgb_sized(
            &path,
            CAMERA_SIZE,
            &format!("the panorama is defined for {CAMERA_SIZE}"),
        )?;
        cams.push(img);
    }
    let cameras: Box<[RgbImage; 5]> =
        cams.into_boxed_slice()
            .try_into()
            .map_err(|c: Box<[RgbImage]>| Error::CameraCount {
                input: "panorama".into(),
                given: c.len(),
                expected: 5,
            })?;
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
    let text = read_json_text(path)?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| err(format!("malformed JSON: {e}")))?;
    let poses = v.get("trajectory").unwrap_or(&v);
    serde_json::from_value::<Vec<[f32; 3]>>(poses.clone())
        .map_err(|e| err(format!("expected [[x, y, heading], ...]: {e}")))
}

/// The size an image file's header gives (JPEG's frame header, PNG's IHDR), reading no more
/// than the header: how a whole training folder's cameras are checked before a run.
pub fn image_size(path: &Path) -> Result<Size> {
    use std::io::Read;
    let err = |detail: String| Error::File {
        path: path.to_path_buf(),
        detail,
    };
    let file = files::open_regular(path, err)?;
    let mut head = Vec::new();
    file.take(1 << 20)
        .read_to_end(&mut head)
        .map_err(|e| err(format!("cannot read: {e}")))?;
    if head.len() >= 24 && head.starts_with(b"\x89PNG\r\n\x1a\n") && &head[12..16] == b"IHDR" {
        let word =
            |at: usize| u32::from_be_bytes([head[at], head[at + 1], head[at + 2], head[at + 3]]);
        return Ok(Size::new(word(16) as usize, word(20) as usize));
    }
    if jpeg::is_jpeg(&head) {
        // Markers after SOI: each FFxx with a 2-byte length, until a start-of-frame (C0-CF but
        // C4 DHT, C8 JPG and CC DAC) gives the height and width.
        let mut at = 2;
        while at + 4 <= head.len() {
            if head[at] != 0xFF {
                break;
            }
            let marker = head[at + 1];
            if marker == 0xFF {
                at += 1;
                continue;
            }
            let len = u16::from_be_bytes([head[at + 2], head[at + 3]]) as usize;
            let frame = (0xC0..=0xCF).contains(&marker) && ![0xC4, 0xC8, 0xCC].contains(&marker);
            if frame && at + 9 <= head.len() {
                let h = u16::from_be_bytes([head[at + 5], head[at + 6]]) as usize;
                let w = u16::from_be_bytes([head[at + 7], head[at + 8]]) as usize;
                return Ok(Size::new(w, h));
            }
            at += 2 + len;
        }
        return Err(err("a JPEG without a readable frame header".into()));
    }
    Err(err("not a JPEG or PNG image".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The header-only size of a JPEG and a PNG against what decoding them gives.
    #[test]
    fn header_sizes_are_the_decoded_sizes() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        let jpeg = dir.join("jpeg/cv2_16x16_420.jpg");
        let camera = dir.join("../../examples/frames/0001/CAM_F0.jpg");
        let png = dir.join("../../docs/src/images/overlay-0002.png");
        for path in [jpeg, camera, png] {
            let decoded = read_rgb(&path).unwrap();
            assert_eq!(
                image_size(&path).unwrap(),
                Size::new(decoded.width, decoded.height),
                "{}",
                path.display()
            );
        }
        let not_an_image = dir.join("jpeg/cv2_16x16_420.rgb");
        assert!(image_size(&not_an_image).is_err());
    }
}
