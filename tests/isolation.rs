//! Runs never mix. Without `ROS_DOMAIN_ID` the launcher takes the first DDS domain that no
//! other run of this machine holds (a lock per domain and namespace) and in which nothing
//! publishes the run's topics, and says which; with it, the launcher refuses a domain and
//! namespace another run or hand-started nodes already use. Each test runs in a network
//! namespace of its own.

mod common;

use serde_json::Value;

/// Runs `body` in its own network namespace with `ROS_DOMAIN_ID` unset unless the script
/// sets it, `$DIR` a scratch folder; returns stdout and the folder.
fn script(name: &str, body: &str) -> (String, std::path::PathBuf) {
    // The helper's domain is the one the script may ask for explicitly.
    common::scratch_script(name, 0, &format!("unset ROS_DOMAIN_ID\n{body}"))
}

/// The metrics a run prints that must not depend on what else runs.
fn metrics(m: &Value) -> Vec<Value> {
    ["cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v", "min_gap_m", "steps"].iter().map(|k| m[k].clone()).collect()
}

/// The solo result of seed `seed` with `args`, in one process (bit-identical to the same
/// run over DDS, which `tests/nodes_over_dds.rs` checks).
fn solo(seed: u32, args: &[&str]) -> Value {
    let out = std::process::Command::new(common::bin("platoon"))
        .args(["run", "--no-record", "--in-process", "--json", "--seed", &seed.to_string()])
        .args(args)
        .output()
        .unwrap();
    assert!(out.status.success());
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn three_concurrent_runs_each_give_their_solo_metrics_in_domains_or_namespaces_of_their_own() {
    let (report, dir) = script(
        "isolation_three",
        r#"
for s in 1 2 3; do
  "$BIN/platoon" run --no-record --seed $s --json > "$DIR/run$s.json" 2> "$DIR/run$s.err" &
done
wait
for s in 1 2 3; do echo "domain$s $(grep -o 'DDS domain [0-9]*' "$DIR/run$s.err" | head -1)"; done
# Three platoons in one explicit domain, each under a namespace of its own.
for s in 1 2 3; do
  ROS_DOMAIN_ID=5 "$BIN/platoon" run --no-record --seed $s --namespace /platoon$s --json > "$DIR/ns$s.json" 2> "$DIR/ns$s.err" &
done
wait
"#,
    );
    let mut domains = Vec::new();
    for seed in 1..=3 {
        let m = common::json_file(&dir, &format!("run{seed}.json"));
        assert_eq!(metrics(&m), metrics(&solo(seed, &[])), "seed {seed} differs from its solo run");
        assert_eq!(metrics(&common::json_file(&dir, &format!("ns{seed}.json"))), metrics(&solo(seed, &[])), "seed {seed} under /platoon{seed} in domain 5");
        domains.push(report.lines().find_map(|l| l.strip_prefix(&format!("domain{seed} DDS domain "))).unwrap_or_else(|| panic!("{report}")).to_owned());
    }
    domains.sort();
    assert_eq!(domains, ["0", "1", "2"], "{report}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_shared_domain_is_refused_unless_the_namespace_differs_and_hand_started_nodes_are_avoided() {
    let (report, dir) = script(
        "isolation_shared",
        r#"
export ROS_DOMAIN_ID=7
"$BIN/platoon" run --seed 1 --set sim_node.scenario.idm.rows=3000 --record "$DIR/long.mcap" --json > "$DIR/long.json" 2> "$DIR/long.err" &
long=$!
wait_for "DDS domain" "$DIR/long.err"
# The same domain and namespace: refused at once.
"$BIN/platoon" run --no-record --seed 2 --json > /dev/null 2> "$DIR/same.err"
echo "same_exit $?"
# Another namespace in the same domain: both platoons run, each its own.
"$BIN/platoon" run --no-record --seed 2 --namespace /second --json > "$DIR/second.json" 2> "$DIR/second.err"
echo "second_exit $?"
wait $long
echo "long_exit $?"
# A sim_node started by hand in domain 0: an explicit ROS_DOMAIN_ID=0 is refused, naming
# its topics; without ROS_DOMAIN_ID the run takes domain 1.
ROS_DOMAIN_ID=0 "$BIN/sim_node" --ros-args -p scenario.idm.rows:=100000 > /dev/null 2>&1 &
stray=$!
sleep 1
ROS_DOMAIN_ID=0 "$BIN/platoon" run --no-record --json > /dev/null 2> "$DIR/stray.err"
echo "stray_exit $?"
env -u ROS_DOMAIN_ID "$BIN/platoon" run --no-record --seed 3 --json > "$DIR/avoid.json" 2> "$DIR/avoid.err"
echo "avoid_exit $?"
kill $stray
"#,
    );
    let err = |f: &str| std::fs::read_to_string(dir.join(f)).unwrap_or_default();
    assert_eq!(common::field(&report, "same_exit"), "1", "{report}");
    assert!(err("same.err").contains("ROS_DOMAIN_ID=7: another platoon run of this machine is in namespace /"), "{}", err("same.err"));
    assert_eq!(common::field(&report, "second_exit"), "0", "{report}\n{}", err("second.err"));
    assert_eq!(common::field(&report, "long_exit"), "0", "{report}\n{}", err("long.err"));
    assert_eq!(metrics(&common::json_file(&dir, "second.json")), metrics(&solo(2, &[])), "the second platoon mixed with the first");
    assert_eq!(
        metrics(&common::json_file(&dir, "long.json")),
        metrics(&solo(1, &["--set", "sim_node.scenario.idm.rows=3000"])),
        "the first platoon mixed with the second"
    );
    // The first run's bag holds its own topics, none of the second platoon's.
    let bag = platoon_bag::Bag::open(&dir.join("long.mcap")).unwrap();
    let topics: Vec<&str> = bag.channels.iter().map(|c| c.topic.as_str()).collect();
    assert!(topics.contains(&"/platoon/state") && !topics.iter().any(|t| t.starts_with("/second")), "{topics:?}");
    assert!(err("stray.err").contains("ROS_DOMAIN_ID=0: namespace / already has publishers of /platoon/state (1)"), "{}", err("stray.err"));
    assert_eq!(common::field(&report, "stray_exit"), "1", "{report}");
    assert_eq!(common::field(&report, "avoid_exit"), "0", "{report}\n{}", err("avoid.err"));
    assert!(err("avoid.err").contains("[launch]: DDS domain 1,"), "{}", err("avoid.err"));
    assert_eq!(metrics(&common::json_file(&dir, "avoid.json")), metrics(&solo(3, &[])), "the run mixed with the hand-started sim_node");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_sim_node_started_by_hand_mid_run_is_refused_and_the_run_keeps_its_metrics() {
    let (report, dir) = script(
        "isolation_mid_run",
        r#"
export ROS_DOMAIN_ID=9
"$BIN/platoon" run --no-record --controller perl --seed 1 --set sim_node.scenario.idm.rows=3000 --json > "$DIR/run.json" 2> "$DIR/run.err" &
run=$!
wait_for "steps of 0.1 s" "$DIR/run.err"
"$BIN/sim_node" --ros-args -p scenario.idm.rows:=100000 > /dev/null 2> "$DIR/stray.err" &
stray=$!
wait $run
echo "run_exit $?"
kill $stray
"#,
    );
    let err = std::fs::read_to_string(dir.join("run.err")).unwrap_or_default();
    assert_eq!(common::field(&report, "run_exit"), "0", "{report}\n{err}");
    let m = common::json_file(&dir, "run.json");
    assert_eq!(
        metrics(&m),
        metrics(&solo(1, &["--controller", "perl", "--set", "sim_node.scenario.idm.rows=3000"])),
        "the stray sim_node's states reached the run"
    );
    // The MPC and the learner said whom they refused.
    let warned = |node: &str| {
        m["rosout"]
            .as_array()
            .unwrap()
            .iter()
            .any(|r| r["name"] == node && r["msg"].as_str().unwrap_or_default().contains("platoon/state: refused the messages of participant"))
    };
    assert!(warned("platoon_mpc_node") && warned("residual_learner_node"), "{}", m["rosout"]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn with_isolate_network_no_socket_of_the_run_is_in_the_callers_network_namespace() {
    if !common::can_unshare() {
        common::skip("not root: no network namespace to look into");
        return;
    }
    let (report, dir) = script(
        "isolation_network",
        r#"
sockets() { ss -lunpH | grep -E '"(platoon|sim_node|platoon_mpc_nod|platoon_recorde)"' | awk '{print $4}' | sort | uniq -c | tr '\n' ' '; }
# Another host: a namespace behind a veth pair, from which UDP goes to 10.78.0.1, the DDS
# discovery port of domain 0's first participant (7410). A closed port answers with ICMP,
# which a connected UDP socket reports as refused.
unshare -n sleep 60 &
host=$!
sleep 0.2
ip link add v0 type veth peer name v1 && ip link set v1 netns $host && ip addr add 10.78.0.1/24 dev v0 && ip link set v0 up || exit 1
nsenter -t $host -n sh -c 'ip addr add 10.78.0.2/24 dev v1 && ip link set v1 up' || exit 1
probe() {
  nsenter -t $host -n python3 -c "
import socket, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.connect(('10.78.0.1', 7410))
try:
    for _ in range(5):
        s.send(b'probe'); time.sleep(0.1)
    print('reached')
except ConnectionRefusedError:
    print('refused')"
}
for mode in plain isolated unprivileged; do
  case $mode in
    plain) run="$BIN/platoon run";;
    isolated) run="$BIN/platoon run --no-record --isolate-network";;
    unprivileged) run="setpriv --reuid=65534 --regid=65534 --clear-groups $BIN/platoon run --no-record --isolate-network";;
  esac
  (cd "$DIR" && $run --set sim_node.scenario.idm.rows=3000 --json > "$DIR/$mode.json" 2> "$DIR/$mode.err") &
  run=$!
  wait_for "steps of 0.1 s" "$DIR/$mode.err"
  echo "$mode $(sockets)"
  echo "probe_$mode $(probe)"
  wait $run
done
kill $host
"#,
    );
    // By default DDS listens on every address of the caller's namespace (RustDDS binds the
    // wildcard address); isolated, nothing of the run is there, with or without privilege.
    let plain = common::field(&report, "plain");
    assert!(plain.contains("0.0.0.0:"), "{report}");
    assert_eq!(common::field(&report, "probe_plain"), "reached", "{report}");
    assert_eq!(common::field(&report, "probe_isolated"), "refused", "{report}");
    assert_eq!(common::field(&report, "isolated"), "", "{report}");
    let solo = metrics(&solo(1, &["--set", "sim_node.scenario.idm.rows=3000"]));
    assert_eq!(metrics(&common::json_file(&dir, "isolated.json")), solo, "{}", std::fs::read_to_string(dir.join("isolated.err")).unwrap_or_default());
    if std::process::Command::new("setpriv").arg("--version").output().is_ok() {
        assert_eq!(common::field(&report, "unprivileged"), "", "{report}");
        assert_eq!(common::field(&report, "probe_unprivileged"), "refused", "{report}");
        assert_eq!(
            metrics(&common::json_file(&dir, "unprivileged.json")),
            solo,
            "{}",
            std::fs::read_to_string(dir.join("unprivileged.err")).unwrap_or_default()
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_claim_on_a_domain_and_namespace_depends_on_no_temporary_folder_and_names_no_two_namespaces_alike() {
    // Before, the claim was a lock file under TMPDIR: two runs with different TMPDIRs both
    // started and collided, and `/a_b` and `/a/b` named the same file.
    let (report, dir) = script(
        "isolation_claim",
        r#"
export ROS_DOMAIN_ID=113
mkdir -p "$DIR/t1" "$DIR/t2"
TMPDIR="$DIR/t1" "$BIN/platoon" run --no-record --seed 1 --set sim_node.scenario.idm.rows=3000 --json > "$DIR/a.json" 2> "$DIR/a.err" &
a=$!
sleep 0.1
TMPDIR="$DIR/t2" "$BIN/platoon" run --no-record --seed 1 --set sim_node.scenario.idm.rows=3000 --json > "$DIR/b.json" 2> "$DIR/b.err" &
b=$!
wait $a; echo "a_exit $?"
wait $b; echo "b_exit $?"
echo "tmp_files $(ls -A "$DIR/t1" "$DIR/t2" | grep -vc ':$\|^$')"
"$BIN/platoon" run --no-record --seed 1 --namespace /a_b --set sim_node.scenario.idm.rows=3000 --json > "$DIR/ab.json" 2> "$DIR/ab.err" &
ab=$!
wait_for "DDS domain" "$DIR/ab.err"
"$BIN/platoon" run --no-record --seed 2 --namespace /a/b --json > "$DIR/a_b.json" 2> "$DIR/a_b.err"
echo "a_b_exit $?"
wait $ab; echo "ab_exit $?"
"#,
    );
    let err = |f: &str| std::fs::read_to_string(dir.join(f)).unwrap_or_default();
    let exits = [common::field(&report, "a_exit"), common::field(&report, "b_exit")];
    // One of the two took the domain; the other was refused at once and ran nothing.
    let (ran, refused) = if exits == ["0", "1"] { ("a", "b") } else { ("b", "a") };
    assert_eq!(exits.iter().filter(|e| **e == "0").count(), 1, "{report}\n{}\n{}", err("a.err"), err("b.err"));
    assert!(
        err(&format!("{refused}.err")).contains("ROS_DOMAIN_ID=113: another platoon run of this machine is in namespace /"),
        "{}",
        err(&format!("{refused}.err"))
    );
    assert_eq!(metrics(&common::json_file(&dir, &format!("{ran}.json"))), metrics(&solo(1, &["--set", "sim_node.scenario.idm.rows=3000"])));
    assert_eq!(common::field(&report, "tmp_files"), "0", "{report}");
    assert_eq!(common::field(&report, "a_b_exit"), "0", "{report}\n{}", err("a_b.err"));
    assert_eq!(common::field(&report, "ab_exit"), "0", "{report}\n{}", err("ab.err"));
    assert_eq!(metrics(&common::json_file(&dir, "a_b.json")), metrics(&solo(2, &[])));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn runs_started_together_with_default_recording_each_get_a_bag_of_their_own() {
    // Before, three runs (or recorders) started in the same second took the same default
    // name and two failed with "the bag exists already".
    let (report, dir) = script(
        "isolation_bag_names",
        r#"
cd "$DIR"
for s in 1 2 3; do "$BIN/platoon" run --seed $s --json > "$DIR/run$s.json" 2> "$DIR/run$s.err" & done
wait
for s in 1 2 3; do echo "bag$s $(grep -o '"bag":"[^"]*"' "$DIR/run$s.json")"; done
# A run refused before it starts leaves no bag behind.
"$BIN/platoon" run --set platoon_mpc_node.horizon=0 > /dev/null 2>&1
echo "refused_exit $?"
echo "bags $(ls bags | wc -l)"
# Three recorders without a name, started together.
pids=""
for s in 1 2 3; do "$BIN/platoon" bag record -a > /dev/null 2> "$DIR/rec$s.err" & pids="$pids $!"; done
sleep 2
kill -INT $pids
for p in $pids; do wait $p || echo "recorder failed"; done
echo "recorded $(ls bags | wc -l)"
"#,
    );
    let mut bags: Vec<&str> = (1..=3).map(|s| common::field(&report, &format!("bag{s}"))).collect();
    assert!(bags.iter().all(|b| b.starts_with("\"bag\":\"bags/run_")), "{report}");
    bags.sort();
    bags.dedup();
    assert_eq!(bags.len(), 3, "{report}");
    for s in 1..=3u32 {
        let bag = common::json_file(&dir, &format!("run{s}.json"))["bag"].as_str().unwrap().to_owned();
        assert_eq!(platoon_bag::Bag::open(&dir.join(&bag)).unwrap().decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap().len(), 295, "{bag}");
    }
    assert_eq!(common::field(&report, "refused_exit"), "1", "{report}");
    assert_eq!(common::field(&report, "bags"), "3", "{report}");
    assert!(!report.contains("recorder failed"), "{report}\n{}", std::fs::read_to_string(dir.join("rec1.err")).unwrap_or_default());
    assert_eq!(common::field(&report, "recorded"), "6", "{report}");
    std::fs::remove_dir_all(&dir).ok();
}
