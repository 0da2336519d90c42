//! Running the `dsup-wgpu` binary on small inputs made in the test.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn command(args: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dsup-wgpu"));
    cmd.args(args).current_dir(root());
    cmd
}

/// Whether two plans' scores agree to float rounding: kernels that sum in another order (16-lane
/// subgroups against none, llvmpipe at 512 against 256 bits) may move the last bits.
pub fn scores_agree(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-5 * b.abs().max(1.0)
}

pub fn dsup(args: &[&str]) -> Output {
    dsup_with(args, &[])
}

/// Longer than any run in the suite takes by far: past it, the run is taken to hang on
/// something (a FIFO, a device) and killed, so a hang fails the test instead of stalling CI.
pub const HANG_LIMIT: std::time::Duration = std::time::Duration::from_secs(300);

pub fn dsup_with(args: &[&str], env: &[(&str, &OsStr)]) -> Output {
    let mut cmd = command(args);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run dsup-wgpu");
    let drain = |pipe: Option<Box<dyn std::io::Read + Send>>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            if let Some(mut pipe) = pipe {
                let _ = pipe.read_to_end(&mut bytes);
            }
            bytes
        })
    };
    let stdout = drain(child.stdout.take().map(|p| Box::new(p) as _));
    let stderr = drain(child.stderr.take().map(|p| Box::new(p) as _));
    let start = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait for dsup-wgpu") {
            break status;
        }
        if start.elapsed() > HANG_LIMIT {
            let _ = child.kill();
            panic!("dsup-wgpu {args:?} hung: killed after {HANG_LIMIT:?}");
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    };
    Output {
        status,
        stdout: stdout.join().expect("stdout reader"),
        stderr: stderr.join().expect("stderr reader"),
    }
}

pub fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// A fresh folder for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dsup-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn copy_frame(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

/// `copies` copies of the three demo frames under `dir`, ids `NNN_0001` ...
pub fn demo_frames(dir: &Path, copies: usize) -> PathBuf {
    for c in 0..copies {
        for f in ["0001", "0002", "0003"] {
            copy_frame(
                &root().join("examples/frames").join(f),
                &dir.join(format!("{c:03}_{f}")),
            );
        }
    }
    dir.to_path_buf()
}

/// The stderr lines that start with `error:`.
pub fn error_lines(o: &Output) -> Vec<String> {
    text(&o.stderr)
        .lines()
        .filter(|l| l.starts_with("error:"))
        .map(str::to_string)
        .collect()
}

/// Runs `args` under an address-space cap, so that a size which makes the process try to
/// allocate without bound fails the test instead of the machine.
pub fn dsup_capped(args: &[&str], cap_bytes: u64) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    let mut cmd = command(args);
    // SAFETY: setrlimit only, between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            let limit = libc::rlimit {
                rlim_cur: cap_bytes,
                rlim_max: cap_bytes,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &limit) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.output().unwrap()
}
