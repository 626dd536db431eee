//! Load over DDS (loopback only, one domain per run): a 100-vehicle PERL platoon for 3000
//! lockstep steps, open and secured (DDS Security), and 10 default platoons at once in
//! parallel domains. Prints step time percentiles (the simulator's, publish to applied
//! command) and each node's memory.
//!
//! `cargo bench -p platoon --bench load` (builds and uses the release binaries).

use std::process::{Command, Output};
use std::time::Instant;

use serde_json::Value;

fn platoon() -> std::path::PathBuf {
    // `cargo bench` builds into target/release; the platoon binary sits beside this one's folder.
    let exe = std::env::current_exe().unwrap();
    let p = exe.parent().unwrap().parent().unwrap().join("platoon");
    assert!(p.exists(), "build the binaries first: cargo build --release --workspace --bins");
    p
}

/// One recorded run; its bag goes to the temporary folder (one per domain, replaced), not
/// into the repository.
fn run(domain: u16, args: &[&str]) -> std::process::Child {
    let bag = std::env::temp_dir().join(format!("platoon_load_{domain}.mcap"));
    Command::new(platoon())
        .args(["run", "--json", "--controller", "perl", "--overwrite", "--record"])
        .arg(bag)
        .args(args)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env_remove("PLATOON_DDS_INTERFACES")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

fn json(out: Output) -> Value {
    assert!(out.status.success(), "a run failed");
    serde_json::from_slice(&out.stdout).unwrap()
}

fn row(name: &str, wall_s: f64, run: &Value) {
    let d = &run["sim_diagnostics"];
    let mib = |node: &str, key: &str| run["memory"].as_array().unwrap().iter().find(|m| m["node"] == node).map_or(0.0, |m| m[key].as_f64().unwrap() / 1024.0);
    println!(
        "| {name} | {} | {wall_s:.1} s | {} / {} / {} ms | {} | {:.0} / {:.0} / {:.0} | {:.0} / {:.0} / {:.0} |",
        run["steps"],
        d["step_time_p50_ms"].as_str().unwrap(),
        d["step_time_p99_ms"].as_str().unwrap(),
        d["step_time_max_ms"].as_str().unwrap(),
        d["state_resends"].as_str().unwrap(),
        mib("sim_node", "start_rss_kib"),
        mib("sim_node", "middle_rss_kib"),
        mib("sim_node", "end_rss_kib"),
        mib("platoon_mpc_node", "start_rss_kib"),
        mib("platoon_mpc_node", "middle_rss_kib"),
        mib("platoon_mpc_node", "end_rss_kib"),
    );
}

fn main() {
    println!("| run | steps | wall time | step time p50 / p99 / max | resends | sim_node RSS start / middle / end [MiB] | platoon_mpc_node RSS [MiB] |");
    println!("|---|---|---|---|---|---|---|");
    let t = Instant::now();
    let big = json(run(120, &["--set", "sim_node.scenario.idm.vehicles=101", "--set", "sim_node.scenario.idm.rows=3006"]).wait_with_output().unwrap());
    row("100 vehicles, PERL", t.elapsed().as_secs_f64(), &big);
    let t = Instant::now();
    let secured =
        json(run(121, &["--set", "sim_node.scenario.idm.vehicles=101", "--set", "sim_node.scenario.idm.rows=3006", "--secure"]).wait_with_output().unwrap());
    row("100 vehicles, PERL, secured (--secure)", t.elapsed().as_secs_f64(), &secured);
    let t = Instant::now();
    let children: Vec<_> = (0..10).map(|k| run(130 + k, &["--seed", &(k + 1).to_string()])).collect();
    let runs: Vec<Value> = children.into_iter().map(|c| json(c.wait_with_output().unwrap())).collect();
    let wall = t.elapsed().as_secs_f64();
    for (k, r) in runs.iter().enumerate() {
        row(&format!("platoon {} of 10 at once (4 followers, PERL)", k + 1), wall, r);
    }
}
