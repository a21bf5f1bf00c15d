//! Build-script helpers: native library rpaths for every crate that links libmujoco or
//! libtorch, and the commit a binary is built from.
//!
//! `.cargo/config.toml` points `MUJOCO_DYNAMIC_LINK_DIR` and `LIBTORCH` at the tree that
//! `deploy/setup.sh` lays out. Linking finds the libraries there, but the loader would not at
//! run time; recording the directories as rpaths lets `cargo run`/`cargo test` binaries start
//! with nothing exported. Containers override them with their own library path.

use std::env;
use std::path::Path;
use std::process::Command;

/// Emits an rpath link argument for each native library directory that is configured.
/// Call from `build.rs` of a crate whose binaries, tests or examples load those libraries.
pub fn link_native_rpaths() {
    let dirs = [
        env::var("MUJOCO_DYNAMIC_LINK_DIR").ok(),
        env::var("LIBTORCH").ok().map(|root| format!("{root}/lib")),
    ];
    for dir in dirs.into_iter().flatten() {
        if Path::new(&dir).is_dir() {
            println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
        } else {
            println!(
                "cargo::warning=native library directory {dir} is missing; run deploy/setup.sh"
            );
        }
    }
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo::rerun-if-env-changed=LIBTORCH");
}

/// Sets `PTN_COMMIT` for the crate to the short commit its source is built from ("unknown"
/// outside a git checkout), rebuilding it on every commit or checkout.
pub fn embed_commit() {
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
    };
    let commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    println!("cargo::rustc-env=PTN_COMMIT={commit}");
    // Every commit and checkout appends to HEAD's log.
    if let Some(log) = git(&[
        "rev-parse",
        "--path-format=absolute",
        "--git-path",
        "logs/HEAD",
    ]) {
        println!("cargo::rerun-if-changed={log}");
    }
}
