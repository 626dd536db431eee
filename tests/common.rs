//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// The repository root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_owned()
}

/// Says that the calling test cannot run here, and why, where `cargo test` shows it: the
/// harness hides what a passing test prints with `eprintln!`, not what it writes to stderr.
pub fn skip(reason: &str) {
    use std::io::Write;
    let test = std::thread::current().name().unwrap_or("a test").to_owned();
    let _ = writeln!(std::io::stderr(), "skipped: {test}: {reason}");
}

/// Where the paper's sample trajectories are: `../shared/data/perl_reference` beside the
/// repository.
fn reference_dir() -> PathBuf {
    repo().parent().unwrap_or(std::path::Path::new("/")).join("shared/data/perl_reference")
}

/// The paper's sample trajectories when they exist; the calling test is skipped without.
pub fn reference_data() -> Option<PathBuf> {
    reference_data_for_part("the whole test")
}

/// The paper's sample trajectories when they exist, for a test that runs without them too;
/// without them it says that `part` is skipped.
pub fn reference_data_for_part(part: &str) -> Option<PathBuf> {
    let dir = reference_dir();
    if dir.is_dir() {
        Some(dir)
    } else {
        skip(&format!("{part}: {} (the paper's sample trajectories) is absent", dir.display()));
        None
    }
}

/// Metrics `[test][controller][seed]`.
pub type PaperResults = Vec<Vec<Vec<platoon_plant::metrics::ErrorMetrics>>>;

/// The paper's four tests (reference-code physics, the shared trajectories) and every
/// controller's metrics on them over seeds 1-5; `None` (and the test skipped) without the
/// trajectories.
pub fn paper_table() -> Option<(Vec<platoon::paper_table::Test>, PaperResults)> {
    let data = reference_data()?;
    let base = platoon::config::RunConfig { param_files: vec![repo().join("params/reference_code.yaml")], ..Default::default() };
    let (idm, openacc) = (data.join("IDM_trajectory_1.csv"), data.join("OpenACC_trajectory_1.csv"));
    let tests = platoon::paper_table::paper_tests(&repo().join("params/paper"), Some(&idm), Some(&openacc));
    let results = platoon::paper_table::run_all(&base, &tests, &[1, 2, 3, 4, 5], 2, |_| ()).unwrap();
    Some((tests, results))
}

/// The Python with NumPy, the MCAP readers and rclpy that `scripts/test` installs into
/// `.venv`, or `PLATOON_PYTHON`.
pub fn python() -> String {
    std::env::var("PLATOON_PYTHON").unwrap_or_else(|_| repo().join(".venv/bin/python").display().to_string())
}

/// A fresh, empty scratch folder for one test, under the system's temporary folder.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("platoon_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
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

/// Whether this process runs as root.
pub fn is_root() -> bool {
    Command::new("id").arg("-u").output().map(|o| o.stdout == b"0\n").unwrap_or(false)
}

/// Whether this process may make network namespaces: root, with `unshare`.
pub fn can_unshare() -> bool {
    is_root() && Command::new("unshare").arg("--version").output().is_ok()
}

/// A shell script inside a fresh network namespace when possible, in ROS domain `domain`;
/// `$BIN` is the folder of the workspace binaries.
pub fn isolated_script(domain: u16, script: &str) -> Output {
    let mut cmd = if can_unshare() {
        let mut c = Command::new("unshare");
        c.args(["-n", "sh", "-c", &format!("ip link set lo up || exit 1\n{script}")]);
        c
    } else {
        let mut c = Command::new("sh");
        c.args(["-c", script]);
        c
    };
    cmd.env("ROS_DOMAIN_ID", domain.to_string()).env("BIN", bin_dir()).env_remove(node_runtime::node::DDS_INTERFACES_ENV);
    cmd.output().expect("run")
}

/// A shell script inside a fresh network namespace whose veth pair carries multicast, as a
/// LAN does, for peers that discover by multicast (Fast DDS; our nodes with
/// `PLATOON_DDS_INTERFACES=all`); in ROS domain `domain`. `None` when no namespace can be
/// made (not root): multicast discovery never runs outside one.
pub fn isolated_lan_script(domain: u16, script: &str) -> Option<Output> {
    if !can_unshare() {
        skip("not root, so no network namespace with multicast");
        return None;
    }
    let setup = "ip link set lo up || exit 1\n\
                 ip link add v0 type veth peer name v1 || exit 1\n\
                 ip addr add 10.77.0.1/24 dev v0 && ip link set v0 up && ip link set v1 up || exit 1\n\
                 ip route add 224.0.0.0/4 dev v0 || exit 1\n";
    let out = Command::new("unshare")
        .args(["-n", "sh", "-c", &format!("{setup}{script}")])
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("BIN", bin_dir())
        .env(node_runtime::node::DDS_INTERFACES_ENV, "all")
        .env("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        .output()
        .expect("run");
    Some(out)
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

/// The rest of the line of `text` that starts with `key`, trimmed (empty without one).
pub fn field<'a>(text: &'a str, key: &str) -> &'a str {
    text.lines().find_map(|l| l.strip_prefix(key)).map(str::trim).unwrap_or_default()
}

/// Shell function for test scripts: `wait_for PATTERN FILE` returns once FILE holds a line
/// matching PATTERN, or after 30 s.
pub const WAIT_FOR: &str = r#"wait_for() { for i in $(seq 300); do grep -q "$1" "$2" 2>/dev/null && return; sleep 0.1; done; }"#;

/// Runs `body` as [`isolated_script`] does in domain `domain`, with `$DIR` a fresh scratch
/// folder `name` and [`WAIT_FOR`] defined; asserts that it succeeded and returns its
/// standard output and the folder.
pub fn scratch_script(name: &str, domain: u16, body: &str) -> (String, PathBuf) {
    let dir = scratch(name);
    let out = isolated_script(domain, &format!("DIR={}\n{WAIT_FOR}\n{body}", quote(dir.to_str().unwrap())));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    (stdout, dir)
}

/// The JSON of `dir/file`, or a panic that shows what the file holds.
pub fn json_file(dir: &std::path::Path, file: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join(file)).unwrap_or_default();
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{file}: {e}: {text}"))
}

/// A fenced code block of the README: the line its fence opens on, its language, its text.
pub struct ReadmeBlock {
    pub line: usize,
    pub language: String,
    pub text: String,
}

/// Every fenced code block of README.md, in order.
pub fn readme_blocks() -> Vec<ReadmeBlock> {
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let mut blocks = Vec::new();
    let mut open: Option<ReadmeBlock> = None;
    for (i, line) in readme.lines().enumerate() {
        match (line.strip_prefix("```"), open.take()) {
            (Some(_), Some(block)) => blocks.push(block),
            (Some(language), None) => open = Some(ReadmeBlock { line: i + 1, language: language.trim().to_owned(), text: String::new() }),
            (None, Some(mut block)) => {
                block.text += line;
                block.text.push('\n');
                open = Some(block);
            }
            (None, None) => {}
        }
    }
    blocks
}
