//! Section 5's experiments on emulated Zumo robots, in virtual time (`platoon run --plant
//! robots --in-process`) with the repository's parameter files: a single robot and the
//! 3-robot platoon, 10 laps each, with the disturbances of stage 2. The floor of Table 4:
//! PERL has lower speed and position MSE than physics and NN for every robot; and the
//! offset-free correction lower than PERL's (over DDS and TCP in real time:
//! `tests/robots_real_time.rs`).

mod common;

use std::process::Command;

use serde_json::Value;

/// Speed and position MSE per robot of one 10-lap run, and its JSON report.
fn run(params: &[&str], emulator: &str, controller: &str) -> (Vec<(f64, f64)>, Value) {
    run_with(params, emulator, controller, &[])
}

fn run_with(params: &[&str], emulator: &str, controller: &str, extra: &[&str]) -> (Vec<(f64, f64)>, Value) {
    let repo = common::repo();
    let mut args: Vec<String> = ["run", "--plant", "robots", "--in-process", "--json", "--controller", controller].map(String::from).into();
    args.extend(extra.iter().map(|a| a.to_string()));
    if !extra.contains(&"--record") {
        args.push("--no-record".into());
    }
    for p in params {
        args.extend(["--params".into(), repo.join(p).display().to_string()]);
    }
    args.extend(["--emulator".into(), repo.join(emulator).display().to_string()]);
    let out = Command::new(common::bin("platoon")).args(&args).output().unwrap();
    assert!(out.status.success(), "{controller} on {emulator}: {}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let mse = v["per_vehicle"].as_array().unwrap().iter().map(|r| (r["mse_v"].as_f64().unwrap(), r["mse_p"].as_f64().unwrap())).collect();
    (mse, v)
}

fn check_floor(params: &[&str], emulator: &str, robots: usize) {
    let (physics, physics_run) = run(params, emulator, "physics");
    let (nn, _) = run(params, emulator, "nn");
    let (perl, perl_run) = run(params, emulator, "perl");
    let (offset_free, _) = run(params, emulator, "offset_free");
    // 10 laps of the 7.07 m ring at 0.3 m/s after the ramp: about 237 s of 80 ms steps.
    assert_eq!(perl_run["steps"], 2955, "{perl_run}");
    assert_eq!(perl.len(), robots);
    assert_eq!(perl_run["fallbacks"], 0, "every MPC solve of the PERL run succeeds");
    assert!(perl_run["retrains"].as_array().unwrap().len() > 500, "Cth = 5: a retrain every 0.4 s");
    for i in 0..robots {
        let table = format!("robot {}: physics {:?}, nn {:?}, perl {:?}", i + 1, physics[i], nn[i], perl[i]);
        assert!(perl[i].0 < physics[i].0 && perl[i].0 < nn[i].0, "speed MSE, {table}");
        assert!(perl[i].1 < physics[i].1 && perl[i].1 < nn[i].1, "position MSE, {table}");
        assert!(offset_free[i].0 < perl[i].0 && offset_free[i].1 < perl[i].1, "offset_free {:?}, {table}", offset_free[i]);
    }
    // The disturbances cost the fixed physical model its position: the rough arc and the
    // payload slow it, and it lags its reference by tens of centimetres.
    let max_lag = physics_run["max_e_p"].as_f64().unwrap();
    assert!(max_lag > 0.15, "{physics_run}");
    // Deterministic: the same files give the same run, bit for bit; recorded, it evaluates
    // to the same metrics.
    let bag = std::env::temp_dir().join(format!("platoon-robot-experiment-{}-{robots}.mcap", std::process::id()));
    let (again, _) = run_with(params, emulator, "perl", &["--record", bag.to_str().unwrap()]);
    assert_eq!(again, perl);
    let out = Command::new(common::bin("platoon")).args(["bag", "eval", bag.to_str().unwrap(), "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let eval: Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in ["mse_v", "mse_p", "cae_p", "cae_v", "steps"] {
        assert_eq!(eval[0][key], perl_run[key], "{key}");
    }
    assert_eq!(eval[0]["per_vehicle"], perl_run["per_vehicle"]);
    std::fs::remove_file(&bag).ok();
}

#[test]
fn a_disturbed_single_robot_is_tracked_better_by_perl_than_physics_and_nn_and_best_offset_free() {
    check_floor(&["params/robots_platoon.yaml", "params/robots_single.yaml"], "params/emulator/ring_1_robot_disturbed.yaml", 1);
}

#[test]
fn a_disturbed_robot_platoon_is_tracked_better_by_perl_than_physics_and_nn_and_best_offset_free_for_every_robot() {
    check_floor(&["params/robots_platoon.yaml"], "params/emulator/ring_3_robots_disturbed.yaml", 3);
}

/// The per-vehicle laws on the 3-robot ring. With the ring's spacing and the robots' lag
/// (`params/robots_platoon.yaml`) each tracks the reference closer than the physics MPC
/// without the braking rule acting. With their car defaults (5 m at a standstill on a
/// 7.07 m ring) the first robot, left behind by the virtual leader, races round into the
/// last one: the braking rule keeps it off, taking the last robot to stop at any moment
/// (its command is decided after the first's; before, with the last robot taken to keep its
/// deceleration, CACC touched 626 times).
#[test]
fn the_per_vehicle_laws_drive_the_robots_ring_without_touching() {
    let emulator = "params/emulator/ring_3_robots_disturbed.yaml";
    let (_, physics) = run(&["params/robots_platoon.yaml"], emulator, "physics");
    let car_defaults: Vec<String> = ["acc", "cacc", "path_cacc", "consensus"]
        .iter()
        .flat_map(|law| {
            let (gap, standstill) = if *law == "acc" {
                (1.2, 5.0)
            } else if *law == "consensus" {
                (0.8, 15.0)
            } else {
                (0.5, 5.0)
            };
            [format!("platoon_mpc_node.{law}.time_gap_s={gap}"), format!("platoon_mpc_node.{law}.standstill_m={standstill}")]
        })
        .chain(["platoon_mpc_node.law_tau_s=0".to_owned()])
        .collect();
    let car: Vec<&str> = car_defaults.iter().flat_map(|s| ["--set", s.as_str()]).collect();
    for law in ["acc", "cacc", "path_cacc", "consensus"] {
        let (_, ring) = run(&["params/robots_platoon.yaml"], emulator, law);
        assert_eq!(ring["collisions"], 0, "{law}: {ring}");
        assert_eq!(ring["safety_braking"], 0, "{law}: {ring}");
        assert!(ring["cae_p"].as_f64().unwrap() < physics["cae_p"].as_f64().unwrap(), "{law}: {ring}, physics {physics}");
        let (_, cars) = run_with(&["params/robots_platoon.yaml"], emulator, law, &car);
        assert_eq!(cars["collisions"], 0, "{law} with car defaults: {cars}");
        assert!(cars["min_gap_m"].as_f64().unwrap() >= 0.15 - 1e-3, "{law} with car defaults: {cars}");
        assert!(cars["safety_braking"].as_u64().unwrap() > 100, "{law} with car defaults: {cars}");
    }
}
