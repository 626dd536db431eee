//! A run recorded with `platoon run --record` is a bag that the ROS 2 Python readers
//! `mcap-ros2-support` and `rosbags` decode completely, with the values of the run.

mod common;

use std::process::Command;

#[test]
fn a_recorded_run_decodes_with_both_python_readers() {
    let dir = std::env::temp_dir().join(format!("platoon-bag-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bag = dir.join("run.mcap");
    // In a network namespace of its own when run as root, as the other DDS tests.
    let as_root = Command::new("id").arg("-u").output().map(|o| o.stdout == b"0\n").unwrap_or(false);
    let platoon = common::bin("platoon");
    let args = ["run", "--controller", "perl", "--set", "sim_node.sim.steps=30", "--record", bag.to_str().unwrap(), "--json"];
    let out = if as_root {
        Command::new("unshare").args(["-n", "sh", "-c", "ip link set lo up || exit 1\nexec \"$@\"", "sh"]).arg(&platoon).args(args).env("ROS_DOMAIN_ID", "71").output()
    } else {
        Command::new(&platoon).args(args).env("ROS_DOMAIN_ID", "71").output()
    }
    .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(run["recorded"]["/platoon/state"], 30, "{}", run["recorded"]);

    let python = std::env::var("PLATOON_PYTHON").unwrap_or_else(|_| common::repo().join(".venv/bin/python").display().to_string());
    let script = r#"
import sys, math
from pathlib import Path
from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader

path = sys.argv[1]
with open(path, "rb") as f:
    reader = make_reader(f)
    header = reader.get_header()
    summary = reader.get_summary()
    assert header.profile == "ros2", header.profile
    schemas = {s.name for s in summary.schemas.values()}
    for name in ["platoon_msgs/msg/PlatoonState", "platoon_msgs/msg/PlatoonCommand", "platoon_msgs/msg/ResidualCorrection", "rosgraph_msgs/msg/Clock"]:
        assert name in schemas, schemas
    for ch in summary.channels.values():
        assert ch.message_encoding == "cdr" and "offered_qos_profiles" in ch.metadata, ch

states, commands, residuals, total = [], [], [], 0
for m in read_ros2_messages(path):
    total += 1
    if m.channel.topic == "/platoon/state":
        states.append(m.ros_msg)
    elif m.channel.topic == "/platoon/physics_command":
        commands.append(m.ros_msg)
    elif m.channel.topic == "/platoon/residual":
        residuals.append(m.ros_msg)
assert [s.step for s in states] == list(range(30)), [s.step for s in states]
assert all([v.id for v in s.vehicles] == [1, 2, 3, 4] for s in states)
# The built-in scenario: followers start on their reference, 60/40/20/0 m at 20 m/s.
assert [v.position_m for v in states[0].vehicles] == [60.0, 40.0, 20.0, 0.0], states[0]
assert all(v.speed_mps == 20.0 for v in states[0].vehicles)
assert states[5].header.stamp.sec == 0 and states[5].header.stamp.nanosec == 500000000
assert len(commands) == 30 and all(len(c.speed_command_mps) == 4 and c.solver_status == 0 for c in commands)
assert all(math.isfinite(x) for c in commands for x in c.speed_command_mps)
# The first model comes from the retrain at step 20 and is used from step 21.
assert [r.model_version for r in residuals][:21] == [0] * 21 and residuals[-1].model_version >= 1
# What the state reports as applied equals what was commanded plus the residual.
for k in range(29):
    for i, v in enumerate(states[k + 1].vehicles):
        assert abs(v.applied_command_mps - (commands[k].speed_command_mps[i] + residuals[k].residual_mps[i])) < 1e-12
decoded = 0
with AnyReader([Path(path)]) as r:
    for conn, t, raw in r.messages():
        r.deserialize(raw, conn.msgtype)
        decoded += 1
assert decoded == total, (decoded, total)
print("ok", total)
"#;
    let out = Command::new(&python).args(["-c", script, bag.to_str().unwrap()]).output().expect("python from scripts/test's .venv");
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    // `platoon bag info` reads the same counts back from the bag's summary.
    let out = Command::new(&platoon).args(["bag", "info", bag.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("Duration:  3.000 s"), "{text}");
    for topic in ["/platoon/state", "/platoon/physics_command", "/platoon/residual", "/platoon/reference"] {
        let line = text.lines().find(|l| l.trim_start().starts_with(topic)).unwrap_or_else(|| panic!("{topic} missing:\n{text}"));
        assert!(line.contains(" 30 msgs") && line.contains("10.0 Hz"), "{line}");
    }
    let bad = dir.join("bad.mcap");
    std::fs::write(&bad, b"not a bag").unwrap();
    let out = Command::new(&platoon).args(["bag", "info", bad.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a readable MCAP file"));
    std::fs::remove_dir_all(&dir).ok();
}
