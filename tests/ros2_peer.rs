//! A real ROS 2 peer: rclpy (ROS 2 Kilted, Fast DDS, from PyPI) with `msgs/` built by
//! rosidl into the test venv (`scripts/test` does both). Fast DDS discovers by multicast, so
//! each test runs in a network namespace of its own whose veth pair carries multicast, with
//! our nodes on every interface (`PLATOON_DDS_INTERFACES=all`).

mod common;

use std::path::Path;

use platoon_bag::Bag;
use platoon_msgs::{Clock, DiagnosticArray, LearnerStatus, Log, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection, RosMessage};
use serde_json::Value;

fn script(name: &str) -> String {
    common::quote(common::repo().join("tests/ros2_peer").join(name).to_str().unwrap())
}

/// A topic's messages in the bag as JSON values (field names of the .msg files).
fn bag_json<M: RosMessage + serde::de::DeserializeOwned + serde::Serialize>(bag: &Bag, topic: &str) -> Vec<Value> {
    bag.decode::<M>(topic).unwrap().iter().map(|m| serde_json::to_value(m).unwrap()).collect()
}

/// Sorted by their text, for comparing messages from several writers whatever their order.
fn sorted(mut v: Vec<Value>) -> Vec<Value> {
    v.sort_by_key(|m| m.to_string());
    v
}

