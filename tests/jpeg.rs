//! JPEG decoding against Pillow, NAVSIM's loader: every fixture under tests/fixtures/jpeg (and
//! the held-out set in tests/fixtures/jpeg_heldout, made after the decoder was written) decodes
//! to exactly the bytes Pillow gives (tools/make_jpeg_fixtures.py). Needs no GPU.

use std::path::{Path, PathBuf};

use dsup_wgpu::io::frames::{read_rgb, read_rgb_sized};
use dsup_wgpu::Size;

fn fixtures(set: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(set)
}

/// Decodes every fixture of `set`; returns how many there were and which layouts they cover.
fn check_set(set: &str) -> (usize, Vec<String>) {
    let dir = fixtures(set);
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let entries = manifest.as_object().unwrap();
    let mut failures = Vec::new();
    for (name, m) in entries {
        let want = std::fs::read(dir.join(format!("{name}.rgb"))).unwrap();
        let (w, h) = (m["width"].as_u64().unwrap(), m["height"].as_u64().unwrap());
        match read_rgb(&dir.join(format!("{name}.jpg"))) {
            Ok(img) if (img.width as u64, img.height as u64) != (w, h) => failures.push(format!(
                "{name}: {}x{}, want {w}x{h}",
                img.width, img.height
            )),
            Ok(img) if img.data != want => {
                let differ = img.data.iter().zip(&want).filter(|(a, b)| a != b).count();
                failures.push(format!("{name}: {differ} of {} bytes differ", want.len()));
            }
            Ok(_) => {}
            Err(e) => failures.push(format!("{name}: {e}")),
        }
    }
    assert!(failures.is_empty(), "{set}: {}", failures.join("\n"));
    let kinds = entries
        .iter()
        .map(|(n, m)| format!("{} {}", m["encoder"], &n[n.rfind('_').unwrap_or(0)..]))
        .collect();
    (entries.len(), kinds)
}

#[test]
fn every_layout_decodes_as_pillow_does() {
    let (n, kinds) = check_set("jpeg");
    assert!(n >= 100, "{n} fixtures");
    // Baseline and progressive, every subsampling, restart markers, greyscale, CMYK, EXIF.
    for layout in [
        "_444",
        "_422",
        "_420",
        "_411",
        "_440",
        "_progressive",
        "_restart",
        "_grey",
        "_cmyk",
        "_rotated",
    ] {
        assert!(
            kinds.iter().any(|k| k.ends_with(layout)),
            "no {layout} fixture"
        );
    }
}

#[test]
fn the_held_out_set_decodes_as_pillow_does() {
    let (n, _) = check_set("jpeg_heldout");
    assert!(n >= 80, "{n} fixtures");
}

#[test]
fn the_demo_cameras_decode_as_pillow_does() {
    // Full-size 4:2:0 frames as NAVSIM records them; the hashes are of Pillow's decode.
    let dir = fixtures("jpeg_cameras");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    for (file, want) in manifest.as_object().unwrap() {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(file);
        let img = read_rgb_sized(&path, Size::new(1920, 1080), "a camera").unwrap();
        assert_eq!(
            sha256_hex(&img.data),
            want.as_str().unwrap(),
            "{}",
            path.display()
        );
    }
}

fn sha256_hex(data: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(data)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn scratch(name: &str, bytes: &[u8]) -> PathBuf {
    let p = std::env::temp_dir().join(format!("dsup-jpeg-{}-{name}", std::process::id()));
    std::fs::write(&p, bytes).unwrap();
    p
}

fn error_of(path: &Path) -> String {
    match read_rgb(path) {
        Ok(img) => panic!("{} decoded to {}x{}", path.display(), img.width, img.height),
        Err(e) => e.to_string(),
    }
}

#[test]
fn damaged_files_are_refused() {
    let good = std::fs::read(fixtures("jpeg").join("pil_95x61_q95_420.jpg")).unwrap();
    let truncated = scratch("truncated.jpg", &good[..good.len() * 2 / 3]);
    let err = error_of(&truncated);
    assert!(err.contains("truncated"), "{err}");
    // Entropy-coded data cut out of the middle, the end intact: libjpeg warns, we refuse.
    let mut cut = good[..good.len() / 2].to_vec();
    cut.extend_from_slice(&good[good.len() - 200..]);
    let corrupt = scratch("corrupt.jpg", &cut);
    let err = error_of(&corrupt);
    assert!(err.contains("not a decodable JPEG"), "{err}");
    let header_only = scratch("header.jpg", &[0xFF, 0xD8, 0xFF, 0xD9]);
    assert!(error_of(&header_only).contains("not a decodable JPEG"));
    for p in [truncated, corrupt, header_only] {
        let _ = std::fs::remove_file(p);
    }
}

/// Pillow (NAVSIM's loader) and libjpeg stop at the end-of-image marker and ignore what follows
/// it: padding, an appended thumbnail, another file's bytes.
#[test]
fn bytes_after_the_end_of_image_are_ignored_as_pillow_does() {
    let dir = fixtures("jpeg");
    let name = "pil_95x61_q95_420";
    let good = std::fs::read(dir.join(format!("{name}.jpg"))).unwrap();
    let want = std::fs::read(dir.join(format!("{name}.rgb"))).unwrap();
    let mut trailers: Vec<(&str, Vec<u8>)> = vec![
        ("zeros", vec![0; 4096]),
        ("every byte", (0..=255u8).cycle().take(5000).collect()),
    ];
    // A second JPEG appended whole (its own start and end markers).
    trailers.push(("another jpeg", good.clone()));
    for (what, trailer) in trailers {
        let mut bytes = good.clone();
        bytes.extend_from_slice(&trailer);
        let path = scratch(&format!("trailing-{}.jpg", what.replace(' ', "-")), &bytes);
        let img = read_rgb(&path).unwrap_or_else(|e| panic!("{what}: {e}"));
        assert!(
            img.data == want,
            "{what}: decoded to other bytes than Pillow's"
        );
        let _ = std::fs::remove_file(path);
    }
}

#[test]
fn the_size_is_checked_before_decoding() {
    let path = fixtures("jpeg").join("pil_95x61_q95_420.jpg");
    let err = read_rgb_sized(&path, Size::new(1920, 1080), "a camera is 1920x1080")
        .unwrap_err()
        .to_string();
    assert!(err.contains("95x61 image; a camera is 1920x1080"), "{err}");
    // A header claiming 65000 x 65000 pixels: refused without decoding or allocating.
    let mut huge = std::fs::read(&path).unwrap();
    let sof = huge
        .windows(2)
        .position(|w| w == [0xFF, 0xC0])
        .expect("a baseline frame header");
    huge[sof + 5..sof + 9].copy_from_slice(&[0xFD, 0xE8, 0xFD, 0xE8]);
    let huge = scratch("huge.jpg", &huge);
    let err = error_of(&huge);
    assert!(
        err.contains("65000x65000") && err.contains("pixels"),
        "{err}"
    );
    let _ = std::fs::remove_file(huge);
}
