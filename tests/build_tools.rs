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

/// The workspace's one lock file lists the packages of every member and target (cargo tree
/// above sees this host's only): none may be the cmake crate, for the library, the Python
/// package, the web page or the fuzz targets. No member keeps a lock file of its own.
#[test]
fn no_lock_file_holds_the_cmake_crate() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for member in ["python", "web", "fuzz"] {
        assert!(
            !root.join(member).join("Cargo.lock").exists(),
            "{member}/Cargo.lock: the members share the workspace's lock file"
        );
    }
    let text = std::fs::read_to_string(root.join("Cargo.lock")).expect("a committed lock file");
    for member in ["dsup-wgpu-python", "dsup-wgpu-web", "dsup-wgpu-fuzz"] {
        assert!(
            text.contains(&format!("name = \"{member}\"")),
            "Cargo.lock does not lock {member}: is it still a workspace member?"
        );
    }
    assert!(
        !text.lines().any(|l| l.trim() == r#"name = "cmake""#),
        "Cargo.lock holds the cmake crate: a build step needs cmake again"
    );
}
