//! Nodes on two hosts, as the README's example across machines runs them (its commands,
//! read from README.md): two network namespaces joined by a veth pair, the simulator and
//! the recorder on host A (10.77.0.1), the MPC and the learner on host B (10.77.0.2), each
//! node told by its `dds_interfaces` parameter to use that interface alone. The run gives
//! the metrics of the same run in one process, open and secured with DDS Security.

mod common;

use std::process::Command;

use serde_json::Value;

/// The README's example across machines whose machine A's comment starts with `a`, split
/// at the comment of machine B, which starts with `b`.
fn readme_machines(a: &str, b: &str) -> (String, String) {
    let block = common::readme_blocks().into_iter().find(|block| block.text.contains(a)).expect("the README shows two machines");
    let at = block.text.find(b).expect("the README's example has a machine B");
    let (a, b) = block.text.split_at(at);
    // Machine B's commands start after its comment line.
    (a.to_owned(), b.split_once('\n').map_or("", |(_, rest)| rest).to_owned())
}

/// Host B: waits for its end of the veth pair, runs the README's machine B, then serves
/// until SIGTERM.
const HOST_B_SETUP: &str = r#"
ip link set lo up || exit 1
while ! ip link show v1 >/dev/null 2>&1; do sleep 0.05; done
ip addr add 10.77.0.2/24 dev v1 && ip link set v1 up && ip route add 224.0.0.0/4 dev v1 || exit 1
"#;
const HOST_B_END: &str = r#"
NODES=$(jobs -p)
trap 'kill -INT $NODES; wait $NODES; exit 0' TERM
wait
"#;

/// Host A: starts host B in a namespace of its own, joins them, then runs the README's
/// machine A (the simulator in the foreground) and stops what it started.
const HOST_A_SETUP: &str = r#"
ip link set lo up || exit 1
unshare -n bash host_b.sh &
B=$!
# Until B has its own namespace, moving the veth end there would leave it here.
while [ "$(readlink /proc/$B/ns/net)" = "$(readlink /proc/self/ns/net)" ]; do sleep 0.01; done
ip link add v0 type veth peer name v1 netns $B || exit 1
ip addr add 10.77.0.1/24 dev v0 && ip link set v0 up && ip route add 224.0.0.0/4 dev v0 || exit 1
"#;
const HOST_A_END: &str = r#"
SIM=$?
RECORDER=""
for p in $(jobs -p); do [ "$p" = "$B" ] || RECORDER="$RECORDER $p"; done
kill -INT $RECORDER
kill -TERM $B
for p in $RECORDER; do wait $p || exit 31; done
wait $B || exit 32
exit $SIM
"#;

#[test]
fn a_run_split_over_two_hosts_gives_the_metrics_of_one_host() {
    split_run("hosts", "# machine A (10.77.0.1)", "# machine B (10.77.0.2)", "");
}

#[test]
fn a_secured_run_split_over_two_hosts_gives_the_metrics_of_one_host() {
    // Host B takes the keystore once host A has made it.
    split_run("hosts_secured", "# machine A, secured", "# machine B, secured", KEYSTORE_MADE);
}

/// Host B waits for the last file of the keystore the README makes on host A.
const KEYSTORE_MADE: &str = "while [ ! -s keystore/enclaves/platoon/platoon_param_client/permissions.p7s ]; do sleep 0.05; done\n";

/// The README's two machines of the example marked `a` and `b`, host B running
/// `b_first` before its part.
fn split_run(name: &str, a: &str, b: &str, b_first: &str) {
    if !common::can_unshare() {
        common::skip("not root, so no network namespaces for two hosts");
        return;
    }
    let dir = common::scratch(name);
    let (machine_a, machine_b) = readme_machines(a, b);
    std::fs::write(dir.join("host_a.sh"), format!("{HOST_A_SETUP}{machine_a}{HOST_A_END}")).unwrap();
    std::fs::write(dir.join("host_b.sh"), format!("{HOST_B_SETUP}{b_first}{machine_b}{HOST_B_END}")).unwrap();
    let out = Command::new("timeout")
        .args(["120", "unshare", "-n", "bash", "host_a.sh"])
        .current_dir(&dir)
        .env("PATH", format!("{}:{}", common::bin_dir().display(), std::env::var("PATH").unwrap_or_default()))
        .env_remove(node_runtime::node::DDS_INTERFACES_ENV)
        .output()
        .unwrap();
    let logs = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}\n{logs}", out.status.code());
    assert!(logs.contains("[platoon_mpc_node]: stopped: 295 solved"), "{logs}");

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
