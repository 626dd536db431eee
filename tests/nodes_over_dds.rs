//! The nodes as separate processes over DDS. Every run happens inside a network namespace
//! this test creates (`unshare -n`, loopback up) when it runs as root; otherwise on the
//! default loopback-only participants. Each test uses its own ROS domain id.

mod common;

use std::io::Write;

use common::{isolated, isolated_script};

use serde_json::Value;

fn run_json(domain: u16, args: &[&str]) -> Value {
    let mut all = vec!["run", "--no-record", "--json"];
    all.extend_from_slice(args);
    let out = isolated(domain, &common::bin("platoon"), &all);
    assert!(out.status.success(), "platoon {all:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("bad JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

const METRIC_KEYS: [&str; 7] = ["cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v", "per_vehicle"];

fn assert_same_metrics(a: &Value, b: &Value) {
    for k in METRIC_KEYS {
        // serde_json prints f64 round-trip exact, so equal text is equal bits.
        assert_eq!(a[k].to_string(), b[k].to_string(), "metric {k}");
    }
    assert_eq!(a["steps"], b["steps"]);
}

#[test]
fn default_scenario_gives_bit_identical_metrics_in_process_and_over_dds() {
    let inproc = run_json(61, &["--in-process"]);
    let dds = run_json(61, &[]);
    assert_eq!(dds["mode"], "dds");
    assert_same_metrics(&inproc, &dds);
    assert_eq!(dds["steps"], 295);
    // The simulator counted every command and needed no resends or fallbacks.
    let d = &dds["sim_diagnostics"];
    assert_eq!(d["commands_received"], "295", "{d}");
    assert_eq!(d["commands_rejected"], "0");
    // /clock carries the simulation time of each step, k * 0.1 s.
    let clock: Vec<i64> = dds["clock_ns"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
    assert!(!clock.is_empty());
    assert!(clock.windows(2).all(|w| w[0] <= w[1]));
    assert!(clock.iter().all(|t| t % 100_000_000 == 0), "{clock:?}");
}

/// A built-in leader manoeuvre (Plexe's sinusoid) with time-headway references, learning
/// over DDS, and CACC, whose law carries a filter state from step to step: the same runs,
/// bit for bit, as in one process, string stability included.
#[test]
fn a_leader_manoeuvre_gives_bit_identical_metrics_in_process_and_over_dds() {
    for controller in ["perl", "cacc"] {
        let args = [
            "--controller",
            controller,
            "--set",
            "sim_node.scenario.manoeuvre.profile=sinusoid",
            "--set",
            "sim_node.scenario.manoeuvre.duration_s=30",
            "--set",
            "sim_node.scenario.manoeuvre.spacing.policy=time_headway",
        ];
        let inproc = run_json(151, &[&["--in-process"][..], &args].concat());
        let dds = run_json(151, &args);
        assert_same_metrics(&inproc, &dds);
        assert_eq!(dds["steps"], 295);
        assert_eq!(inproc["string_stability"].to_string(), dds["string_stability"].to_string());
        assert_eq!(dds["collisions"], 0, "{controller}: {dds}");
        assert_eq!(dds["string_stability"]["gains_l2"].as_array().map(Vec::len), Some(3));
    }
}

#[test]
fn states_and_commands_over_late_bursty_links_with_an_outage_give_the_same_run_in_process_and_over_dds() {
    // Commands: 0.15 s latency with up to 0.05 s of jitter (off the 0.1 s step: commands
    // arrive within steps), bursty loss of 10 % in bursts of 5 commands on average; states:
    // 0.1 s and bursty loss too (the controllers take them from platoon/state_received);
    // follower 2 cut off from 10 s to 12 s.
    let sets = [
        "sim_node.sim.channel.state.latency_s=0.1",
        "sim_node.sim.channel.state.burst.good_to_bad=0.0222",
        "sim_node.sim.channel.state.burst.bad_to_good=0.2",
        "sim_node.sim.channel.command.latency_s=0.15",
        "sim_node.sim.channel.command.jitter_s=0.05",
        "sim_node.sim.channel.command.burst.good_to_bad=0.0222",
        "sim_node.sim.channel.command.burst.bad_to_good=0.2",
        "sim_node.sim.channel.outages.vehicle=[2]",
        "sim_node.sim.channel.outages.start_s=[10.0]",
        "sim_node.sim.channel.outages.end_s=[12.0]",
    ];
    let mut args = vec!["--controller", "offset_free"];
    args.extend(sets.iter().flat_map(|s| ["--set", s]));
    let inproc = run_json(152, &[&["--in-process"][..], &args].concat());
    let dir = common::scratch("nodes_over_dds_links");
    let bag_path = dir.join("links.mcap");
    let out = isolated(152, &common::bin("platoon"), &[&["run", "--json", "--record", bag_path.to_str().unwrap()][..], &args].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let dds: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_same_metrics(&inproc, &dds);
    for key in ["commands_sent", "commands_lost", "states_sent", "states_lost", "collisions"] {
        assert_eq!(inproc[key], dds[key], "{key}");
    }
    // 293 steps of 4 followers (the plans start two steps on, ceil(0.15 / 0.1), which takes
    // two more reference entries); the outage alone loses 20 commands (and states), the
    // bursts about 10 %. A state goes out at every step but the first, which the controller
    // has.
    assert_eq!(dds["steps"], 293);
    let (sent, lost) = (dds["commands_sent"].as_u64().unwrap(), dds["commands_lost"].as_u64().unwrap());
    assert_eq!(sent, 4 * 293);
    assert!((20 + 60..20 + 180).contains(&lost), "{lost} of {sent}");
    let (sent, lost) = (dds["states_sent"].as_u64().unwrap(), dds["states_lost"].as_u64().unwrap());
    assert_eq!(sent, 4 * 292);
    assert!((20 + 60..20 + 180).contains(&lost), "{lost} of {sent}");
    // The MPC says on /diagnostics, about once a second, how old each follower's state is:
    // 0.1 s, more in a burst, and follower 2's, from before its outage, near 2 s at its end.
    let bag = platoon_bag::Bag::open(&bag_path).unwrap();
    let ages: Vec<(u64, f64)> = bag
        .decode::<platoon_msgs::DiagnosticArray>("/diagnostics")
        .unwrap()
        .into_iter()
        .flat_map(|d| d.status)
        .filter(|s| s.name.ends_with("platoon_mpc_node") && s.message.contains("states up to"))
        .flat_map(|s| s.values.into_iter().map(|kv| (kv.key.trim_start_matches("state_age_s.vehicle_").parse().unwrap(), kv.value.parse().unwrap())))
        .collect();
    assert!(ages.iter().any(|&(_, age)| age == 0.1), "{ages:?}");
    assert!(ages.iter().any(|&(vehicle, age)| vehicle == 2 && (1.5..=2.2).contains(&age)), "{ages:?}");
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(dds["collisions"], 0, "{dds}");
    // The links cost tracking: the ideal run tracks better.
    let ideal = run_json(152, &["--in-process", "--controller", "offset_free"]);
    assert!(ideal["cae_p"].as_f64().unwrap() < inproc["cae_p"].as_f64().unwrap(), "{ideal} {inproc}");
}

#[test]
fn reference_code_run_over_dds_reproduces_table_2_and_the_in_process_run() {
    // The paper's IDM_trajectory_1.csv, or without it the built-in generator that reproduces
    // it to its two decimals.
    let params = common::repo().join("params/reference_code.yaml");
    let csv =
        common::reference_data_for_part("IDM_trajectory_1.csv (the run uses the generator)").map(|d| d.join("IDM_trajectory_1.csv").display().to_string());
    let reference = match &csv {
        Some(csv) => ["--reference", csv.as_str()],
        None => ["--set", "sim_node.scenario.idm.rows=300"],
    };
    let mut args = vec!["--params", params.to_str().unwrap(), "--error-model", "quadratic", "--seed", "1"];
    args.extend(reference);
    let dds = run_json(62, &args);
    let mut with_flag = args.to_vec();
    with_flag.push("--in-process");
    assert_same_metrics(&run_json(62, &with_flag), &dds);
    assert!(common::rel(dds["cae_p"].as_f64().unwrap(), 5503.2) < 0.002, "{}", dds["cae_p"]);
}

#[test]
fn nodes_run_in_a_namespace() {
    let dds = run_json(63, &["--namespace", "/platoon_a", "--set", "sim_node.sim.steps=40"]);
    assert_eq!(dds["steps"], 40);
}

#[test]
fn real_time_mode_completes_and_counts_commands() {
    let dds = run_json(64, &["--set", "sim_node.timing.mode=real_time", "--set", "sim_node.sim.steps=20"]);
    assert_eq!(dds["steps"], 20);
    let d = &dds["sim_diagnostics"];
    let received: u64 = d["commands_received"].as_str().unwrap().parse().unwrap();
    let missing: u64 = d["commands_missing"].as_str().unwrap().parse().unwrap();
    assert!(received >= 20 - missing, "{d}");
    assert!(dds["wall_time_s"].as_f64().unwrap() >= 1.9, "20 steps of 0.1 s take 2 s");
}

fn write_temp(name: &str, text: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("platoon-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::File::create(&path).unwrap().write_all(text.as_bytes()).unwrap();
    path
}

/// A node refuses a bad parameter before it starts any DDS traffic, with a message that
/// names the file, the key, the value and the allowed range, and a non-zero exit.
fn refused(node: &str, yaml: &str, expect: &[&str]) -> String {
    let file = write_temp(&format!("{node}-{}.yaml", expect[0].len()), yaml);
    let out = isolated(65, &common::bin(node), &["--ros-args", "--params-file", file.to_str().unwrap()]);
    assert!(!out.status.success(), "{node} accepted {yaml}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(file.to_str().unwrap()), "no file name in: {err}");
    for e in expect {
        assert!(err.contains(e), "`{e}` missing from: {err}");
    }
    err.replace(file.to_str().unwrap(), "FILE")
}

#[test]
fn bad_parameter_files_are_refused_with_file_key_value_and_range() {
    let err = refused("sim_node", "sim_node:\n  ros__parameters:\n    sim:\n      tau_s: [-1.0]\n", &["tau_s", "-1.0", "(0, 100] s"]);
    assert!(err.contains("FILE:4: parameter sim.tau_s = -1.0"), "the line of the key: {err}");
    // Named for the node (a `/**` section gives each node what it declares, as in ROS 2).
    refused("sim_node", "sim_node:\n  ros__parameters:\n    sim:\n      sead: 3\n", &["unknown parameter `sim.sead`", "did you mean `sim.seed`"]);
    refused(
        "sim_node",
        "sim_node:\n  ros__parameters:\n    sim:\n      error_model:\n        kind: cubic\n",
        &["sim.error_model.kind", "cubic", "none", "quadratic"],
    );
    refused("platoon_mpc_node", "platoon_mpc_node:\n  ros__parameters:\n    horizon: 500\n", &["horizon = 500", "[2, 200]"]);
    refused("platoon_mpc_node", "platoon_mpc_node:\n  ros__parameters:\n    weights: {speed: fast}\n", &["weights.speed", "expected a number"]);
    refused("platoon_mpc_node", "platoon_mpc_node:\n  ros__parameters:\n    horizon: [5,\n", &["YAML syntax error", "line"]);
}

#[test]
fn the_launcher_refuses_bad_input_before_starting_anything() {
    let out = isolated(66, &common::bin("platoon"), &["run", "--no-record", "--set", "platoon_mpc_node.horizon=1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("command line") && err.contains("horizon = 1") && err.contains("[2, 200]"), "{err}");
    let out = isolated(66, &common::bin("platoon"), &["run", "--no-record", "--reference", "/nonexistent.csv"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent.csv: cannot read"));
    let out = isolated(66, &common::bin("platoon"), &["run", "--no-record", "--set", "nonode.x=1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown node `nonode`"));
    // A preview too short for the horizon is caught before the run; unset, it follows it.
    let out = isolated(66, &common::bin("platoon"), &["run", "--no-record", "--set", "platoon_mpc_node.horizon=10", "--set", "sim_node.sim.preview_steps=8"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs 11 reference entries"), "{}", String::from_utf8_lossy(&out.stderr));
    let run = run_json(66, &["--in-process", "--set", "platoon_mpc_node.horizon=10", "--set", "sim_node.sim.steps=20"]);
    assert_eq!(run["steps"], 20);
}

#[test]
fn parameters_are_declared_and_readable_through_the_parameter_services() {
    // The nodes wait (the simulator for subscribers that never come) while they are asked.
    let script = "$BIN/sim_node --ros-args -p timing.wait_for_subscribers:=5 -p timing.startup_timeout_s:=20 -p sim.seed:=42 >/dev/null 2>&1 & s=$!; \
        $BIN/platoon_mpc_node --ros-args -p horizon:=7 -p weights.speed:=2.5 >/dev/null 2>&1 & m=$!; \
        $BIN/platoon param list /sim_node --timeout 15 && $BIN/platoon param list /platoon_mpc_node --timeout 15; \
        status=$?; kill $s $m; wait; exit $status";
    let out = isolated_script(67, script);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    for line in
        ["sim.seed: 42", "sim.tau_s: [0.15]", "timing.mode: \"lockstep\"", "horizon: 7", "weights.speed: 2.5", "control_change_cost: \"sum_of_squares\""]
    {
        assert!(text.lines().any(|l| l == line), "`{line}` missing from:\n{text}");
    }
}

fn rosout(run: &Value) -> Vec<(i64, String, String)> {
    run["rosout"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["stamp_ns"].as_i64().unwrap(), r["name"].as_str().unwrap().to_owned(), r["msg"].as_str().unwrap().to_owned()))
        .collect()
}

#[test]
fn use_sim_time_stamps_rosout_with_clock_time_and_wall_time_otherwise() {
    let params = common::repo().join("params/default.yaml");
    let sim_time = run_json(68, &["--params", params.to_str().unwrap(), "--set", "sim_node.sim.steps=30"]);
    let logs = rosout(&sim_time);
    assert!(logs.iter().any(|(_, n, _)| n == "platoon_mpc_node"), "{logs:?}");
    let done = logs.iter().find(|(_, n, m)| n == "sim_node" && m.starts_with("run complete")).expect("completion logged");
    assert_eq!(done.0, 2_900_000_000, "stamped with the last step's simulation time");
    assert!(logs.iter().all(|(t, _, _)| *t <= 2_900_000_000), "{logs:?}");

    let wall = run_json(68, &["--set", "sim_node.sim.steps=30"]);
    let since_epoch = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as i64;
    let logs = rosout(&wall);
    assert!(!logs.is_empty());
    assert!(logs.iter().all(|(t, _, _)| (since_epoch - t).abs() < 600_000_000_000), "{logs:?}");
}

#[test]
fn an_infeasible_mpc_solves_relaxed_or_falls_back_and_reports_it() {
    // d_max = 10 m below the 20 m reference gaps: no command satisfies the hard constraints.
    let infeasible = ["--set", "platoon_mpc_node.gap_max_m=10.0", "--set", "platoon_mpc_node.gap_min_m=2.0", "--set", "sim_node.sim.steps=20"];
    let run = run_json(69, &infeasible);
    assert_eq!((run["steps"].as_u64(), run["relaxed"].as_u64(), run["fallbacks"].as_u64()), (Some(20), Some(20), Some(0)), "{run}");
    assert_eq!(run["sim_diagnostics"]["fallback_commands"], "0");
    // Without the relaxed problem: the fallback, counted by the MPC and by the simulator.
    let mut args = infeasible.to_vec();
    args.extend(["--set", "platoon_mpc_node.relaxation.enabled=false"]);
    let run = run_json(69, &args);
    assert_eq!((run["relaxed"].as_u64(), run["fallbacks"].as_u64()), (Some(0), Some(20)), "{run}");
    assert_eq!(run["sim_diagnostics"]["fallback_commands"], "20");
    assert!(run["cae_p"].as_f64().unwrap().is_finite());
}

#[test]
fn every_learning_controller_gives_bit_identical_metrics_in_process_and_over_dds() {
    for controller in ["perl", "nn", "offset_free", "oracle"] {
        let args = ["--controller", controller, "--error-model", "affine", "--set", "sim_node.sim.steps=120"];
        let dds = run_json(70, &args);
        let mut with_flag = args.to_vec();
        with_flag.push("--in-process");
        assert_same_metrics(&run_json(70, &with_flag), &dds);
        let d = &dds["sim_diagnostics"];
        // A resent state (after a message lost to discovery timing) brings a repeated
        // residual, so at least one per step.
        let received: u64 = d["residuals_received"].as_str().unwrap().parse().unwrap();
        assert!(received >= 120, "{controller}: {d}");
        assert_eq!(d["residuals_missing"], "0");
        // Networks: retrains every Cth steps (PERL 5, NN 20) up to step 115, each taking
        // effect one step later and reported; the recursive estimators learn every sample
        // and never retrain.
        let retrains = match controller {
            "perl" => 23,
            "nn" => 5,
            _ => 0,
        };
        assert_eq!(dds["retrains"].as_array().unwrap().len(), retrains, "{controller}: {}", dds["retrains"]);
    }
}
