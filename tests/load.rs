//! Load over DDS, bounded: a 100-vehicle platoon for 20000 lockstep steps, and 10 platoons
//! at once in parallel domains. Nothing is lost, memory stays flat, and each run gives the
//! metrics it gives alone. Step times and memory are reported (BENCHMARKS.md has them
//! from `cargo bench -p platoon --bench load`).

mod common;

use serde_json::Value;

/// The load tests run one at a time. What RustDDS holds grows with the message rate (see
/// the memory check below), so a run sharing the two cores with ten other platoons for its
/// first half only runs faster in its second half and seems to grow.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn json(out: &std::process::Output) -> Value {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("bad JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

#[test]
fn a_100_vehicle_platoon_runs_20000_lockstep_steps_over_dds_without_loss_in_flat_memory() {
    let _alone = one_at_a_time();
    let args =
        ["run", "--no-record", "--json", "--controller", "perl", "--set", "sim_node.scenario.idm.vehicles=101", "--set", "sim_node.scenario.idm.rows=20006"];
    let run = json(&common::isolated(87, &common::bin("platoon"), &args));
    assert_eq!(run["steps"], 20000);
    let d = &run["sim_diagnostics"];
    // Every reliable message arrived once, in time: no resend, no missing command or residual.
    for (key, want) in [
        ("commands_received", "20000"),
        ("residuals_received", "20000"),
        ("state_resends", "0"),
        ("commands_missing", "0"),
        ("residuals_missing", "0"),
        ("commands_rejected", "0"),
        ("residuals_rejected", "0"),
    ] {
        assert_eq!(d[key], want, "{key}: {d}");
    }
    eprintln!("step time: median {} ms, p99 {} ms, max {} ms", d["step_time_p50_ms"], d["step_time_p99_ms"], d["step_time_max_ms"]);
    // Memory: whatever the start-up and warm-up take (buffers for 21 KB messages), the
    // second half adds little; keeping each step's messages would add over 300 MB. RustDDS
    // frees a writer's sent samples on a 6 s timer, so it holds the last 6 s of messages:
    // each half of the run is longer than that here (steps take 0.6-0.7 ms), and nothing
    // else runs beside it to change the message rate between the halves.
    let memory = run["memory"].as_array().unwrap();
    assert_eq!(memory.len(), 3, "{memory:?}");
    for m in memory {
        let (middle, end) = (m["middle_rss_kib"].as_u64().unwrap(), m["end_rss_kib"].as_u64().unwrap());
        eprintln!("{m}");
        assert!(end <= middle + middle * 15 / 100 + 4096, "{} grew from {middle} to {end} KiB in the second half", m["node"]);
    }
}

#[test]
fn ten_platoons_in_parallel_domains_each_give_the_metrics_of_their_run_alone() {
    let _alone = one_at_a_time();
    let dir = std::env::temp_dir().join(format!("platoon_load_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // One network namespace, ten domains, ten launchers (40 processes) at once.
    let script = format!(
        r#"cd {}
PIDS=""
for k in 0 1 2 3 4 5 6 7 8 9; do
    ROS_DOMAIN_ID=$((100 + k)) "$BIN/platoon" run --no-record --json --controller perl --seed $((k + 1)) > run_$k.json 2> run_$k.log &
    PIDS="$PIDS $!"
done
FAILED=0
for p in $PIDS; do wait $p || FAILED=1; done
exit $FAILED
"#,
        common::quote(dir.to_str().unwrap())
    );
    let out = common::isolated_script(88, &script);
    let logs: String = (0..10).map(|k| std::fs::read_to_string(dir.join(format!("run_{k}.log"))).unwrap_or_default()).collect();
    assert!(out.status.success(), "{}\n{logs}", String::from_utf8_lossy(&out.stderr));
    for k in 0..10 {
        let dds: Value = serde_json::from_str(&std::fs::read_to_string(dir.join(format!("run_{k}.json"))).unwrap()).unwrap();
        let seed = (k + 1).to_string();
        let alone = json(
            &std::process::Command::new(common::bin("platoon"))
                .args(["run", "--no-record", "--json", "--in-process", "--controller", "perl", "--seed", &seed])
                .output()
                .unwrap(),
        );
        for key in ["steps", "cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v", "per_vehicle"] {
            assert_eq!(dds[key], alone[key], "platoon {k}: {key}");
        }
        assert_eq!(dds["sim_diagnostics"]["state_resends"], "0", "platoon {k}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
