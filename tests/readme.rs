//! Every shell block of README.md runs as written and succeeds: each in a folder of its own
//! (with the repository's `scripts`, `params` and `target` linked in, so that its relative
//! paths hold) inside a network namespace of its own, under `bash -euo pipefail`.
//! - `./scripts/test` is left out: it is the command that runs this test.
//! - A block that exports `PLATOON_DATA` gets the paper's trajectories from
//!   `../shared/data/perl_reference` instead of the example path, and is skipped without them.
//! - The Slurm script runs once per task of its array, with `SLURM_ARRAY_TASK_ID` and
//!   `SLURM_CPUS_PER_TASK` set as Slurm sets them, then `platoon tune merge` joins the parts.
//! - The example across two machines is run by `tests/hosts.rs`, on two namespaces.

mod common;

use std::path::Path;

/// A fresh folder for a block, with the repository's files it refers to linked in.
fn workspace(name: &str) -> std::path::PathBuf {
    let dir = common::scratch(name);
    for entry in ["scripts", "params", "target"] {
        std::os::unix::fs::symlink(common::repo().join(entry), dir.join(entry)).unwrap();
    }
    dir
}

/// Runs `script` in `dir` inside a network namespace of its own, in ROS domain `domain`.
fn run(dir: &Path, domain: u16, script: &str) -> std::process::Output {
    std::fs::write(dir.join("block.sh"), script).unwrap();
    let path = format!("{}:{}", common::bin_dir().display(), std::env::var("PATH").unwrap_or_default());
    common::isolated_script(
        domain,
        &format!("cd {} && PATH={} timeout 600 bash -euo pipefail block.sh", common::quote(dir.to_str().unwrap()), common::quote(&path)),
    )
}

#[test]
fn every_shell_block_of_the_readme_runs() {
    let blocks: Vec<_> = common::readme_blocks().into_iter().filter(|b| b.language == "sh" || b.language == "bash").collect();
    assert!(blocks.len() >= 10, "README.md has {} shell blocks", blocks.len());
    let data = common::reference_data_for_part("the blocks that export PLATOON_DATA");
    for (i, block) in blocks.iter().enumerate() {
        let line = block.line;
        if block.text.contains("# machine A") {
            continue;
        }
        let mut text: String = block.text.lines().filter(|l| !l.trim_start().starts_with("./scripts/test")).map(|l| format!("{l}\n")).collect();
        if text.trim().is_empty() {
            continue;
        }
        if text.contains("export PLATOON_DATA=") {
            let Some(data) = &data else { continue };
            text = text
                .lines()
                .map(|l| {
                    if l.starts_with("export PLATOON_DATA=") {
                        format!("export PLATOON_DATA={}\n", common::quote(data.to_str().unwrap()))
                    } else {
                        format!("{l}\n")
                    }
                })
                .collect();
        }
        let dir = workspace(&format!("readme_{line}"));
        let domain = 110 + i as u16;
        let out = if text.contains("#SBATCH") { slurm(&dir, domain, &text) } else { run(&dir, domain, &text) };
        assert!(
            out.status.success(),
            "README.md line {line}: exit {:?}\n{text}\n--- stdout\n{}\n--- stderr\n{}",
            out.status.code(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}

/// The Slurm script once per task of its `--array=1-N`, with `--cpus-per-task`, then the
/// merge of its parts, which must give the search's results.
fn slurm(dir: &Path, domain: u16, script: &str) -> std::process::Output {
    let option = |name: &str| script.lines().find_map(|l| l.strip_prefix(&format!("#SBATCH --{name}="))).unwrap_or_else(|| panic!("#SBATCH --{name}"));
    let tasks: u32 = option("array").split_once('-').expect("--array=1-N").1.parse().unwrap();
    let cpus = option("cpus-per-task");
    let out_dir = script.split("--out ").nth(1).and_then(|r| r.split_whitespace().next()).expect("the script names --out");
    let mut all = String::new();
    for task in 1..=tasks {
        all += &format!("SLURM_ARRAY_TASK_ID={task} SLURM_CPUS_PER_TASK={cpus} bash -euo pipefail tune.sbatch\n");
    }
    all += &format!("target/release/platoon tune merge {out_dir}\ntest -s {out_dir}/best.param.yaml\n");
    std::fs::write(dir.join("tune.sbatch"), script).unwrap();
    run(dir, domain, &all)
}

/// `docs/figures` holds what `scripts/figures` draws from fresh runs, byte for byte.
#[test]
fn the_figures_in_docs_are_a_fresh_runs() {
    let out = std::process::Command::new(common::repo().join("scripts/figures")).arg("--check").output().unwrap();
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
}
