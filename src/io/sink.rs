//! Where results go as they are made. Standard output and special files (a device, a FIFO, a
//! symlink to one) are written directly, record by record. A regular file is written under a
//! temporary name next to it (`.NAME.<random>.partial`, see `io::files`) and renamed over it at
//! the end, so a reader never sees half a run; the temporary holds every complete record the
//! moment it is written, so even a killed run leaves them, and `--resume` picks them up.

use std::collections::HashSet;
use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::files::{temp_prefix, AtomicFile, PARTIAL_SUFFIX};

fn error(path: &Path, detail: impl Into<String>) -> Error {
    Error::File {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

enum Kind {
    Stdout(std::io::Stdout),
    /// A device or FIFO, written in place.
    Direct(File, PathBuf),
    /// A regular file, replaced at the end; and the leftovers of interrupted runs it absorbed.
    Atomic(AtomicFile, Vec<PathBuf>),
}

/// The output of a run: standard output, a special file written in place, or a regular file
/// replaced atomically by [`Sink::finish`].
pub struct Sink {
    kind: Kind,
}

/// What `--resume` found: the frames already planned, and where they came from.
#[derive(Debug, Default)]
pub struct Resumed {
    /// Ids of the frames whose planned records were carried over; a resumed run skips them.
    pub planned: HashSet<String>,
    /// Records kept from the existing output, and recovered from interrupted runs' temporaries.
    pub kept: usize,
    /// Records recovered from interrupted runs' temporaries (not counted in `kept`).
    pub recovered: usize,
}

/// The frame a JSON Lines record is about, if it is a complete, planned one (a record with an
/// error is dropped on resume, so the frame is tried again).
fn planned_frame(line: &str) -> Option<String> {
    let v: serde_json::Value = serde_json::from_str(line).ok()?;
    if v.get("error").is_some() || v.get("trajectory").is_none() {
        return None;
    }
    v.get("frame")?.as_str().map(str::to_string)
}

impl Sink {
    /// The sink for `target` (`None` or `-`: standard output). With `resume`, a regular file's
    /// planned records (and those of interrupted runs' temporaries beside it) are carried into
    /// the new output first, and reported.
    pub fn open(target: Option<&Path>, resume: bool) -> Result<(Sink, Resumed)> {
        let Some(target) = target.filter(|t| t.as_os_str() != "-") else {
            if resume {
                return Err(Error::Input(
                    "--resume needs an output file to continue".into(),
                ));
            }
            let kind = Kind::Stdout(std::io::stdout());
            return Ok((Sink { kind }, Resumed::default()));
        };
        let link = std::fs::symlink_metadata(target).ok();
        let resolved = match &link {
            Some(m) if m.file_type().is_symlink() => std::fs::canonicalize(target)
                .map_err(|e| error(target, format!("a symlink that cannot be followed: {e}")))?,
            _ => target.to_path_buf(),
        };
        match std::fs::metadata(&resolved) {
            Ok(m) if m.is_dir() => return Err(error(target, "is a directory")),
            Ok(m) if !m.is_file() => {
                if resume {
                    return Err(error(target, "--resume needs a regular output file"));
                }
                let file = open_special(&resolved)?;
                return Ok((
                    Sink {
                        kind: Kind::Direct(file, resolved),
                    },
                    Resumed::default(),
                ));
            }
            _ => {}
        }
        let mut out = AtomicFile::create(&resolved)?;
        let mut resumed = Resumed::default();
        let mut leftovers = Vec::new();
        if resume {
            if resolved.is_file() {
                resumed.kept = carry_over(&resolved, &mut out, &mut resumed.planned)?;
            }
            for partial in interrupted_runs(&resolved, out.temp_path()) {
                resumed.recovered += carry_over(&partial, &mut out, &mut resumed.planned)?;
                leftovers.push(partial);
            }
        }
        Ok((
            Sink {
                kind: Kind::Atomic(out, leftovers),
            },
            resumed,
        ))
    }

    /// Writes one record (whole lines) and flushes it.
    pub fn write(&mut self, record: &str) -> Result<()> {
        let (w, path): (&mut dyn Write, Option<&Path>) = match &mut self.kind {
            Kind::Stdout(s) => (s, None),
            Kind::Direct(f, p) => (f, Some(p.as_path())),
            Kind::Atomic(f, _) => (f.file(), None),
        };
        w.write_all(record.as_bytes())
            .and_then(|()| w.flush())
            .map_err(|e| match path {
                Some(p) => error(p, format!("cannot write: {e}")),
                None => Error::Input(format!("cannot write the output: {e}")),
            })
    }

    /// Where the records are until [`Sink::finish`] (the temporary of a regular file).
    pub fn pending_path(&self) -> Option<&Path> {
        match &self.kind {
            Kind::Atomic(f, _) => Some(f.temp_path()),
            _ => None,
        }
    }

    /// Gives up after an error: a regular file's temporary is kept (it holds every record
    /// written, for `--resume`) and returned; the target is left as it was.
    pub fn abandon(self) -> Option<PathBuf> {
        match self.kind {
            Kind::Atomic(f, _) => f.keep(),
            _ => None,
        }
    }

    /// Renames a regular file's records into place and removes the temporaries it absorbed.
    pub fn finish(self) -> Result<()> {
        if let Kind::Atomic(f, leftovers) = self.kind {
            f.commit()?;
            for p in leftovers {
                let _ = std::fs::remove_file(p);
            }
        }
        Ok(())
    }
}

/// Opens a device or FIFO for writing without waiting for a FIFO's reader.
fn open_special(path: &Path) -> Result<File> {
    let mut options = std::fs::OpenOptions::new();
    options.write(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.custom_flags(libc::O_NONBLOCK);
    }
    let file = options.open(path).map_err(|e| {
        #[cfg(unix)]
        let no_reader = e.raw_os_error() == Some(libc::ENXIO);
        #[cfg(not(unix))]
        let no_reader = false;
        let why = if no_reader {
            "a FIFO nobody reads".to_string()
        } else {
            e.to_string()
        };
        error(path, format!("cannot write: {why}"))
    })?;
    #[cfg(unix)]
    {
        use std::os::unix::io::AsRawFd;
        // Writes should wait for a slow reader, not fail.
        // SAFETY: plain fcntl calls on a descriptor this function owns.
        unsafe {
            let fd = file.as_raw_fd();
            let flags = libc::fcntl(fd, libc::F_GETFL);
            libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK);
        }
    }
    Ok(file)
}

/// Temporaries an interrupted run (killed before it could rename) left next to `target`.
fn interrupted_runs(target: &Path, own: &Path) -> Vec<PathBuf> {
    let dir = target
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let prefix = temp_prefix(target);
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with(&prefix)
                && name.ends_with(PARTIAL_SUFFIX)
                && e.file_type().is_ok_and(|t| t.is_file())
        })
        .map(|e| e.path())
        .filter(|p| p != own)
        .collect();
    found.sort();
    found
}

/// Copies the planned records of `from` not seen yet into `out`; returns how many.
fn carry_over(from: &Path, out: &mut AtomicFile, planned: &mut HashSet<String>) -> Result<usize> {
    let file = File::open(from).map_err(|e| error(from, format!("cannot read: {e}")))?;
    let mut reader = BufReader::new(file);
    let mut line = String::new();
    let mut kept = 0;
    loop {
        line.clear();
        let n = reader
            .read_line(&mut line)
            .map_err(|e| error(from, format!("cannot read: {e}")))?;
        // The last line of a killed run may be cut short.
        if n == 0 || !line.ends_with('\n') {
            break;
        }
        if let Some(frame) = planned_frame(line.trim_end()) {
            if planned.insert(frame) {
                out.file()
                    .write_all(line.as_bytes())
                    .map_err(|e| error(out.temp_path(), format!("cannot write: {e}")))?;
                kept += 1;
            }
        }
    }
    Ok(kept)
}
