//! A run hears only its own nodes. Each DDS node that `platoon run` starts names its
//! participant to the launcher and is handed the run's participants; messages from any
//! other (a bag played into the run, a node started by hand) are refused by the nodes, the
//! recorder and the launcher alike, and a node whose DDS ended (stopped and resumed) exits
//! and is started again. Each test runs in a network namespace of its own, with an explicit
//! `ROS_DOMAIN_ID` as an intruder would use.

mod common;

use platoon_msgs::{PlatoonCommand, PlatoonState};
use serde_json::Value;

fn text(dir: &std::path::Path, file: &str) -> String {
    std::fs::read_to_string(dir.join(file)).unwrap_or_default()
}

/// The metrics of a run that must not depend on what else is in its domain.
fn metrics(m: &Value) -> Vec<Value> {
    ["cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v", "min_gap_m", "collisions", "steps"].iter().map(|k| m[k].clone()).collect()
}

/// The same run in one process, alone (bit-identical to it over DDS).
fn solo(args: &[&str]) -> Value {
    let out = std::process::Command::new(common::bin("platoon")).args(["run", "--no-record", "--in-process", "--json"]).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn a_bag_of_another_run_played_into_a_run_reaches_neither_its_nodes_nor_its_metrics_nor_its_bag() {
    // Commands and states of an earlier run, looped ten times as fast, from 1 s into a
    // long run: before, the simulator took the played commands (a collision at step 155)
    // and the launcher and the bag counted the played states.
    let (report, dir) = common::scratch_script(
        "hijack_bag_play",
        110,
        r#"
"$BIN/platoon" run --controller physics --seed 2 --record "$DIR/old.mcap" > /dev/null 2>&1 || exit 1
"$BIN/platoon" run --controller physics --seed 1 --set sim_node.scenario.idm.rows=8000 --record "$DIR/run.mcap" --json > "$DIR/run.json" 2> "$DIR/run.err" &
run=$!
wait_for "steps of 0.1 s" "$DIR/run.err"
"$BIN/platoon" bag play "$DIR/old.mcap" --topics /platoon/physics_command /platoon/state --loop --rate 10 --wait-for-subscribers 0 > /dev/null 2> "$DIR/play.err" &
play=$!
wait $run
echo "run_exit $?"
kill -INT $play; wait $play
"$BIN/platoon" bag eval "$DIR/run.mcap" --json > "$DIR/eval.json"
echo "eval_exit $?"
"#,
    );
    let err = text(&dir, "run.err");
    assert_eq!(common::field(&report, "run_exit"), "0", "{report}\n{err}");
    let run = common::json_file(&dir, "run.json");
    let alone = solo(&["--controller", "physics", "--seed", "1", "--set", "sim_node.scenario.idm.rows=8000"]);
    assert_eq!(metrics(&run), metrics(&alone), "the played bag changed the run");
    // The played messages did reach the run, and were refused and counted where they came.
    let refused = |key: &str| run["sim_diagnostics"][key].as_str().and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    assert!(refused("foreign_messages") > 0, "the simulator refused no played command: {}\n{err}", run["sim_diagnostics"]);
    assert!(run["foreign_messages"]["platoon/state"].as_u64().unwrap_or(0) > 0, "the launcher saw no played state: {}", run["foreign_messages"]);
    assert!(err.contains("[platoon_mpc_node]: platoon/state: refused the messages of participant"), "{err}");
    // The bag holds the run's own messages alone, and its evaluation is the run's.
    let bag = platoon_bag::Bag::open(&dir.join("run.mcap")).unwrap();
    let states = bag.decode::<PlatoonState>("/platoon/state").unwrap();
    let steps: Vec<u64> = states.iter().map(|s| s.step).collect();
    assert!(steps.iter().copied().eq(0..alone["steps"].as_u64().unwrap()), "{} states in the bag, {} steps run", states.len(), alone["steps"]);
    assert!(bag.decode::<PlatoonCommand>("/platoon/physics_command").unwrap().iter().all(|c| c.step < steps.len() as u64));
    assert_eq!(common::field(&report, "eval_exit"), "0", "{report}");
    let eval = common::json_file(&dir, "eval.json");
    let eval = eval.as_array().map_or(&eval, |a| &a[0]);
    for key in ["cae_p", "cae_v", "max_e_p", "max_e_v"] {
        assert_eq!(eval[key], run[key], "bag eval's {key}: {eval}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_paused_mpc_with_a_stranger_waiting_is_restarted_and_the_stranger_never_drives() {
    // A second MPC with other limits, started by hand, and the run's MPC stopped for 3 s:
    // before, the plant took the stranger after 1 s of silence (the run exited 0 with a
    // CAE_p 300x its own), and the paused MPC came back without its DDS threads.
    let (report, dir) = common::scratch_script(
        "hijack_pause",
        111,
        r#"
"$BIN/platoon" run --no-record --controller physics --seed 1 --set sim_node.scenario.idm.rows=6000 --json > "$DIR/run.json" 2> "$DIR/run.err" &
run=$!
wait_for "steps of 0.1 s" "$DIR/run.err"
mpc=$(pgrep -P $run -x platoon_mpc_nod)
"$BIN/platoon_mpc_node" --ros-args -p speed_max_mps:=12.0 2> "$DIR/stranger.err" &
stranger=$!
sleep 1
kill -STOP $mpc
sleep 3
kill -CONT $mpc
wait $run
echo "run_exit $?"
kill -0 $mpc 2>/dev/null && echo "paused_mpc_left yes"
kill -INT $stranger; wait $stranger
"#,
    );
    let err = text(&dir, "run.err");
    assert_eq!(common::field(&report, "run_exit"), "0", "{report}\n{err}");
    assert_eq!(common::field(&report, "paused_mpc_left"), "", "{report}");
    // The paused MPC said why it stopped, and its successor finished the run.
    assert!(err.contains("[FATAL]") && err.contains("[platoon_mpc_node]: the DDS threads of this node have ended"), "{err}");
    assert!(err.contains("[launch]: platoon_mpc_node exited during the run (exit status: 1): starting it again (1 of 3 restarts)"), "{err}");
    assert!(err.contains("[sim_node]: platoon/physics_command: refused the messages of participant"), "{err}");
    // The MPC's first step after a restart is the one a running MPC would solve (its
    // previous command comes with the state), so the run is the undisturbed one.
    let (run, alone) = (common::json_file(&dir, "run.json"), solo(&["--controller", "physics", "--seed", "1", "--set", "sim_node.scenario.idm.rows=6000"]));
    assert_eq!((&run["steps"], &run["collisions"]), (&alone["steps"], &alone["collisions"]), "{err}");
    for key in ["cae_p", "cae_v", "max_e_p"] {
        assert!(common::rel(run[key].as_f64().unwrap(), alone[key].as_f64().unwrap()) < 1e-9, "{key}: {} against {} alone", run[key], alone[key]);
    }
    // The stranger was told at start that it trusts anyone.
    assert!(text(&dir, "stranger.err").contains("[WARN]") && text(&dir, "stranger.err").contains("started alone: takes platoon/state, platoon/reference"));
    std::fs::remove_dir_all(&dir).ok();
}
