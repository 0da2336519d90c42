//! Reading input files the safe way: regular files only (opening never waits on a FIFO or a
//! device), and never more than a stated size.

use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};

/// Reads `path` whole if it is a regular file (after following symlinks) of at most
/// `max_bytes`.
pub fn read_regular(path: &Path, max_bytes: u64) -> Result<Vec<u8>> {
    let err = |detail: String| Error::File {
        path: path.to_path_buf(),
        detail,
    };
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        // Opening a FIFO for reading would wait for a writer.
        options.custom_flags(libc::O_NONBLOCK);
    }
    let file = options
        .open(path)
        .map_err(|e| err(format!("cannot open: {e}")))?;
    let meta = file
        .metadata()
        .map_err(|e| err(format!("cannot open: {e}")))?;
    if !meta.is_file() {
        return Err(err("not a regular file".into()));
    }
    if meta.len() > max_bytes {
        return Err(err(format!(
            "{} bytes; files of more than {max_bytes} bytes are refused",
            meta.len()
        )));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    // The file may grow while it is read; the limit holds anyway.
    file.take(max_bytes + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| err(format!("cannot read: {e}")))?;
    if bytes.len() as u64 > max_bytes {
        return Err(err(format!(
            "grew past {max_bytes} bytes while it was read"
        )));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_small_regular_files_are_read() {
        let dir = std::env::temp_dir().join(format!("dsup-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let small = dir.join("small");
        std::fs::write(&small, b"12345").unwrap();
        assert_eq!(read_regular(&small, 5).unwrap(), b"12345");
        let err = read_regular(&small, 4).unwrap_err().to_string();
        assert!(err.contains("5 bytes") && err.contains("refused"), "{err}");
        assert!(read_regular(&dir, 100)
            .unwrap_err()
            .to_string()
            .contains("not a regular file"));
        #[cfg(unix)]
        {
            assert!(read_regular(Path::new("/dev/zero"), 100)
                .unwrap_err()
                .to_string()
                .contains("not a regular file"));
            let fifo = dir.join("fifo");
            let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
            // SAFETY: a valid C string; mkfifo only creates the node.
            assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
            assert!(read_regular(&fifo, 100)
                .unwrap_err()
                .to_string()
                .contains("not a regular file"));
        }
        let _ = std::fs::remove_dir_all(dir);
    }
}