fn without(mut v: Vec<Value>, field: &str) -> Vec<Value> {
    for m in &mut v {
        m.as_object_mut().unwrap().remove(field);
    }
    v
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

#[test]
fn an_rclpy_node_sees_the_graph_reads_parameters_and_decodes_every_message_of_a_run() {
    let dir = common::scratch("ros2_peer_monitor");
    let (bag, seen) = (dir.join("run.mcap"), dir.join("monitor.json"));
    let text = format!(
        r#"
{py} {monitor} --steps 295 --out {seen} --timeout 60 --nodes /sim_node /platoon_mpc_node /residual_learner_node /platoon_recorder /platoon_launcher &
MONITOR=$!
"$BIN/platoon" run --controller perl --external-subscribers 1 --record {bag} >/dev/null || exit 31
wait $MONITOR || exit 32
"#,
        py = common::quote(&common::python()),
        monitor = script("monitor.py"),
        seen = common::quote(seen.to_str().unwrap()),
        bag = common::quote(bag.to_str().unwrap()),
    );
    let Some(out) = common::isolated_lan_script(80, &text) else { return };
    assert!(out.status.success(), "exit {:?}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr));
    let seen = read_json(&seen);

    // Our nodes and topics, with their ROS 2 types, in rclpy's view of the graph.
    let nodes: Vec<&str> = seen["graph"]["nodes"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
    for n in ["/sim_node", "/platoon_mpc_node", "/residual_learner_node", "/platoon_recorder"] {
        assert!(nodes.contains(&n), "{n} not in {nodes:?}");
    }
    let topics = &seen["graph"]["topics"];
    for (topic, type_name) in [
        ("/platoon/state", PlatoonState::TYPE_NAME),
        ("/platoon/reference", PlatoonReference::TYPE_NAME),
        ("/platoon/physics_command", PlatoonCommand::TYPE_NAME),
        ("/platoon/residual", ResidualCorrection::TYPE_NAME),
        ("/platoon/learner_status", LearnerStatus::TYPE_NAME),
        ("/diagnostics", DiagnosticArray::TYPE_NAME),
        ("/rosout", Log::TYPE_NAME),
    ] {
        assert_eq!(topics[topic], serde_json::json!([type_name]), "{topic}: {topics}");
    }
    assert!(topics["/clock"].as_array().unwrap().contains(&Value::from(Clock::TYPE_NAME)), "{topics}");
    // The MPC's parameters through rclpy's parameter client: type and value.
    let p = &seen["parameters"];
    assert_eq!((p["horizon"]["type"].as_u64(), p["horizon"]["integer_value"].as_i64()), (Some(2), Some(5)), "{p}");
    assert_eq!((p["weights.speed"]["type"].as_u64(), p["weights.speed"]["double_value"].as_f64()), (Some(3), Some(1.0)), "{p}");
    assert_eq!(p["control_change_cost"]["string_value"], "sum_of_squares", "{p}");

    // rclpy decodes every message exactly as our recorder stored it: same count, same values.
    let bag = Bag::open(&bag).unwrap();
    let got = |topic: &str| seen["messages"][topic].as_array().unwrap_or_else(|| panic!("{topic} missing")).clone();
    let cases = [
        ("/platoon/state", bag_json::<PlatoonState>(&bag, "/platoon/state")),
        ("/platoon/reference", bag_json::<PlatoonReference>(&bag, "/platoon/reference")),
        ("/platoon/physics_command", bag_json::<PlatoonCommand>(&bag, "/platoon/physics_command")),
        ("/platoon/residual", bag_json::<ResidualCorrection>(&bag, "/platoon/residual")),
        ("/platoon/learner_status", bag_json::<LearnerStatus>(&bag, "/platoon/learner_status")),
        ("/clock", bag_json::<Clock>(&bag, "/clock")),
    ];
    for (topic, recorded) in cases {
        assert!(!recorded.is_empty(), "{topic}: nothing recorded");
        let received = got(topic);
        assert_eq!(received.len(), recorded.len(), "{topic}: rclpy got {} messages, the recorder {}", received.len(), recorded.len());
        assert!(sorted(received) == sorted(recorded), "{topic}: rclpy's values differ from the recorded ones");
    }
    assert_eq!(got("/platoon/state").len(), 295);
    // Diagnostics and logs are the recorded ones, except the recorder's own: its first
    // report and log lines come before rclpy matched it, its last after the bag is closed.
    let not_recorder = |d: &&Value| d["status"][0]["name"] != "/platoon_recorder";
    let diagnostics: Vec<Value> = got("/diagnostics").iter().filter(not_recorder).cloned().collect();
    let recorded: Vec<Value> = bag_json::<DiagnosticArray>(&bag, "/diagnostics").iter().filter(not_recorder).cloned().collect();
    assert!(sorted(diagnostics.clone()) == sorted(recorded), "rclpy's diagnostics differ from the recorded ones");
    assert!(diagnostics.iter().any(|d| d["status"][0]["message"] == "run complete: 295 steps"), "{diagnostics:?}");
    let (logs, recorded) = (got("/rosout"), bag_json::<Log>(&bag, "/rosout"));
    // Nor what the nodes log as they are stopped after the run, when the monitor has gone.
    let stamp = |l: &Value| (l["stamp"]["sec"].as_i64(), l["stamp"]["nanosec"].as_i64());
    let complete = recorded.iter().find(|l| l["msg"].as_str().is_some_and(|m| m.starts_with("run complete"))).map(stamp).expect("the simulator's last log");
    let missed: Vec<&Value> = recorded.iter().filter(|l| l["name"] != "platoon_recorder" && stamp(l) <= complete && !logs.contains(l)).collect();
    assert!(missed.is_empty(), "rclpy missed /rosout entries: {missed:?}");
    // Up to the simulator's last log, in the order rclpy received them, every entry is in the
    // bag; what comes after may be logged as the recorder closes it (its own last line, the
    // nodes' lines as they stop), and the monitor may still be listening then.
    let end = logs.iter().position(|l| l["msg"].as_str().is_some_and(|m| m.starts_with("run complete"))).expect("rclpy got the simulator's last log");
    let extra: Vec<&Value> = logs[..=end].iter().filter(|l| l["name"] != "ros2_monitor" && !recorded.contains(l)).collect();
    assert!(extra.is_empty(), "rclpy's /rosout entries the recorder does not have: {extra:?}");
    // QoS as documented: /clock is best effort, so a reliable subscriber never matches it.
    assert_eq!(got("/clock reliable").len(), 0);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_mpc_and_learner_nodes_serve_an_rclpy_plant_as_they_served_the_simulator() {
    let dir = common::scratch("ros2_peer_plant");
    // A PERL run of our own simulator, recorded.
    let bag_path = dir.join("run.mcap");
    let run = format!("\"$BIN/platoon\" run --controller perl --record {} >/dev/null", common::quote(bag_path.to_str().unwrap()));
    let out = common::isolated_script(81, &run);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let bag = Bag::open(&bag_path).unwrap();
    let states = bag_json::<PlatoonState>(&bag, "/platoon/state");
    let references = bag_json::<PlatoonReference>(&bag, "/platoon/reference");
    assert_eq!((states.len(), references.len()), (295, 295));
    let steps: String = states.iter().zip(&references).map(|(s, r)| serde_json::json!({"state": s, "reference": r}).to_string() + "\n").collect();
    let steps_file = dir.join("steps.jsonl");
    std::fs::write(&steps_file, steps).unwrap();

    // The same states and references from rclpy, step by step, to the MPC and learner nodes
    // started on their own: the learner sees what it saw in the run, so both answer alike.
    let answers = dir.join("answers.json");
    let text = format!(
        r#"
cd {dir}
"$BIN/platoon_mpc_node" 2>mpc.log &
MPC=$!
"$BIN/residual_learner_node" 2>learner.log &
LEARNER=$!
timeout 120 {py} {play} --steps {steps} --out {answers} --residual --timeout 10
STATUS=$?
# Ctrl-C ends both nodes cleanly, though sh started them with SIGINT ignored.
kill -INT $MPC $LEARNER
( sleep 10; kill -KILL $MPC $LEARNER 2>/dev/null ) >/dev/null 2>&1 &
GUARD=$!
wait $MPC; MPC_EXIT=$?
wait $LEARNER; LEARNER_EXIT=$?
kill $GUARD 2>/dev/null
[ $STATUS = 0 ] || exit $STATUS
[ $MPC_EXIT = 0 ] || exit 41
[ $LEARNER_EXIT = 0 ] || exit 42
"#,
        dir = common::quote(dir.to_str().unwrap()),
        py = common::quote(&common::python()),
        play = script("play_plant.py"),
        steps = common::quote(steps_file.to_str().unwrap()),
        answers = common::quote(answers.to_str().unwrap()),
    );
    let Some(out) = common::isolated_lan_script(82, &text) else { return };
    let logs = ["mpc.log", "learner.log"].map(|f| std::fs::read_to_string(dir.join(f)).unwrap_or_default());
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr), logs.join("\n"));
    let answers = read_json(&answers);
    let commands = answers["commands"].as_array().unwrap().clone();
    let residuals = answers["residuals"].as_array().unwrap().clone();
    assert_eq!((commands.len(), residuals.len()), (295, 295));
    // Bit-identical commands and residuals (JSON numbers carry every bit); only the solve
    // time, a wall-clock measurement, differs.
    let recorded = without(bag_json::<PlatoonCommand>(&bag, "/platoon/physics_command"), "solve_time_s");
    assert!(without(commands, "solve_time_s") == recorded, "the commands to rclpy differ from the simulator's");
    assert!(residuals == bag_json::<ResidualCorrection>(&bag, "/platoon/residual"), "the residuals to rclpy differ from the simulator's");
    std::fs::remove_dir_all(&dir).ok();
}
