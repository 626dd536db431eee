//! Reference scenarios: the IDM generator against the paper's sample files, the CSV loader
//! on both header styles and on bad files, and the infeasible-reference check.

mod common;

use std::path::Path;

use platoon_plant::scenario::{evenly_spaced, idm_speeds, parse_speed_csv, read_speed_csv, IdmParams, Scenario, ScenarioError};

fn max_abs_diff(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    a.iter().zip(b).flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs())).fold(0.0, f64::max)
}

#[test]
fn idm_generator_matches_the_sample_files_to_their_precision() {
    let Some(data) = common::reference_data() else { return };
    for (file, headway) in [("IDM_trajectory_1.csv", 1.6), ("IDM_trajectory_2.csv", 2.0)] {
        let (dt, expected) = read_speed_csv(&data.join(file)).unwrap();
        assert_eq!(dt, 0.1);
        let params = IdmParams { time_headway_s: headway, rows: expected[0].len(), ..IdmParams::default() };
        let got = idm_speeds(&params).unwrap();
        assert_eq!(got.len(), expected.len());
        // The files hold two decimals: a correct generator is within half a unit of the last
        // digit (plus float noise at exact halves).
        let d = max_abs_diff(&got, &expected);
        assert!(d <= 0.005 + 1e-6, "{file}: max difference {d}");
    }
}

#[test]
fn idm_generator_with_a_wrong_headway_does_not_match() {
    let Some(data) = common::reference_data() else { return };
    let (_, expected) = read_speed_csv(&data.join("IDM_trajectory_1.csv")).unwrap();
    let params = IdmParams { time_headway_s: 2.0, rows: expected[0].len(), ..IdmParams::default() };
    assert!(max_abs_diff(&idm_speeds(&params).unwrap(), &expected) > 0.1);
}

#[test]
fn both_header_styles_load_and_openacc_2_is_refused_as_overlapping() {
    let Some(data) = common::reference_data() else { return };
    let (dt1, s1) = read_speed_csv(&data.join("OpenACC_trajectory_1.csv")).unwrap();
    let (dt2, s2) = read_speed_csv(&data.join("OpenACC_trajectory_2.csv")).unwrap();
    assert_eq!((dt1, dt2, s1.len(), s2.len()), (0.1, 0.1, 5, 5));
    let sc = Scenario::from_speeds("OpenACC_trajectory_2.csv".into(), dt2, s2, &evenly_spaced(4, 20.0)).unwrap();
    match sc.check_gaps(5.0, 80.0) {
        Err(ScenarioError::Overlap { ahead: 3, behind: 4, .. }) => {}
        other => panic!("expected followers 4 and 5 to overlap, got {other:?}"),
    }
    // OpenACC_trajectory_1 is feasible but its reference gap falls below d_min = 5 m.
    let sc = Scenario::from_speeds("OpenACC_trajectory_1.csv".into(), dt1, s1, &evenly_spaced(4, 20.0)).unwrap();
    let warnings = sc.check_gaps(5.0, 80.0).unwrap();
    assert!(warnings.iter().any(|w| w.gap_m < 5.0 && w.gap_m > 4.0), "{warnings:?}");
}

#[test]
fn reference_positions_are_trapezoid_integrals_from_the_initial_gaps() {
    let sc = Scenario::from_speeds("t".into(), 0.5, vec![vec![10.0, 12.0, 12.0], vec![10.0, 10.0, 14.0]], &evenly_spaced(1, 30.0)).unwrap();
    assert_eq!(sc.leader.position_m, vec![30.0, 35.5, 41.5]);
    assert_eq!(sc.followers[0].position_m, vec![0.0, 5.0, 11.0]);
    assert_eq!(sc.followers[0].acceleration_mps2, vec![0.0, 8.0, 0.0]);
}

#[test]
fn bad_csv_files_are_refused_with_line_column_and_value() {
    let p = Path::new("bad.csv");
    let e = parse_speed_csv(p, "Time,Speed_1,Speed_2\n0,1,2\n0.1,1,abc\n").unwrap_err().to_string();
    assert_eq!(e, "bad.csv: line 3, column `Speed_2`: value `abc` is not a finite number");
    let e = parse_speed_csv(p, "Time,Speed_1,Speed_2\n0,1,2\n0.1,1,NaN\n").unwrap_err().to_string();
    assert!(e.contains("value `NaN` is not a finite number"), "{e}");
    let e = parse_speed_csv(p, "Time,Velocity\n0,1\n").unwrap_err().to_string();
    assert!(e.contains("header must be"), "{e}");
    let e = parse_speed_csv(p, "Time,Speed_1,Speed_2\n0,1,2\n0.1,1,2\n0.3,1,2\n").unwrap_err().to_string();
    assert!(e.contains("line 4: time step"), "{e}");
    let e = parse_speed_csv(p, "Time,Speed_1,Speed_2\n0,1,2\n0.1,1\n").unwrap_err().to_string();
    assert!(e.contains("bad.csv: line"), "{e}");
}

