//! Wall time of one whole 295-step run of the default scenario: in-process, and over DDS
//! (the nodes as separate processes, loopback only, lockstep), as `platoon run` does it.
//!
//! `cargo bench -p platoon --bench whole_run` (builds and uses the release binaries).

use std::process::Command;
use std::time::Instant;

use platoon_plant::metrics::percentile;

use platoon::config::RunConfig;
use platoon::pipeline::run;

/// The median of `v`, as the other tables take it.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    percentile(&v, 0.5)
}

fn main() {
    let params = RunConfig::default().resolve().unwrap();
    let inproc: Vec<f64> = (0..20)
        .map(|_| {
            let (sim, mpc) = (params.sim().unwrap(), params.mpc().unwrap());
            let t = Instant::now();
            let record = run(sim, mpc, None).unwrap();
            assert_eq!(record.states.len(), 295);
            t.elapsed().as_secs_f64()
        })
        .collect();
    // `cargo bench` builds into target/release; the platoon binary sits beside this one's folder.
    let exe = std::env::current_exe().unwrap();
    let platoon = exe.parent().unwrap().parent().unwrap().join("platoon");
    assert!(platoon.exists(), "build the binaries first: cargo build --release --workspace --bins");
    let mut loop_only = Vec::new();
    let dds: Vec<f64> = (0..5)
        .map(|k| {
            let t = Instant::now();
            let out = Command::new(&platoon)
                .args(["run", "--json"])
                .env("ROS_DOMAIN_ID", (90 + k).to_string())
                .env_remove("PLATOON_DDS_INTERFACES")
                .output()
                .unwrap();
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            let elapsed = t.elapsed().as_secs_f64();
            let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            loop_only.push(json["sim_diagnostics"]["wall_time_s"].as_str().unwrap().parse().unwrap());
            elapsed
        })
        .collect();
    println!("| run (295 steps, I = 4, N = 5) | median wall time | min | max |");
    println!("|---|---|---|---|");
    let row = |name: &str, v: Vec<f64>| {
        let (lo, hi) = (v.iter().cloned().fold(f64::MAX, f64::min), v.iter().cloned().fold(0.0, f64::max));
        println!("| {name} | {:.4} s | {lo:.4} s | {hi:.4} s |", median(v));
    };
    row("in-process (20 runs)", inproc);
    row("DDS lockstep, 3 processes, start to exit (5 runs)", dds);
    row("DDS lockstep, the 295-step loop alone (5 runs)", loop_only);
}
