//! JPEG decoding as NAVSIM's loader sees it. The official feature builder reads cameras with
//! `np.array(PIL.Image.open(path))`: Pillow on libjpeg-turbo with the accurate integer IDCT and
//! fancy upsampling, the EXIF orientation not applied. Decoding with libjpeg-turbo itself, with
//! the same settings, gives the same bytes (tests/jpeg.rs checks every layout against Pillow).
//! The library is the decoder of libjpeg-turbo as MozJPEG carries it, built by `cc` alone
//! (`mozjpeg-sys`), through its TurboJPEG interface (`turbo.rs`).
//! Greyscale files decode to equal R, G and B (Pillow's `.convert("RGB")` and cv2's alike); CMYK
//! and YCCK files to Pillow's `.convert("RGB")` of them (cv2.imread converts CMYK differently).

use std::path::Path;

use crate::error::{Error, Result};
use crate::model::RgbImage;
use crate::Size;

#[cfg(feature = "jpeg-turbo")]
mod turbo;

fn error(path: &Path, detail: impl Into<String>) -> Error {
    Error::File {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

/// libjpeg fills a truncated scan with grey and warns; the decoder stops at any warning, so such
/// a file is refused (as Pillow refuses it). Bytes after the end-of-image marker are ignored, as
/// libjpeg and Pillow ignore them. A file with no end-of-image marker at all is said to be
/// truncated, whatever libjpeg called it.
#[cfg_attr(not(feature = "jpeg-turbo"), allow(dead_code))]
fn truncation_named(bytes: &[u8], detail: String) -> String {
    if bytes.windows(2).any(|w| w == [0xFF, 0xD9]) {
        detail
    } else {
        format!("truncated JPEG (no end-of-image marker; libjpeg-turbo: {detail})")
    }
}

/// Whether `bytes` start like a JPEG file.
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8])
}

/// Decodes `bytes` (the contents of `path`) to packed RGB. `check` sees the size from the
/// header first, so an image it refuses costs no decoding and no allocation.
pub fn decode(
    path: &Path,
    bytes: &[u8],
    check: impl FnOnce(Size) -> Result<()>,
) -> Result<RgbImage> {
    decode_complete(path, bytes, check)
}

#[cfg(feature = "jpeg-turbo")]
fn decode_complete(
    path: &Path,
    bytes: &[u8],
    check: impl FnOnce(Size) -> Result<()>,
) -> Result<RgbImage> {
    let bad = |detail: String| {
        error(
            path,
            format!("not a decodable JPEG: {}", truncation_named(bytes, detail)),
        )
    };
    let mut decoder = turbo::Decompressor::new().map_err(bad)?;
    let header = decoder.read_header(bytes).map_err(bad)?;
    let size = Size::new(header.width, header.height);
    check(size)?;
    let channels = if header.cmyk { 4 } else { 3 };
    let mut pixels = vec![0u8; size.pixels() * channels];
    decoder
        .decompress(bytes, &header, &mut pixels)
        .map_err(bad)?;
    let data = if header.cmyk {
        cmyk_to_rgb(&pixels)
    } else {
        pixels
    };
    RgbImage::new(size.width, size.height, data)
}

/// Whether libjpeg-turbo's SIMD code is in this build: on x86 when `nasm` was on the PATH at
/// build time, on ARM when gcc or clang built it. Without it the portable C code decodes to the
/// same bytes, slower.
pub fn simd_decoding() -> bool {
    #[cfg(feature = "jpeg-turbo")]
    {
        turbo::simd_idct()
    }
    #[cfg(not(feature = "jpeg-turbo"))]
    {
        false
    }
}

#[cfg(not(feature = "jpeg-turbo"))]
fn decode_complete(
    path: &Path,
    _bytes: &[u8],
    _check: impl FnOnce(Size) -> Result<()>,
) -> Result<RgbImage> {
    Err(error(
        path,
        "this build has no JPEG decoder (the 'jpeg-turbo' feature is off); decode the cameras \
         elsewhere or rebuild with it",
    ))
}

/// libjpeg returns Adobe CMYK as stored, inverted: 255 - C. Pillow inverts it back and converts
/// with `R = (255 - C) * (255 - K) / 255` rounded to nearest, i.e. the product of the stored
/// values.
#[cfg_attr(not(feature = "jpeg-turbo"), allow(dead_code))]
fn cmyk_to_rgb(stored: &[u8]) -> Vec<u8> {
    let mul = |a: u8, b: u8| {
        let t = u32::from(a) * u32::from(b) + 128;
        ((t + (t >> 8)) >> 8) as u8
    };
    stored
        .chunks_exact(4)
        .flat_map(|p| [mul(p[0], p[3]), mul(p[1], p[3]), mul(p[2], p[3])])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cmyk_products_round_to_nearest() {
        // (255 - C)(255 - K) / 255 for stored values a = 255 - C, b = 255 - K.
        for a in 0..=255u32 {
            for b in [0u32, 1, 127, 128, 200, 254, 255] {
                let want = (f64::from(a * b) / 255.0).round() as u8;
                assert_eq!(cmyk_to_rgb(&[a as u8, 0, 0, b as u8])[0], want, "{a} {b}");
            }
        }
    }

    #[test]
    #[cfg(feature = "jpeg-turbo")]
    fn truncated_and_foreign_files_are_refused() {
        let p = Path::new("x.jpg");
        assert!(decode(p, &[0xFF, 0xD8, 0xFF, 0xE0, 0, 0], |_| Ok(()))
            .unwrap_err()
            .to_string()
            .contains("truncated"));
        assert!(is_jpeg(&[0xFF, 0xD8, 0xFF]) && !is_jpeg(b"\x89PNG"));
    }
}