#[test]
fn a_leaders_csv_drives_the_platoon_sampled_at_the_step_with_the_followers_from_the_policy() {
    let Some(data) = common::reference_data() else { return };
    // OpenACC's third vehicle as the leader, sampled every 0.05 s (the file: every 0.1 s).
    let dir = common::scratch("leader_csv");
    let bag = dir.join("run.mcap");
    let manoeuvre = |key: &str, value: &str| format!("sim_node.scenario.manoeuvre.{key}={value}");
    let sets = [
        manoeuvre("profile", "leader_csv"),
        manoeuvre("leader_csv", "OpenACC_trajectory_1.csv"),
        manoeuvre("speed_column", "Speed_3"),
        manoeuvre("dt_s", "0.05"),
    ];
    let mut args = vec!["run", "--in-process", "--json", "--controller", "offset_free", "--data", data.to_str().unwrap(), "--record", bag.to_str().unwrap()];
    args.extend(sets.iter().flat_map(|s| ["--set", s.as_str()]));
    let out = std::process::Command::new(common::bin("platoon")).args(&args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let m: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(m["collisions"], 0, "{m}");

    let (_, file) = read_speed_csv(&data.join("OpenACC_trajectory_1.csv")).unwrap();
    let column = &file[2];
    let references = platoon_bag::Bag::open(&bag).unwrap().decode::<platoon_msgs::PlatoonReference>("/platoon/reference").unwrap();
    assert!(references.len() > 500, "{}", references.len());
    for r in &references {
        let k = r.step as usize;
        // Even steps fall on the file's rows, odd ones halfway between two.
        let expected = if k.is_multiple_of(2) { column[k / 2] } else { (column[k / 2] + column[k / 2 + 1]) / 2.0 };
        assert!((r.leader.speed_mps[0] - expected).abs() < 1e-9, "step {k}: {} vs {expected}", r.leader.speed_mps[0]);
        // The paper's spacing: 20 m behind the vehicle ahead, at the leader's speed.
        for (i, f) in r.followers.iter().enumerate() {
            assert!((r.leader.position_m[0] - 20.0 * (i + 1) as f64 - f.position_m[0]).abs() < 1e-6, "step {k} follower {}", i + 1);
            assert_eq!(f.speed_mps[0], r.leader.speed_mps[0]);
        }
    }

    // A column the file does not have is refused, naming the parameter and the header.
    let mut args = vec!["run", "--in-process", "--no-record", "--data", data.to_str().unwrap()];
    let wrong = manoeuvre("speed_column", "Speed1");
    args.extend(sets[..2].iter().chain([&wrong]).flat_map(|s| ["--set", s.as_str()]));
    let out = std::process::Command::new(common::bin("platoon")).args(&args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("scenario.manoeuvre.speed_column = Speed1") && err.contains("Time,Speed_1,Speed_2,Speed_3,Speed_4,Speed_5"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A heterogeneous platoon from parameters alone: each follower's actuator off by its own
/// offset. The oracle is handed each follower's map (the launcher derives
/// `oracle.per_vehicle.*` from the simulator's), and its correction cancels every offset:
/// the run is the physics MPC's on exact actuators, to rounding (one map for the platoon
/// would leave each follower off by its offset's difference to it), while the physics MPC
/// itself drifts off.
#[test]
fn a_heterogeneous_platoon_gives_each_follower_its_actuator_and_the_oracle_each_its_map() {
    let run = |controller: &str, sets: &[&str]| -> serde_json::Value {
        let mut args = vec!["run", "--in-process", "--no-record", "--json", "--controller", controller];
        for s in sets {
            args.extend(["--set", s]);
        }
        let out = std::process::Command::new(common::bin("platoon")).args(&args).output().unwrap();
        assert!(out.status.success(), "{controller} {sets:?}: {}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let offsets = [
        "sim_node.sim.error_model.kind=affine",
        "sim_node.sim.error_model.affine_gain=1.0",
        "sim_node.sim.error_model.noise_std_mps=0.0",
        "sim_node.sim.error_model.per_vehicle.offset_mps=[-4.0, -2.0, 2.0, 4.0]",
    ];
    let exact = run("physics", &["sim_node.sim.error_model.kind=none"]);
    let oracle = run("oracle", &offsets);
    let physics = run("physics", &offsets);
    for (o, e) in oracle["per_vehicle"].as_array().unwrap().iter().zip(exact["per_vehicle"].as_array().unwrap()) {
        let (o, e) = (o["cae_p"].as_f64().unwrap(), e["cae_p"].as_f64().unwrap());
        assert!((o - e).abs() <= 1e-6 * e.max(1.0), "oracle {o} against exact actuators {e}");
    }
    // Uncorrected, every follower drifts off.
    let cae = |run: &serde_json::Value| -> Vec<f64> { run["per_vehicle"].as_array().unwrap().iter().map(|v| v["cae_p"].as_f64().unwrap()).collect() };
    for (p, o) in cae(&physics).iter().zip(cae(&oracle)) {
        assert!(*p > 10.0 * o, "physics {p} against the oracle's {o}");
    }
    // A list for another platoon is refused, naming it.
    let out = std::process::Command::new(common::bin("platoon"))
        .args(["run", "--in-process", "--no-record", "--set", "sim_node.sim.error_model.per_vehicle.offset_mps=[1.0, 2.0]"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("error_model.per_vehicle.offset_mps") && err.contains("one per follower (4)"), "{err}");
}
