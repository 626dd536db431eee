//! Gaps and collisions. Every controller, on a leader braking to a stop, braking at the
//! acceleration limit, and stop-and-go, keeps within 1 m of d_min and never collides: the
//! MPC's lower speed bound v_min gives way where the follower could not stop from it, the
//! relaxed problem gives way on speed before the gap, the learned corrections are held at
//! the edge of what they were trained on, and none is applied where it would weaken braking
//! at a_min. Every run measures the smallest gap of any
//! follower to the vehicle ahead and counts the follower-steps at or past it (gap <= 0); a
//! run with a collision fails, whatever else it reports. To see that, a run follows a leader
//! that stops harder than any vehicle can brake. Below every controller, the plant's braking
//! rule lowers any command that would close a gap below its minimum.

mod common;

use std::process::Command;

use serde_json::Value;

/// A reference CSV of `steps` rows at 10 Hz whose every vehicle drives `speed(t)`.
fn reference(dir: &std::path::Path, name: &str, steps: u32, speed: impl Fn(f64) -> f64) -> std::path::PathBuf {
    let mut csv = String::from("Time,Speed_1,Speed_2,Speed_3,Speed_4,Speed_5\n");
    for k in 0..steps {
        let t = f64::from(k) * 0.1;
        let v = speed(t);
        csv += &format!("{t:.1},{v},{v},{v},{v},{v}\n");
    }
    let path = dir.join(format!("{name}.csv"));
    std::fs::write(&path, csv).unwrap();
    path
}

/// 5 s at 20 m/s, braking at `decel` to a stop, standing.
fn braking(dir: &std::path::Path, name: &str, decel: f64, steps: u32) -> std::path::PathBuf {
    reference(dir, name, steps, |t| if t < 5.0 { 20.0 } else { (20.0 - decel * (t - 5.0)).max(0.0) })
}

/// Cycles of 25 s: 3 s at 15 m/s, braking at 2 m/s^2 to a stop, standing until 15 s,
/// speeding up at 1.5 m/s^2.
fn stop_and_go(dir: &std::path::Path) -> std::path::PathBuf {
    reference(dir, "stop_and_go", 600, |t| {
        let c = t % 25.0;
        if c < 3.0 {
            15.0
        } else if c < 15.0 {
            (15.0 - 2.0 * (c - 3.0)).max(0.0)
        } else {
            (1.5 * (c - 15.0)).min(15.0)
        }
    })
}

/// The gaps of a run recomputed from its recorded states: (smallest, follower-steps <= 0,
/// follower-steps below `gap_min_m`).
fn gaps_of(bag: &std::path::Path, leader_m: impl Fn(u64) -> f64, gap_min_m: f64) -> (f64, u64, u64) {
    let states = platoon_bag::Bag::open(bag).unwrap().decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
    let (mut min, mut collisions, mut below) = (f64::INFINITY, 0, 0);
    for s in &states {
        let mut ahead = leader_m(s.step);
        for v in &s.vehicles {
            let gap = ahead - v.position_m;
            min = min.min(gap);
            collisions += u64::from(gap <= 0.0);
            below += u64::from(gap < gap_min_m);
            ahead = v.position_m;
        }
    }
    (min, collisions, below)
}

