//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The repository root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_owned()
}

/// `../shared/data/perl_reference` beside the repository, when it exists.
pub fn reference_data() -> Option<PathBuf> {
    let dir = repo().parent()?.join("shared/data/perl_reference");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("note: {} is absent; tests against the paper's sample files are skipped", dir.display());
        None
    }
}

/// The folder of the workspace binaries (the test binary lives in `<profile>/deps`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().unwrap().parent().unwrap().to_owned()
}

pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(p.exists(), "{} missing: build the workspace binaries first (scripts/test does)", p.display());
    p
}

/// Relative difference |a - b| / |b|.
pub fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}
