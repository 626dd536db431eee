//! Input that used to cost minutes or gigabytes, or to pass as a run that means nothing, is
//! refused before anything runs, with a message that names the file, the line or key and
//! what is allowed, and that repeats only a short, escaped piece of what it was given.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

/// `platoon run --in-process ARGS...`: (exit success, stdout, stderr).
fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(common::bin("platoon")).args(["run", "--no-record", "--in-process"]).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// A reference CSV of `rows` rows at `dt` [s] (or the times given), every vehicle at `speed`.
fn csv(dir: &Path, name: &str, times: &[f64], speed: f64) -> PathBuf {
    let mut text = String::from("Time,Speed_1,Speed_2,Speed_3\n");
    for t in times {
        text += &format!("{t},{speed},{speed},{speed}\n");
    }
    write(dir, name, &text)
}

#[test]
fn deeply_nested_and_duplicated_yaml_is_refused_naming_lines() {
    let dir = common::scratch("bad_input_yaml");
    // 200 KB of brackets: the YAML parser alone takes 40 s to give up on it.
    let deep = write(&dir, "deep.yaml", &format!("sim_node:\n  ros__parameters:\n    sim: {}{}\n", "[".repeat(100_000), "]".repeat(100_000)));
    let (ok, _, err) = run(&["--params", deep.to_str().unwrap()]);
    assert!(!ok && err.contains("deep.yaml: YAML syntax error: line 3: collections nested deeper than 64 levels"), "{err}");
    // A key given twice, and a node section given twice: both lines named.
    let twice = write(&dir, "twice.yaml", "sim_node:\n  ros__parameters:\n    sim:\n      seed: 1\n      seed: 2\n");
    let (ok, _, err) = run(&["--params", twice.to_str().unwrap()]);
    assert!(!ok && err.contains("twice.yaml:5: `sim_node.ros__parameters.sim.seed` is given twice in one mapping, also at line 4"), "{err}");
    let sections = write(&dir, "sections.yaml", "sim_node:\n  ros__parameters:\n    sim: {seed: 1}\nsim_node:\n  ros__parameters:\n    sim: {seed: 2}\n");
    let (ok, _, err) = run(&["--params", sections.to_str().unwrap()]);
    assert!(!ok && err.contains("sections.yaml:4: `sim_node` is given twice in one mapping, also at line 1"), "{err}");
    // Items of a list are no duplicates of each other.
    let list = write(&dir, "list.yaml", "sim_node:\n  ros__parameters:\n    sim:\n      tau_s: [0.15, 0.15]\n");
    let (ok, _, err) = run(&["--params", list.to_str().unwrap(), "--set", "sim_node.scenario.idm.vehicles=3"]);
    assert!(ok, "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_huge_value_with_control_characters_is_cut_and_escaped_in_the_error() {
    let dir = common::scratch("bad_input_echo");
    let value = format!("\u{1b}[31m{}", "x".repeat(10 << 20));
    let file = write(
        &dir,
        "echo.yaml",
        &format!("sim_node:\n  ros__parameters:\n    sim:\n      error_model:\n        kind: \"{}\"\n", value.replace('\u{1b}', "\\e")),
    );
    let (ok, _, err) = run(&["--params", file.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.len() < 2000, "the error repeats {} bytes", err.len());
    assert!(!err.contains('\u{1b}') && err.contains("[31mxxx"), "{}", &err[..err.len().min(400)]);
    assert!(err.contains("bytes in all)"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn references_that_cost_too_much_or_mean_nothing_are_refused_before_the_run() {
    let dir = common::scratch("bad_input_reference");
    // A generator asked for 1e8 rows (4.7 GB before): out of range.
    let (ok, _, err) = run(&["--set", "sim_node.scenario.idm.rows=100000000"]);
    assert!(!ok && err.contains("scenario.idm.rows") && err.contains("out of range") && err.contains("1000000"), "{err}");
    // A period of 1e-9 s.
    let fine = csv(&dir, "fine.csv", &(0..20).map(|k| f64::from(k) * 1e-9).collect::<Vec<_>>(), 20.0);
    let (ok, _, err) = run(&["--reference", fine.to_str().unwrap()]);
    assert!(!ok && err.contains("fine.csv: the time step 1e-9 s is outside [0.001, 10] s"), "{err}");
    // A time column that runs backwards.
    let back = csv(&dir, "back.csv", &(0..20).map(|k| f64::from(20 - k)).collect::<Vec<_>>(), 20.0);
    let (ok, _, err) = run(&["--reference", back.to_str().unwrap()]);
    assert!(!ok && err.contains("back.csv: line 3: time 19 s does not follow 20 s: the Time column must increase"), "{err}");
    // 7 rows: one step, none of which the metrics count.
    let short = csv(&dir, "short.csv", &(0..7).map(|k| 0.1 * f64::from(k)).collect::<Vec<_>>(), 20.0);
    let (ok, _, err) = run(&["--reference", short.to_str().unwrap()]);
    assert!(!ok && err.contains("short.csv: 1 steps, but the metrics count from step 2"), "{err}");
    // Speeds below v_min: a warning before the run, which then runs.
    let slow = csv(&dir, "slow.csv", &(0..60).map(|k| 0.1 * f64::from(k)).collect::<Vec<_>>(), 3.0);
    let (ok, _, err) = run(&["--reference", slow.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(err.contains("vehicle 1: reference speed outside [5, 50] m/s at 60 of 60 steps (first at step 0: 3.00 m/s)"), "{err}");
    // A reference braking at 8 m/s^2 from step 30 to 34 (20 to 16.8 m/s) for the second
    // follower, beyond the MPC's a_min of -5: a warning naming the first step and the
    // value, before the run, which then runs.
    let speed = |k: u32| {
        if (31..=34).contains(&k) {
            20.0 - 0.8 * f64::from(k - 30)
        } else if k > 34 {
            16.8
        } else {
            20.0
        }
    };
    let braking: String = (0..60).map(|k| format!("{},20,20,{}\n", 0.1 * f64::from(k), speed(k))).collect();
    let braking = write(&dir, "braking.csv", &format!("Time,Speed_1,Speed_2,Speed_3\n{braking}"));
    let (ok, _, err) = run(&["--reference", braking.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(err.contains("vehicle 2: reference acceleration outside [-5, 5] m/s^2 at 4 of 60 steps (first at step 30: -8.00 m/s^2)"), "{err}");
    assert!(!err.contains("vehicle 1: reference acceleration"), "{err}");
    // A manoeuvre whose leader would reverse, and one beside a reference file.
    let sinusoid = ["--set", "sim_node.scenario.manoeuvre.profile=sinusoid"];
    let (ok, _, err) = run(&[&sinusoid[..], &["--set", "sim_node.scenario.manoeuvre.amplitude_mps=40"]].concat());
    assert!(!ok && err.contains("scenario.manoeuvre.amplitude_mps = 40 is out of range: at most manoeuvre.speed_mps"), "{err}");
    let (ok, _, err) = run(&[&sinusoid[..], &["--reference", slow.to_str().unwrap()]].concat());
    assert!(!ok && err.contains("scenario.manoeuvre.profile = sinusoid is out of range: none while scenario.reference_csv is given"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn links_out_of_range_or_outages_that_do_not_line_up_are_refused_naming_the_key() {
    let (ok, _, err) = run(&["--set", "sim_node.sim.channel.command.latency_s=2"]);
    assert!(!ok && err.contains("sim.channel.command.latency_s = 2.0 is out of range: [0, 1] s"), "{err}");
    let (ok, _, err) = run(&["--set", "sim_node.sim.channel.command.burst.bad_to_good=0"]);
    assert!(!ok && err.contains("sim.channel.command.burst.bad_to_good = 0.0 is out of range: (0, 1]"), "{err}");
    let outages = ["sim_node.sim.channel.outages.vehicle=[1,2]", "sim_node.sim.channel.outages.start_s=[1.0,3.0]"];
    let (ok, _, err) = run(&["--set", outages[0], "--set", outages[1], "--set", "sim_node.sim.channel.outages.end_s=[2.0]"]);
    assert!(!ok && err.contains("outages.end_s = 1 values is out of range: one per entry of outages.vehicle (2)"), "{err}");
    let (ok, _, err) = run(&["--set", outages[0], "--set", outages[1], "--set", "sim_node.sim.channel.outages.end_s=[2.0,2.5]"]);
    assert!(!ok && err.contains("outages.end_s[1] = 2.5 is out of range: after start_s[1] = 3 s"), "{err}");
}
