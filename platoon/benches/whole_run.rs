//! Wall time of one whole 295-step run of the default scenario: in-process (physics with
//! each QP backend, and PERL), and over DDS (the nodes as separate processes, loopback
//! only, lockstep), as `platoon run` does it.
//!
//! `cargo bench -p platoon --bench whole_run` (builds and uses the release binaries).

use std::process::Command;
use std::time::Instant;

use platoon_plant::metrics::percentile;

use platoon::config::RunConfig;
use platoon::controllers::Controller;
use platoon::nodes::MPC_NODE;
use platoon::pipeline::run;

/// The median of `v`, as the other tables take it.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    percentile(&v, 0.5)
}

/// Wall times [s] of `runs` in-process runs of `controller` with the MPC's `backend`.
fn in_process(controller: &str, backend: &str, runs: usize) -> Vec<f64> {
    let mut config = RunConfig::default();
    config.set(MPC_NODE, "solver.backend", &format!("{backend:?}"));
    let params = config.prepare(Controller::by_name(controller).unwrap()).unwrap();
    (0..runs)
        .map(|_| {
            let (sim, mpc) = (params.sim().unwrap(), params.mpc().unwrap());
            let learner = Controller::by_name(controller).unwrap().learns().then(|| params.learner().unwrap());
            let t = Instant::now();
            let record = run(sim, mpc, learner).unwrap();
            assert_eq!(record.states.len(), 295);
            t.elapsed().as_secs_f64()
        })
        .collect()
}

fn main() {
    let rows = [
        ("in-process physics, clarabel (20 runs)", in_process("physics", "clarabel", 20)),
        ("in-process physics, active_set (20 runs)", in_process("physics", "active_set", 20)),
        ("in-process PERL, clarabel (20 runs)", in_process("perl", "clarabel", 20)),
        ("in-process PERL, active_set (20 runs)", in_process("perl", "active_set", 20)),
    ];
    // `cargo bench` builds into target/release; the platoon binary sits beside this one's folder.
    let exe = std::env::current_exe().unwrap();
    let platoon = exe.parent().unwrap().parent().unwrap().join("platoon");
    assert!(platoon.exists(), "build the binaries first: cargo build --release --workspace --bins");
    let (dds, loop_only) = dds_runs(&platoon, 90, &[]);
    let (secured, secured_loop) = dds_runs(&platoon, 95, &["--secure"]);
    println!("| run (295 steps, I = 4, N = 5) | median wall time | min | max |");
    println!("|---|---|---|---|");
    let row = |name: &str, v: Vec<f64>| {
        let (lo, hi) = (v.iter().cloned().fold(f64::MAX, f64::min), v.iter().cloned().fold(0.0, f64::max));
        println!("| {name} | {:.4} s | {lo:.4} s | {hi:.4} s |", median(v));
    };
    for (name, v) in rows {
        row(name, v);
    }
    row("DDS lockstep, 3 processes, start to exit (5 runs)", dds);
    row("DDS lockstep, the 295-step loop alone (5 runs)", loop_only);
    row("DDS lockstep secured (--secure: a keystore of its own), start to exit (5 runs)", secured);
    row("DDS lockstep secured, the 295-step loop alone (5 runs)", secured_loop);
}

/// Five DDS runs in domains `domain..domain + 5` with `extra` arguments: the wall time of
/// each from start to exit, and of its loop alone (the simulator's) [s].
fn dds_runs(platoon: &std::path::Path, domain: u16, extra: &[&str]) -> (Vec<f64>, Vec<f64>) {
    (0..5)
        .map(|k| {
            let t = Instant::now();
            let out = Command::new(platoon)
                .args(["run", "--json", "--no-record"])
                .args(extra)
                .env("ROS_DOMAIN_ID", (domain + k).to_string())
                .env_remove("PLATOON_DDS_INTERFACES")
                .output()
                .unwrap();
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            let elapsed = t.elapsed().as_secs_f64();
            let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            (elapsed, json["sim_diagnostics"]["wall_time_s"].as_str().unwrap().parse::<f64>().unwrap())
        })
        .unzip()
}
