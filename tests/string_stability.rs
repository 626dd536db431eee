//! `platoon string-stability` against theory: the gains it measures for ACC, CACC and PATH's
//! CACC (the whole in-process pipeline: the simulator's plant, the law in the MPC's seat, the
//! step arbiter) match each law's transfer function on the lag plant, derived here a second
//! way, from the closed loop's state-space matrices, and the time gap from which each is
//! string stable matches the analytic one, for the cooperative laws also hearing the vehicle
//! ahead late over V2V.

mod common;

use nalgebra::{Complex, Matrix3, Vector3};
use serde_json::Value;

const DT: f64 = 0.1;

/// The laws' defaults (`platoon_control::laws`), restated: the test's theory is its own.
const ACC_LAMBDA: f64 = 0.1;
const CACC_KP: f64 = 0.2;
const CACC_KD: f64 = 0.7;
const PATH_KP: f64 = 0.45;
const PATH_KD: f64 = 0.25;
/// The lag's time constant, the simulator's and the MPC's model's [s].
const TAU: f64 = 0.15;

/// |X_i / X_{i-1}| of follower i behind a follower of the same law at `frequency_hz`, from the
/// closed loop `xi' = A xi + B xi_ahead + b u_ahead` of the follower's [position, speed,
/// acceleration]: the plant of equation (1) makes the next acceleration the law's output,
/// and the vehicle ahead moves as `[1, S, D S] X` with its desired acceleration `z D S X`
/// (what it will accelerate at a step on), heard `delay_steps` steps late over V2V (PATH's
/// CACC hears its speed so), S the trapezoid differentiator and D the forward difference.
fn state_space_gain(law: &str, time_gap_s: f64, delay_steps: i32, frequency_hz: f64) -> f64 {
    let z = Complex::from_polar(1.0, 2.0 * std::f64::consts::PI * frequency_hz * DT);
    let one = Complex::new(1.0, 0.0);
    let s = 2.0 * (z - one) / (DT * (z + one));
    let d = (z - one) / DT;
    let h = time_gap_s;
    let late = z.powi(-delay_steps);
    // Rows of the next acceleration, on own and the vehicle ahead's state, and on u_ahead
    // (the speed's entry of the vehicle ahead as heard).
    let (own, ahead, u_ahead) = match law {
        "acc" => ([-ACC_LAMBDA / h, -(1.0 + ACC_LAMBDA * h) / h, 0.0], [ACC_LAMBDA / h, 1.0 / h, 0.0], 0.0),
        "cacc" => {
            let beta = DT / h;
            // u_k = (1 - beta) u_{k-1} + beta (kp e + kd e' + u_ahead), and u_{k-1} is a_k.
            ([-beta * CACC_KP, -beta * (CACC_KP * h + CACC_KD), 1.0 - beta - beta * CACC_KD * h], [beta * CACC_KP, beta * CACC_KD, 0.0], beta)
        }
        // The speed command v + kp e + kd e' makes the next acceleration (dt/tau)(kp e + kd e').
        "path_cacc" => {
            let c = DT / TAU;
            ([-c * PATH_KP, -c * (PATH_KP * h + PATH_KD), -c * PATH_KD * h], [c * PATH_KP, c * PATH_KD, 0.0], 0.0)
        }
        _ => unreachable!(),
    };
    let ahead_speed = if law == "path_cacc" { late } else { one };
    let a = Matrix3::new(1.0, DT, DT * DT / 2.0, 0.0, 1.0, DT, own[0], own[1], own[2]).map(|x| Complex::new(x, 0.0));
    let w = Vector3::new(one, s, d * s);
    let drive = Vector3::new(
        Complex::new(0.0, 0.0),
        Complex::new(0.0, 0.0),
        ahead[0] * w[0] + ahead[1] * ahead_speed * w[1] + ahead[2] * w[2] + u_ahead * z * late * d * s,
    );
    let response = (Matrix3::from_diagonal_element(z) - a).lu().solve(&drive).expect("z is no pole on the unit circle");
    response[0].norm()
}

