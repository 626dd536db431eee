//! Nodes on two hosts: two network namespaces joined by a veth pair, the simulator and the
//! recorder on host A (10.77.0.1), the MPC and the learner on host B (10.77.0.2), each node
//! told by its `dds_interfaces` parameter to use that interface alone. The run gives the
//! metrics of the same run in one process.

mod common;

use std::process::Command;

use serde_json::Value;

/// Host B: waits for its end of the veth pair, then serves until SIGTERM.
const HOST_B: &str = r#"
ip link set lo up || exit 1
while ! ip link show v1 >/dev/null 2>&1; do sleep 0.05; done
ip addr add 10.77.0.2/24 dev v1 && ip link set v1 up && ip route add 224.0.0.0/4 dev v1 || exit 1
"$BIN/platoon_mpc_node" --ros-args -p dds_interfaces:=10.77.0.2 2>mpc.log &
MPC=$!
"$BIN/residual_learner_node" --ros-args -p dds_interfaces:=10.77.0.2 2>learner.log &
LEARNER=$!
trap 'kill -INT $MPC $LEARNER; wait $MPC $LEARNER; exit 0' TERM
wait
"#;

/// Host A: starts host B in a namespace of its own, joins them, then runs the simulator.
const HOST_A: &str = r#"
ip link set lo up || exit 1
unshare -n sh host_b.sh &
B=$!
# Until B has its own namespace, moving the veth end there would leave it here.
while [ "$(readlink /proc/$B/ns/net)" = "$(readlink /proc/self/ns/net)" ]; do sleep 0.01; done
ip link add v0 type veth peer name v1 netns $B || exit 1
ip addr add 10.77.0.1/24 dev v0 && ip link set v0 up && ip route add 224.0.0.0/4 dev v0 || exit 1
"$BIN/platoon_recorder" --ros-args -p dds_interfaces:=10.77.0.1 -p output:=run.mcap -p use_sim_time:=true 2>recorder.log &
RECORDER=$!
# The MPC, the learner and the recorder subscribe to the state.
"$BIN/sim_node" --ros-args -p dds_interfaces:=10.77.0.1 -p timing.wait_for_subscribers:=3 -p residual.enabled:=true 2>sim.log
SIM=$?
kill -INT $RECORDER
kill -TERM $B
wait $RECORDER || exit 31
wait $B || exit 32
exit $SIM
"#;

#[test]
fn a_run_split_over_two_hosts_gives_the_metrics_of_one_host() {
    if !common::can_unshare() {
        common::skip("not root, so no network namespaces for two hosts");
        return;
    }
    let dir = std::env::temp_dir().join(format!("platoon_hosts_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("host_a.sh"), HOST_A).unwrap();
    std::fs::write(dir.join("host_b.sh"), HOST_B).unwrap();
    let out = Command::new("timeout")
        .args(["120", "unshare", "-n", "sh", "host_a.sh"])
        .current_dir(&dir)
        .env("ROS_DOMAIN_ID", "83")
        .env("BIN", common::bin_dir())
        .env_remove(node_runtime::node::DDS_INTERFACES_ENV)
        .output()
        .unwrap();
    let logs: Vec<String> = ["sim.log", "mpc.log", "learner.log", "recorder.log"]
        .iter()
        .map(|f| format!("== {f}\n{}", std::fs::read_to_string(dir.join(f)).unwrap_or_default()))
        .collect();
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr), logs.join("\n"));
    assert!(logs[1].contains("solved: 295"), "{}", logs[1]);

    let json = |args: &[&str]| -> Value {
        let out = Command::new(common::bin("platoon")).args(args).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let bag = dir.join("run.mcap");
    let split = json(&["bag", "eval", bag.to_str().unwrap(), "--json"]);
    let one = json(&["run", "--no-record", "--in-process", "--controller", "perl", "--json"]);
    for key in ["steps", "cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v", "per_vehicle"] {
        assert_eq!(split[0][key], one[key], "{key}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
