//! Gaps and collisions: every run measures the smallest gap of any follower to the vehicle
//! ahead and counts the follower-steps at or past it (gap <= 0). A run with a collision
//! fails, whatever else it reports; the simulator reports it on `/diagnostics`, `bag eval`
//! in its table. The scenario: the leader brakes from 20 m/s at 2 m/s^2 to a stop and stays,
//! which the MPC, bounded below by v_min = 5 m/s, cannot follow.

mod common;

use std::process::Command;

use serde_json::Value;

/// The braking leader's reference (every vehicle's reference speed the same): 5 s at
/// 20 m/s, 10 s braking at 2 m/s^2, 15 s standing.
fn braking_reference(dir: &std::path::Path) -> std::path::PathBuf {
    let mut csv = String::from("Time,Speed_1,Speed_2,Speed_3,Speed_4,Speed_5\n");
    for k in 0..300 {
        let t = f64::from(k) * 0.1;
        let v = if t < 5.0 { 20.0 } else { (20.0 - 2.0 * (t - 5.0)).max(0.0) };
        csv += &format!("{t:.1},{v},{v},{v},{v},{v}\n");
    }
    let path = dir.join("braking.csv");
    std::fs::write(&path, csv).unwrap();
    path
}

/// The gaps of a run recomputed from its recorded states: (smallest, follower-steps <= 0).
fn gaps_of(bag: &std::path::Path, leader_m: impl Fn(u64) -> f64) -> (f64, u64) {
    let states = platoon_bag::Bag::open(bag).unwrap().decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
    let (mut min, mut collisions) = (f64::INFINITY, 0);
    for s in &states {
        let mut ahead = leader_m(s.step);
        for v in &s.vehicles {
            let gap = ahead - v.position_m;
            min = min.min(gap);
            collisions += u64::from(gap <= 0.0);
            ahead = v.position_m;
        }
    }
    (min, collisions)
}

#[test]
fn a_run_that_collides_fails_and_says_so_in_process_over_dds_and_in_its_bag() {
    let dir = common::scratch("safety");
    let csv = braking_reference(&dir);
    let bag = dir.join("braking.mcap");
    let run = |extra: &[&str]| {
        let mut args = vec!["run", "--reference", csv.to_str().unwrap(), "--json"];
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
    // which starts 4 x 20 m ahead of the last follower and covers 50 + 100 m.
    let leader_m = |step: u64| {
        let t = step as f64 * 0.1;
        80.0 + if t < 5.0 { 20.0 * t } else { 100.0 + 20.0 * (t - 5.0).min(10.0) - (t - 5.0).min(10.0).powi(2) }
    };
    let (min, count) = gaps_of(&bag, leader_m);
    assert_eq!(count, collisions);
    assert!((min - min_gap).abs() < 1e-6, "{min} vs {min_gap}");

    // bag eval shows them.
    let eval = Command::new(common::bin("platoon")).args(["bag", "eval", bag.to_str().unwrap()]).output().unwrap();
    let table = String::from_utf8_lossy(&eval.stdout);
    let row = table.lines().find(|l| l.starts_with("collisions")).unwrap_or_default();
    assert!(row.trim_end().ends_with(&collisions.to_string()), "{table}");

    // Over DDS: the same metrics, and the simulator's own count on /diagnostics.
    let dds = run(&[]);
    assert!(!dds.status.success());
    let d: Value = serde_json::from_slice(&dds.stdout).unwrap();
    assert_eq!((d["collisions"].as_u64(), d["min_gap_m"].as_f64()), (Some(collisions), Some(min_gap)));
    assert_eq!(d["sim_diagnostics"]["collisions"], collisions.to_string(), "{}", d["sim_diagnostics"]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_paper_controllers_keep_their_distance_on_the_built_in_scenario() {
    for controller in ["physics", "nn", "perl"] {
        let out = Command::new(common::bin("platoon")).args(["run", "--in-process", "--controller", controller, "--json"]).output().unwrap();
        assert!(out.status.success(), "{controller}: {}", String::from_utf8_lossy(&out.stderr));
        let m: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(m["collisions"], 0, "{controller}: {m}");
        assert!(m["min_gap_m"].as_f64().unwrap() > 2.0, "{controller}: {m}");
    }
}
