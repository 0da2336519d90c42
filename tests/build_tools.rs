//! The default build needs cargo and a C compiler, nothing else: no crate in its dependency tree
//! may drive cmake (as libjpeg-turbo's own build did), which a fresh machine does not have.

use std::process::Command;

#[test]
fn default_build_needs_no_cmake() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let output = Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "--edges",
            "normal,build",
            "--prefix",
            "none",
            "--format",
            "{p}",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo runs");
    let tree = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success() && tree.contains("dsup-wgpu v"),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(
        tree.contains("mozjpeg-sys v"),
        "the JPEG decoder left the default build:\n{tree}"
    );
    let needs_cmake: Vec<&str> = tree
        .lines()
        .filter(|line| line.starts_with("cmake v"))
        .collect();
    assert!(
        needs_cmake.is_empty(),
        "the default build needs cmake again: {needs_cmake:?}"
    );
}

/// The lock files list the packages of every target (cargo tree above sees this host's only):
/// none of them may be the cmake crate, for the library, the Python package or the web page.
#[test]
fn no_lock_file_holds_the_cmake_crate() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for lock in ["Cargo.lock", "python/Cargo.lock", "web/Cargo.lock"] {
        let text = std::fs::read_to_string(root.join(lock)).expect("a committed lock file");
        assert!(
            text.contains("[[package]]"),
            "{lock} is not a Cargo lock file"
        );
        assert!(
            !text.lines().any(|l| l.trim() == r#"name = "cmake""#),
            "{lock} holds the cmake crate: a build step needs cmake again"
        );
    }
}
