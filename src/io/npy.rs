//! The trajectory vocabularies' file format: a NumPy `.npy` array of little-endian f32 in C
//! order (format versions 1 to 3), read whole after its header is checked.

use std::path::Path;

use crate::error::{Error, Result};
use crate::files::read_regular;

/// The largest array read (the official 8192-entry vocabulary is 3.9 MB).
const MAX_NPY_BYTES: u64 = 1 << 30;

/// The shape and the values of the f32 array in `path`.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = read_regular(path, MAX_NPY_BYTES)?;
    parse_f32(&bytes).map_err(|detail| Error::File {
        path: path.to_path_buf(),
        detail,
    })
}

fn parse_f32(bytes: &[u8]) -> std::result::Result<(Vec<usize>, Vec<f32>), String> {
    let not_npy = || "not a NumPy .npy file".to_string();
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(not_npy());
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(format!("NumPy format version {v}, expected 1 to 3")),
    };
    let header = bytes
        .get(start..start + header_len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(not_npy)?;
    let value_of = |key: &str| -> Option<&str> {
        let at = header.find(&format!("'{key}'"))? + key.len() + 2;
        Some(header[at..].trim_start().strip_prefix(':')?.trim_start())
    };
    let descr = value_of("descr").ok_or_else(not_npy)?;
    if !descr.starts_with("'<f4'") {
        return Err(format!(
            "dtype {}, expected little-endian float32 ('<f4')",
            descr.split(',').next().unwrap_or(descr)
        ));
    }
    if !value_of("fortran_order").is_some_and(|v| v.starts_with("False")) {
        return Err("a Fortran-order array; expected C order".into());
    }
    let shape_text = value_of("shape")
        .and_then(|v| v.strip_prefix('('))
        .and_then(|v| v.split(')').next())
        .ok_or_else(not_npy)?;
    let shape = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| not_npy()))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(not_npy)?;
    let data = &bytes[start + header_len..];
    if data.len() != count * 4 {
        return Err(format!(
            "shape {shape:?} needs {} bytes of data, the file has {}",
            count * 4,
            data.len()
        ));
    }
    Ok((shape, bytemuck::pod_collect_to_vec(data)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, shape: &str, values: &[f32]) -> Vec<u8> {
        let mut header =
            format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((header.len() as u16).to_le_bytes());
        out.extend(header.as_bytes());
        out.extend(bytemuck::cast_slice(values));
        out
    }

    #[test]
    fn reads_what_numpy_writes_and_names_what_it_refuses() {
        let v: Vec<f32> = (0..24).map(|i| i as f32 * 0.5).collect();
        let (shape, got) = parse_f32(&npy("<f4", "(2, 4, 3)", &v)).unwrap();
        assert_eq!((shape, got), (vec![2, 4, 3], v.clone()));
        assert!(parse_f32(&npy("<f8", "(2, 4, 3)", &v))
            .unwrap_err()
            .contains("float32"));
        assert!(parse_f32(&npy("<f4", "(2, 4, 4)", &v))
            .unwrap_err()
            .contains("bytes"));
        assert!(parse_f32(b"PK\x03\x04 not npy").is_err());
    }
}
