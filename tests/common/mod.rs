//! Helpers shared by the tests in this folder.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// The interpreter of the tests' Python environment (Gymnasium, safetensors); the set-up
/// (`tests/python/setup.sh`) runs once per test binary and fails the test loudly if it cannot.
pub fn python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| {
        let setup = repo_root().join("tests/python/setup.sh");
        let output = Command::new("bash")
            .arg(&setup)
            .output()
            .unwrap_or_else(|err| {
                panic!(
                    "this test needs the tests' Python environment: could not run {}: {err}",
                    setup.display()
                )
            });
        assert!(
            output.status.success(),
            "this test needs the tests' Python environment; {} failed:\n{}",
            setup.display(),
            String::from_utf8_lossy(&output.stderr)
        );
        PathBuf::from(String::from_utf8(output.stdout).unwrap().trim())
    })
}