/// The smallest of `time_gaps_s` from which every larger one is string stable by the
/// state-space gain (within the sweep's tolerance, 1e-3), over a fine frequency grid below
/// the Nyquist frequency (where the speed of a position is the trapezoid rule's pole).
fn state_space_critical(law: &str, delay_steps: i32) -> f64 {
    let peak = |h: f64| (0..599).map(|k| 5.0 * 10f64.powf(-3.0 + 3.0 * k as f64 / 599.0)).map(|f| state_space_gain(law, h, delay_steps, f)).fold(0.0, f64::max);
    let (mut lo, mut hi) = (0.051, 4.0);
    while hi - lo > 1e-4 {
        let mid = (lo + hi) / 2.0;
        if peak(mid) <= 1.001 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

fn sweep(args: &[&str]) -> Vec<Value> {
    let out = std::process::Command::new(common::bin("platoon"))
        .args(["string-stability", "--error-model", "none", "--json", "--jobs", "2"])
        .args(args)
        .current_dir(common::repo())
        .output()
        .unwrap();
    assert!(out.status.success(), "string-stability {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice::<Value>(&out.stdout).unwrap().as_array().unwrap().clone()
}

fn gains(row: &Value) -> Vec<Option<f64>> {
    row["gains"].as_array().unwrap().iter().map(Value::as_f64).collect()
}

#[test]
fn the_measured_gains_of_acc_cacc_and_path_cacc_are_their_transfer_functions_on_the_lag_plant() {
    let frequencies = [0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0];
    let list = frequencies.map(|f| f.to_string()).join(",");
    let swept = sweep(&["--controller", "acc,cacc", "--frequencies-hz", &list]);
    // CACC hearing the vehicle ahead 0.2 s (two steps) late over V2V.
    let two_steps = "platoon_mpc_node.cacc.v2v.latency_s=0.2";
    let late = sweep(&["--controller", "cacc", "--frequencies-hz", &list, "--set", two_steps]);
    // PATH's CACC amplifies by up to 1.42 per follower at its published 0.6 s on this plant:
    // a leader's small amplitude keeps the tail of the platoon from saturating, and above
    // 0.5 Hz the tail's amplitude is too small to measure (0.06 per follower at 0.5 Hz).
    let low = "0.02,0.05,0.1,0.2,0.5";
    let path = sweep(&["--controller", "path_cacc", "--frequencies-hz", low, "--amplitude-mps", "0.2"]);
    let path_late = sweep(&["--controller", "path_cacc", "--frequencies-hz", low, "--amplitude-mps", "0.2", "--set", two_steps]);
    let cases = [
        ("acc", 1.2, 0, &swept[0]),
        ("cacc", 0.5, 0, &swept[1]),
        ("cacc", 0.5, 2, &late[0]),
        ("path_cacc", 0.6, 0, &path[0]),
        ("path_cacc", 0.6, 2, &path_late[0]),
    ];
    for (law, time_gap_s, delay_steps, result) in cases {
        assert_eq!(result["controller"], law);
        let rows = result["frequencies"].as_array().unwrap();
        assert_eq!(rows.len(), if law == "path_cacc" { 5 } else { frequencies.len() });
        for (row, &f) in rows.iter().zip(&frequencies) {
            let theory = state_space_gain(law, time_gap_s, delay_steps, f);
            let analytic = row["analytic"].as_f64().unwrap();
            assert!((analytic / theory - 1.0).abs() < 1e-9, "{law} at {f} Hz: the tool's analytic gain {analytic}, the state space's {theory}");
            // Pairs of followers: the first follows the leader's reference, not a vehicle
            // of its law.
            for (pair, measured) in gains(row).into_iter().enumerate().skip(1) {
                let measured = measured.unwrap_or_else(|| panic!("{law} at {f} Hz, pair {pair}: no gain"));
                assert!(
                    (measured / theory - 1.0).abs() < 0.05,
                    "{law} at {f} Hz, follower {} over {pair}: measured {measured:.4}, theory {theory:.4}",
                    pair + 1
                );
            }
        }
    }
}

#[test]
fn the_time_gap_from_which_acc_cacc_and_path_cacc_are_string_stable_is_the_analytic_one() {
    // Up to the Nyquist frequency, where CACC's gain peaks for short gaps.
    let frequencies: Vec<String> = (0..16).map(|k| format!("{:.4}", (0.05 * 10f64.powf(2.0 * k as f64 / 15.0)).min(4.9))).collect();
    let frequencies = frequencies.join(",");
    // CACC also with 0.2 s (two steps) of V2V latency, which moves its critical gap to 0.6 s.
    let acc_grid: Vec<f64> = (8..=20).map(|k| k as f64 * 0.025).collect();
    let cacc_grid: Vec<f64> = (3..=10).map(|k| k as f64 * 0.025).collect();
    let late_grid: Vec<f64> = (18..=30).map(|k| k as f64 * 0.025).collect();
    // PATH's CACC turns string stable only at 2.5 s on this plant (its published 0.6 s is
    // not), where its gain peaks at 0.02-0.03 Hz.
    let path_grid: Vec<f64> = (46..=56).map(|k| k as f64 * 0.05).collect();
    let low: Vec<String> = (0..12).map(|k| format!("{:.4}", 0.005 * 10f64.powf(1.6 * k as f64 / 11.0))).collect();
    let low = low.join(",");
    for (law, delay_steps, grid, frequencies) in
        [("acc", 0, acc_grid, &frequencies), ("cacc", 0, cacc_grid, &frequencies), ("cacc", 2, late_grid, &frequencies), ("path_cacc", 0, path_grid, &low)]
    {
        let theory = state_space_critical(law, delay_steps);
        let latency = format!("platoon_mpc_node.cacc.v2v.latency_s={}", f64::from(delay_steps) * DT);
        let mut measured = None;
        for &h in grid.iter().rev() {
            let set = format!("platoon_mpc_node.{law}.time_gap_s={h}");
            // The law as published: without the emergency braking, which at time gaps near
            // the step brakes beyond a_min wherever the gap dips.
            let published = "platoon_mpc_node.accel_emergency_mps2=-5";
            let result = &sweep(&["--controller", law, "--frequencies-hz", frequencies, "--set", &set, "--set", published, "--set", &latency])[0];
            let tool = result["critical_time_gap_s"].as_f64().unwrap();
            assert!((tool - theory).abs() < 0.002, "{law}: the tool's analytic critical time gap {tool}, the state space's {theory}");
            let worst = result["frequencies"]
                .as_array()
                .unwrap()
                .iter()
                .map(|r| r["max_follower_gain"].as_f64().expect("noise-free: every gain measured"))
                .fold(0.0, f64::max);
            if worst > 1.001 {
                break;
            }
            measured = Some(h);
        }
        let measured = measured.unwrap_or_else(|| panic!("{law} ({delay_steps} steps late): not string stable at the largest gap tried"));
        assert!((measured - theory).abs() < 0.05, "{law} ({delay_steps} steps late): string stable from {measured} s measured, {theory:.3} s in theory");
        assert!(measured < grid[grid.len() - 1], "{law}: the grid must reach the unstable gaps");
    }
}

#[test]
fn a_sweep_that_cannot_measure_is_refused_naming_the_parameter() {
    for (args, message) in [
        (&["--followers", "0"][..], "parameter followers = 0 is out of range"),
        (&["--settle-s=-5"][..], "parameter settle_s = -5.0 is out of range"),
        (&["--amplitude-mps=-1"][..], "parameter amplitude_mps = -1.0 is out of range"),
        (&["--peak-acceleration-mps2", "0"][..], "parameter peak_acceleration_mps2 = 0.0 is out of range"),
        (&["--periods", "0"][..], "parameter periods = 0 is out of range"),
        (&["--frequencies-hz", "5"][..], "frequency 5 Hz: at or above the Nyquist frequency 5 Hz"),
    ] {
        let out = std::process::Command::new(common::bin("platoon"))
            .args(["string-stability", "--controller", "acc"])
            .args(args)
            .current_dir(common::repo())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(message), "{args:?}: {err}");
    }
    // One follower has no pair to compare: a table, and no verdict on string stability.
    let out = std::process::Command::new(common::bin("platoon"))
        .args(["string-stability", "--controller", "acc", "--followers", "1", "--frequencies-hz", "0.2"])
        .current_dir(common::repo())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains("no verdict") && !text.contains("string stable at every"), "{text}");
}
