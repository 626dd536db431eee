//! Faults injected into running pipelines of separate node processes, each test in a
//! network namespace of its own (loopback) and bounded in time: a learner killed and
//! restarted mid-run, an MPC killed and restarted mid-run. What happened is read back from
//! the recorded bag.

mod common;

use std::path::{Path, PathBuf};

use platoon_bag::Bag;
use platoon_msgs::{DiagnosticArray, LearnerStatus, PlatoonCommand, PlatoonState, ResidualCorrection};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("platoon_faults_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `script` in `dir` (in a namespace, domain `domain`) and opens the bag it recorded.
fn run(domain: u16, dir: &Path, script: &str, logs: &[&str]) -> Bag {
    let out = common::isolated_script(domain, &format!("cd {}\n{script}", common::quote(dir.to_str().unwrap())));
    let logs: Vec<String> = logs.iter().map(|f| format!("== {f}\n{}", std::fs::read_to_string(dir.join(f)).unwrap_or_default())).collect();
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr), logs.join("\n"));
    Bag::open(&dir.join("run.mcap")).unwrap()
}

/// The simulator's reports: (step, level, message) of each, and its last counters.
fn sim_reports(bag: &Bag) -> (Vec<(u64, u8, String)>, std::collections::HashMap<String, String>) {
    let mut reports = Vec::new();
    let mut counters = Default::default();
    for d in bag.decode::<DiagnosticArray>("/diagnostics").unwrap() {
        for s in d.status.iter().filter(|s| s.name == "/sim_node") {
            let step = s.message.strip_prefix("step ").and_then(|m| m.split(':').next()).and_then(|k| k.parse().ok()).unwrap_or(u64::MAX);
            reports.push((step, s.level, s.message.clone()));
            counters = s.values.iter().map(|kv| (kv.key.clone(), kv.value.clone())).collect();
        }
    }
    (reports, counters)
}

/// Stops the background nodes with SIGINT, and with SIGKILL after 10 s if one hangs.
const STOP: &str = r#"
stop() { kill -INT "$@" 2>/dev/null; ( sleep 10; kill -KILL "$@" 2>/dev/null ) & wait "$@"; }
"#;