#[test]
fn a_run_that_collides_fails_and_says_so_in_process_over_dds_and_in_its_bag() {
    let dir = common::scratch("safety");
    // A leader that stops within 5 m (40 m/s^2, a wall) and an MPC that brakes at 1 m/s^2
    // at most (its emergency braking off, which would see the wall coming in its reference
    // and brake at 8 m/s^2 in time): from when the plant's braking rule sees the wall, no
    // follower braking at the vehicles' 8 m/s^2 stops in its 20 m.
    let csv = braking(&dir, "braking", 40.0, 300);
    let bag = dir.join("braking.mcap");
    let run = |extra: &[&str]| {
        let mut args = vec![
            "run",
            "--reference",
            csv.to_str().unwrap(),
            "--json",
            "--set",
            "platoon_mpc_node.accel_min_mps2=-1.0",
            "--set",
            "platoon_mpc_node.accel_emergency_mps2=-1.0",
        ];
        args.extend(extra);
        common::isolated(68, &common::bin("platoon"), &args)
    };
    let inproc = run(&["--in-process", "--record", bag.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&inproc.stderr);
    assert!(!inproc.status.success(), "a collision must fail the run: {err}");
    assert!(err.contains("the run collided"), "{err}");
    let m: Value = serde_json::from_slice(&inproc.stdout).unwrap();
    let collisions = m["collisions"].as_u64().unwrap();
    let min_gap = m["min_gap_m"].as_f64().unwrap();
    assert!(collisions > 0 && min_gap < 0.0, "{m}");

    // Independently, from the states the run recorded: the leader drives its reference,
    // which starts 4 x 20 m ahead of the last follower and covers 100 + 5 m.
    let leader_m = |step: u64| {
        let t = step as f64 * 0.1;
        80.0 + if t < 5.0 { 20.0 * t } else { 100.0 + 20.0 * (t - 5.0).min(0.5) - 20.0 * (t - 5.0).min(0.5).powi(2) }
    };
    // The gaps below d_min are counted against the MPC's d_min (5 m by default).
    let below = m["below_gap_min"].as_u64().unwrap();
    assert_eq!(m["gap_min_m"], 5.0);
    let (min, count, count_below) = gaps_of(&bag, leader_m, 5.0);
    assert_eq!((count, count_below), (collisions, below));
    assert!(below > collisions, "{m}");
    assert!((min - min_gap).abs() < 1e-6, "{min} vs {min_gap}");

    // bag eval shows them.
    let eval = Command::new(common::bin("platoon")).args(["bag", "eval", bag.to_str().unwrap()]).output().unwrap();
    let table = String::from_utf8_lossy(&eval.stdout);
    let row = table.lines().find(|l| l.starts_with("collisions")).unwrap_or_default();
    assert!(row.contains(&format!("{collisions} (gap <= 0 m)")), "{table}");
    let row = table.lines().find(|l| l.starts_with("below d_min")).unwrap_or_default();
    assert!(row.contains(&format!("{below} (d_min 5 m)")), "{table}");

    // Over DDS: the same metrics, and the simulator's own count on /diagnostics.
    let dds = run(&["--no-record"]);
    assert!(!dds.status.success());
    let d: Value = serde_json::from_slice(&dds.stdout).unwrap();
    assert_eq!((d["collisions"].as_u64(), d["min_gap_m"].as_f64()), (Some(collisions), Some(min_gap)));
    assert_eq!(d["sim_diagnostics"]["collisions"], collisions.to_string(), "{}", d["sim_diagnostics"]);
    assert_eq!((d["below_gap_min"].as_u64(), d["sim_diagnostics"]["below_gap_min"].as_str()), (Some(below), Some(below.to_string().as_str())));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn every_controller_keeps_its_distance_braking_to_a_stop_at_the_limit_and_in_stop_and_go() {
    let dir = common::scratch("safety_scenarios");
    let scenarios = [
        ("braking at 2 m/s^2 to a stop", braking(&dir, "braking", 2.0, 300)),
        ("braking at a_min = 5 m/s^2", braking(&dir, "limit", 5.0, 300)),
        ("stop-and-go", stop_and_go(&dir)),
    ];
    let gap_min_m = platoon_control::mpc::MpcParams::default().gap_min_m;
    let reference_code = common::repo().join("params/reference_code.yaml");
    // Every controller as shipped, and the NN baseline retrained every 5 steps, whose
    // network undid braking at a_min before the plant stopped applying positive residuals
    // there (50 follower-steps into the leader).
    let mut runs: Vec<(String, Vec<&str>)> = platoon::controllers::CONTROLLERS.iter().map(|c| (c.name.to_string(), vec!["--controller", c.name])).collect();
    runs.push(("nn retrained every 5 steps".into(), vec!["--controller", "nn", "--set", "residual_learner_node.retrain_every_steps=5"]));
    let mut failures = Vec::new();
    for (scenario, csv) in &scenarios {
        for profile in [None, Some(reference_code.to_str().unwrap())] {
            for (name, controller) in &runs {
                let mut args = vec!["run", "--no-record", "--in-process", "--json", "--reference", csv.to_str().unwrap()];
                args.extend(controller);
                args.extend(profile.iter().flat_map(|p| ["--params", p]));
                let out = Command::new(common::bin("platoon")).args(&args).output().unwrap();
                let m: Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
                let (collisions, min_gap) = (m["collisions"].as_u64(), m["min_gap_m"].as_f64().unwrap_or(f64::NAN));
                let what = format!(
                    "{name} on {scenario}{}: collisions {collisions:?}, min gap {min_gap:.2} m",
                    if profile.is_some() { " (reference code)" } else { "" }
                );
                if !out.status.success() || collisions != Some(0) || min_gap.is_nan() || min_gap < gap_min_m - 1.0 {
                    failures.push(format!("{what}: {}", String::from_utf8_lossy(&out.stderr).lines().next().unwrap_or_default()));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn where_the_mpc_brakes_at_a_min_no_learned_correction_weakens_the_braking() {
    // The NN baseline retrained every 5 steps behind a leader braking at a_min, recorded:
    // from the bag, every follower-step whose command brakes at a_min through the MPC's lag
    // model is flagged, and there the plant applied no positive residual although the
    // network asked for one.
    let dir = common::scratch("safety_full_braking");
    let csv = braking(&dir, "limit", 5.0, 300);
    let bag = dir.join("nn.mcap");
    let reference_code = common::repo().join("params/reference_code.yaml");
    let args = [
        "run",
        "--in-process",
        "--json",
        "--reference",
        csv.to_str().unwrap(),
        "--params",
        reference_code.to_str().unwrap(),
        "--controller",
        "nn",
        "--set",
        "residual_learner_node.retrain_every_steps=5",
        "--record",
        bag.to_str().unwrap(),
    ];
    let out = Command::new(common::bin("platoon")).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let m: Value = serde_json::from_slice(&out.stdout).unwrap();

    let b = platoon_bag::Bag::open(&bag).unwrap();
    let states = b.decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
    let commands = b.decode::<platoon_msgs::PlatoonCommand>("/platoon/physics_command").unwrap();
    let residuals = b.decode::<platoon_msgs::ResidualCorrection>("/platoon/residual").unwrap();
    let mpc = platoon_control::mpc::MpcParams::default();
    let lag = mpc.tau_s[0] / 0.1;
    let (mut flagged, mut held_back) = (0, 0);
    for ((c, r), (now, next)) in commands.iter().zip(&residuals).zip(states.iter().zip(&states[1..])) {
        assert_eq!((c.step, r.step, now.step, next.step), (now.step, now.step, now.step, now.step + 1));
        for (i, v) in now.vehicles.iter().enumerate() {
            let at_limit = c.speed_command_mps[i] - v.speed_mps <= mpc.accel_min_mps2 * lag * 0.999;
            assert_eq!(c.full_braking[i], at_limit, "step {} follower {}", c.step, i + 1);
            let applied = next.vehicles[i].residual_mps;
            if at_limit {
                flagged += 1;
                assert!(applied <= 0.0, "step {} follower {}: residual {applied} applied under full braking", c.step, i + 1);
                held_back += u64::from(r.residual_mps[i] > 0.0);
            } else {
                assert_eq!(applied, r.residual_mps[i], "step {} follower {}", c.step, i + 1);
            }
        }
    }
    assert_eq!(m["full_braking"], flagged, "{m}");
    assert!(held_back > 50, "{flagged} flagged, {held_back} held back");
    assert_eq!(m["collisions"], 0, "{m}");
    assert!(m["min_gap_m"].as_f64().unwrap() > mpc.gap_min_m - 1.0, "{m}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_controllers_keep_their_distance_on_the_built_in_scenario() {
    for controller in &platoon::controllers::CONTROLLERS {
        let out =
            Command::new(common::bin("platoon")).args(["run", "--no-record", "--in-process", "--controller", controller.name, "--json"]).output().unwrap();
        assert!(out.status.success(), "{}: {}", controller.name, String::from_utf8_lossy(&out.stderr));
        let m: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(m["collisions"], 0, "{}: {m}", controller.name);
        assert!(m["min_gap_m"].as_f64().unwrap() > 2.0, "{}: {m}", controller.name);
    }
}

#[test]
fn a_command_that_would_close_a_gap_is_braked_by_the_plant_whatever_the_controller_sent() {
    // A control-change weight of 1e6 (in range) makes the MPC too slow to brake for the
    // built-in scenario: before, 20 follower-steps collided (min gap -7.55 m), with either
    // backend. The plant's braking rule keeps the gap, in one process and over DDS alike.
    for backend in ["active_set", "clarabel"] {
        let run = |extra: &[&str]| {
            let mut args = vec!["run", "--no-record", "--json", "--set", "platoon_mpc_node.weights.control_change=1e6"];
            let backend = format!("platoon_mpc_node.solver.backend={backend}");
            args.extend(["--set", &backend]);
            args.extend(extra);
            let out = common::isolated(69, &common::bin("platoon"), &args);
            assert!(out.status.success(), "{backend}: {}", String::from_utf8_lossy(&out.stderr));
            (serde_json::from_slice::<Value>(&out.stdout).unwrap(), String::from_utf8_lossy(&out.stderr).into_owned())
        };
        let (inproc, _) = run(&["--in-process"]);
        assert_eq!(inproc["collisions"], 0, "{backend}: {inproc}");
        let min_gap = inproc["min_gap_m"].as_f64().unwrap();
        assert!(min_gap > 1.0, "{backend}: min gap {min_gap}");
        let braked = inproc["safety_braking"].as_u64().unwrap();
        assert!(braked > 0, "{backend}: the rule never braked: {inproc}");
        let (dds, err) = run(&[]);
        for key in ["cae_p", "cae_v", "min_gap_m", "collisions", "safety_braking"] {
            assert_eq!(dds[key], inproc[key], "{backend}: {key} over DDS");
        }
        // The simulator counts the last step too, which no state after it shows.
        let counted: u64 = dds["sim_diagnostics"]["safety_braking"].as_str().unwrap().parse().unwrap();
        assert!(counted >= braked, "{backend}: {counted} < {braked}");
        assert!(err.contains("the plant braked (up to 8 m/s^2)"), "{backend}: {err}");
    }
}

#[test]
fn every_controller_brakes_harder_than_a_min_without_a_collision_where_the_leader_does() {
    // The leader at 100 km/h, 20 m gaps, braking from 5 s on: to 18 km/h at 8 m/s^2, to a
    // stop at 8 m/s^2 and at the plant's physical limit (9 m/s^2, the `emergency`
    // manoeuvre), and stop-and-go at 8 m/s^2. The MPC's comfort limit a_min is 5 m/s^2:
    // each run is warned of before it starts, at the step the reference first exceeds it.
    let manoeuvres: [(&str, &[&str]); 4] = [
        ("braking to 18 km/h", &["sim_node.scenario.manoeuvre.profile=braking"]),
        ("braking to a stop", &["sim_node.scenario.manoeuvre.profile=braking", "sim_node.scenario.manoeuvre.target_speed_mps=0"]),
        ("emergency", &["sim_node.scenario.manoeuvre.profile=emergency"]),
        ("stop_and_go", &["sim_node.scenario.manoeuvre.profile=stop_and_go"]),
    ];
    let mut failures = Vec::new();
    let mut emergency_braking = 0;
    for (manoeuvre, sets) in manoeuvres {
        for controller in &platoon::controllers::CONTROLLERS {
            let mut args = vec!["run", "--no-record", "--in-process", "--json", "--controller", controller.name];
            args.extend(sets.iter().flat_map(|s| ["--set", s]));
            let out = Command::new(common::bin("platoon")).args(&args).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            let decel = if manoeuvre == "emergency" { "9.00" } else { "8.00" };
            let warning = "reference acceleration outside [-5, 5] m/s^2 at ";
            if !err.lines().any(|l| l.contains(warning) && l.contains(&format!("(first at step 50: -{decel} m/s^2)"))) {
                failures.push(format!("{} on {manoeuvre}: no warning naming step 50: {err}", controller.name));
            }
            let m: Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
            let (collisions, min_gap) = (m["collisions"].as_u64(), m["min_gap_m"].as_f64().unwrap_or(f64::NAN));
            if !out.status.success() || collisions != Some(0) || min_gap.is_nan() || min_gap <= 0.0 {
                failures.push(format!(
                    "{} on {manoeuvre}: collisions {collisions:?}, min gap {min_gap:.2} m: {}",
                    controller.name,
                    err.lines().last().unwrap_or_default()
                ));
            }
            emergency_braking += m["emergency_braking"].as_u64().unwrap_or_default();
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
    // Somewhere the MPC or a law braked beyond a_min, and counted it.
    assert!(emergency_braking > 0);
}

#[test]
fn a_platoon_cut_off_from_its_controller_while_the_leader_brakes_stops_without_a_collision() {
    // The leader brakes from 100 km/h to a stop at 8 m/s^2 from 5 s on; every follower's
    // commands arrive 0.1 s late, 10 % of them lost in bursts of 0.5 s, and none between
    // 5 s and 7 s. An MPC's follower drives on the last plan it holds, then ramps its last
    // entry down (perl, rls and oracle stop so, on their own); a law's holds its last
    // command, and the braking rule, which counts every follower-step it lowers, stops it.
    let sets = [
        "sim_node.scenario.manoeuvre.profile=braking",
        "sim_node.scenario.manoeuvre.target_speed_mps=0",
        "sim_node.sim.channel.command.latency_s=0.1",
        "sim_node.sim.channel.command.burst.good_to_bad=0.0222",
        "sim_node.sim.channel.command.burst.bad_to_good=0.2",
        "sim_node.sim.channel.outages.vehicle=[1,2,3,4]",
        "sim_node.sim.channel.outages.start_s=[5,5,5,5]",
        "sim_node.sim.channel.outages.end_s=[7,7,7,7]",
    ];
    let mut failures = Vec::new();
    for controller in &platoon::controllers::CONTROLLERS {
        let mut args = vec!["run", "--no-record", "--in-process", "--json", "--controller", controller.name];
        args.extend(sets.iter().flat_map(|s| ["--set", s]));
        let out = Command::new(common::bin("platoon")).args(&args).output().unwrap();
        let m: Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        let (collisions, min_gap) = (m["collisions"].as_u64(), m["min_gap_m"].as_f64().unwrap_or(f64::NAN));
        // The outage alone: 20 steps of 4 followers.
        let lost = m["commands_lost"].as_u64().unwrap_or_default();
        let law = controller.settings.iter().any(|&(_, key, _)| key == "law");
        let unbraked_law = law && m["safety_braking"].as_u64() == Some(0);
        if !out.status.success() || collisions != Some(0) || min_gap.is_nan() || min_gap <= 0.0 || lost < 80 || unbraked_law {
            failures.push(format!("{}: collisions {collisions:?}, min gap {min_gap:.2} m, {lost} lost, {m}", controller.name));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn twenty_followers_of_five_time_constants_follow_a_sinusoid_without_a_collision() {
    // Plexe's sinusoid with time-headway references, 20 followers whose lags cycle through
    // 0.1-0.3 s (the MPC told each one's): the tail of a CACC platoon closing to its own
    // gaps once ran away on the actuator's error beyond the correction's bound and collided.
    let taus: Vec<String> = (0..20).map(|i| format!("{}", 0.1 + 0.05 * (i % 5) as f64)).collect();
    let taus = format!("[{}]", taus.join(","));
    let sets = [
        "sim_node.scenario.manoeuvre.profile=sinusoid".to_string(),
        "sim_node.scenario.manoeuvre.followers=20".into(),
        "sim_node.scenario.manoeuvre.spacing.policy=time_headway".into(),
        format!("sim_node.sim.tau_s={taus}"),
        format!("platoon_mpc_node.tau_s={taus}"),
    ];
    let mut failures = Vec::new();
    for controller in &platoon::controllers::CONTROLLERS {
        let mut args = vec!["run", "--no-record", "--in-process", "--json", "--controller", controller.name];
        args.extend(sets.iter().flat_map(|s| ["--set", s.as_str()]));
        let out = Command::new(common::bin("platoon")).args(&args).output().unwrap();
        let m: Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        let (collisions, min_gap) = (m["collisions"].as_u64(), m["min_gap_m"].as_f64().unwrap_or(f64::NAN));
        let followers = m["per_vehicle"].as_array().map_or(0, Vec::len);
        if !out.status.success() || collisions != Some(0) || min_gap.is_nan() || min_gap <= 0.0 || followers != 20 {
            let err = String::from_utf8_lossy(&out.stderr);
            failures.push(format!(
                "{}: collisions {collisions:?}, min gap {min_gap:.2} m, {followers} followers: {}",
                controller.name,
                err.lines().next().unwrap_or_default()
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
