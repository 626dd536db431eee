//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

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

/// A shell script inside a fresh network namespace when possible, in ROS domain `domain`;
/// `$BIN` is the folder of the workspace binaries.
pub fn isolated_script(domain: u16, script: &str) -> Output {
    let as_root = Command::new("id").arg("-u").output().map(|o| o.stdout == b"0\n").unwrap_or(false);
    let mut cmd = if as_root && Command::new("unshare").arg("--version").output().is_ok() {
        let mut c = Command::new("unshare");
        c.args(["-n", "sh", "-c", &format!("ip link set lo up || exit 1\n{script}")]);
        c
    } else {
        let mut c = Command::new("sh");
        c.args(["-c", script]);
        c
    };
    cmd.env("ROS_DOMAIN_ID", domain.to_string())
        .env("BIN", bin_dir())
        .env_remove(node_runtime::node::DDS_INTERFACES_ENV);
    cmd.output().expect("run")
}

pub fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// `program args...` inside a fresh network namespace when possible.
pub fn isolated(domain: u16, program: &std::path::Path, args: &[&str]) -> Output {
    let mut script = format!("exec {}", quote(program.to_str().unwrap()));
    for a in args {
        script.push(' ');
        script.push_str(&quote(a));
    }
    isolated_script(domain, &script)
}