#[test]
fn a_killed_learner_leaves_physics_control_and_a_restarted_one_rejoins_and_retrains() {
    let dir = scratch("learner");
    // About 4500 lockstep steps with a 30-step horizon: several seconds, so the kill and the
    // restart land mid-run.
    let script = format!(
        r#"{STOP}
"$BIN/platoon_recorder" --ros-args -p output:=run.mcap -p use_sim_time:=true 2>recorder.log &
REC=$!
"$BIN/platoon_mpc_node" --ros-args -p horizon:=30 2>mpc.log &
MPC=$!
"$BIN/residual_learner_node" 2>learner1.log &
L1=$!
"$BIN/sim_node" --ros-args -p scenario.idm.rows:=4507 -p sim.preview_steps:=31 -p timing.wait_for_subscribers:=3 \
    -p residual.enabled:=true -p residual.timeout_s:=0.3 2>sim.log &
SIM=$!
sleep 2.5
kill -KILL $L1
sleep 2
"$BIN/residual_learner_node" 2>learner2.log &
L2=$!
timeout 60 sh -c "while kill -0 $SIM 2>/dev/null; do sleep 0.1; done"
wait $SIM; S=$?
stop $MPC $L2 $REC
exit $S
"#
    );
    let bag = run(84, &dir, &script, &["sim.log", "learner1.log", "learner2.log", "mpc.log"]);
    let (reports, counters) = sim_reports(&bag);
    let find = |text: &str| reports.iter().find(|r| r.2.contains(text)).unwrap_or_else(|| panic!("no `{text}` in {reports:?}")).clone();
    let lost = find("physics commands alone until the learner answers again");
    let back = find("residuals are back");
    let done = find("run complete");
    assert_eq!(lost.1, 1, "a warning: {lost:?}");
    assert!(lost.0 < back.0, "{reports:?}");
    // Every step from the loss to the return went without, but perhaps the last: the
    // residual that announced the restarted learner may have come in time for its step.
    assert!(counters["residuals_missing"].parse::<u64>().unwrap() >= back.0 - lost.0 - 1, "{counters:?} {reports:?}");
    assert_eq!(counters["commands_rejected"], "0");

    // Physics alone from the lost step until the learner was back: the states after those
    // steps carry no residual. Before and after, residuals were applied.
    let states = bag.decode::<PlatoonState>("/platoon/state").unwrap();
    let residual_in = |s: &PlatoonState| s.vehicles.iter().any(|v| v.residual_mps != 0.0);
    assert!(states.iter().filter(|s| s.step > lost.0 && s.step <= back.0).all(|s| !residual_in(s)), "a residual was applied while the learner was gone");
    assert!(states.iter().any(|s| s.step < lost.0 && residual_in(s)), "no residual before the kill");
    assert!(states.iter().any(|s| s.step > back.0 && residual_in(s)), "no residual after the restart");
    assert!(done.2.contains("run complete"), "{done:?}");

    // The restarted learner trained models of its own: its versions start again at 1.
    let retrains: Vec<(u64, u64)> = bag
        .decode::<LearnerStatus>("/platoon/learner_status")
        .unwrap()
        .iter()
        .filter(|s| s.accepted)
        .map(|s| (s.step, s.model_version))
        .collect();
    assert!(retrains.iter().any(|&(k, v)| k > back.0 && v == 1), "no retrain after the restart: {retrains:?}");
    let residuals = bag.decode::<ResidualCorrection>("/platoon/residual").unwrap();
    assert!(residuals.iter().any(|r| r.step > back.0 && r.model_version >= 1), "the restarted learner's model was not used");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_killed_mpc_makes_the_vehicles_hold_then_slow_down_and_a_restarted_one_takes_over() {
    let dir = scratch("mpc");
    // Real time: 100 steps of 0.1 s (10 s); the MPC is away from about 3 s to 6.5 s.
    let script = format!(
        r#"{STOP}
"$BIN/platoon_recorder" --ros-args -p output:=run.mcap -p use_sim_time:=true 2>recorder.log &
REC=$!
"$BIN/platoon_mpc_node" 2>mpc1.log &
M1=$!
"$BIN/sim_node" --ros-args -p timing.mode:=real_time -p sim.steps:=100 \
    -p timing.wait_for_subscribers:=2 -p timing.command_hold_s:=0.5 -p timing.stop_decel_mps2:=2.0 2>sim.log &
SIM=$!
sleep 3
kill -KILL $M1
sleep 3.5
"$BIN/platoon_mpc_node" 2>mpc2.log &
M2=$!
timeout 60 sh -c "while kill -0 $SIM 2>/dev/null; do sleep 0.1; done"
wait $SIM; S=$?
stop $M2 $REC
exit $S
"#
    );
    let bag = run(85, &dir, &script, &["sim.log", "mpc1.log", "mpc2.log", "recorder.log"]);
    let (reports, counters) = sim_reports(&bag);
    let find = |text: &str| reports.iter().find(|r| r.2.contains(text)).unwrap_or_else(|| panic!("no `{text}` in {reports:?}")).clone();
    let hold = find("no command: holding the last one");
    let slow = find("ramping every follower's command down");
    let back = find("commands are back");
    assert!(hold.0 < slow.0 && slow.0 < back.0 && (hold.1, slow.1, back.1) == (1, 1, 0), "{reports:?}");
    // 0.5 s of hold at 0.1 s per step.
    assert_eq!(slow.0 - hold.0, 5, "{reports:?}");
    assert!(counters["slowing_steps"].parse::<u64>().unwrap() >= back.0 - slow.0 - 1, "{counters:?}");

    let states = bag.decode::<PlatoonState>("/platoon/state").unwrap();
    let at = |k: u64| states.iter().find(|s| s.step == k).unwrap_or_else(|| panic!("no state {k}"));
    // Held: the command of the step before the loss, unchanged.
    let last = at(hold.0).vehicles.iter().map(|v| v.applied_command_mps).collect::<Vec<_>>();
    for k in hold.0 + 1..=slow.0 {
        assert_eq!(at(k).vehicles.iter().map(|v| v.applied_command_mps).collect::<Vec<_>>(), last, "step {k} holds");
    }
    // Slowing: every follower's held command ramped down at 2 m/s^2, so the speeds fall
    // whatever the actuator error; the platoon stays in order (no vehicle reaches the one
    // ahead).
    for k in slow.0..back.0 {
        let missing_s = (k - hold.0 + 1) as f64 * 0.1;
        for (held, v) in last.iter().zip(&at(k + 1).vehicles) {
            assert!((v.applied_command_mps - (held - 2.0 * (missing_s - 0.5)).max(0.0)).abs() < 1e-9, "step {k}: {v:?}");
        }
    }
    // The plant answers a command through a lag of about tau / dt steps (1.5 s here): the
    // speeds come down, by less than the commands.
    for (start, end) in at(slow.0).vehicles.iter().zip(&at(back.0).vehicles) {
        assert!(end.speed_mps < start.speed_mps - 0.5, "follower {} from {} to {} m/s without a controller {reports:?}", start.id, start.speed_mps, end.speed_mps);
    }
    for s in &states {
        assert!(s.vehicles.windows(2).all(|w| w[0].position_m > w[1].position_m), "step {}: vehicles out of order", s.step);
    }
    // The restarted MPC commands again to the end.
    let commands = bag.decode::<PlatoonCommand>("/platoon/physics_command").unwrap();
    assert!(commands.iter().any(|c| c.step > back.0), "no command after the restart");
    assert!(reports.iter().any(|r| r.2.contains("run complete: 100 steps")), "{reports:?}");
    std::fs::remove_dir_all(&dir).ok();
}
