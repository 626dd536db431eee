//! DDS Security, the SROS2 way: a keystore made by `platoon security`, a run secured with
//! it (`platoon run --secure KEYSTORE`) or with a keystore of its own (`--secure`), and what
//! is kept out. Every test runs in a network namespace of its own, where a raw socket on
//! the loopback interface sees every packet the run sends.

mod common;

use serde_json::Value;

fn text(dir: &std::path::Path, file: &str) -> String {
    std::fs::read_to_string(dir.join(file)).unwrap_or_default()
}

/// The metrics of a run.
fn metrics(m: &Value) -> Vec<Value> {
    ["cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v", "min_gap_m", "collisions", "steps"].iter().map(|k| m[k].clone()).collect()
}

/// A capture of every frame on `lo` into FILE until SIGTERM (a raw AF_PACKET socket);
/// FILE.ready appears once it listens.
const SNIFF: &str = r#"
import signal, socket, sys
s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(3))
s.bind(("lo", 0))
out = open(sys.argv[1], "wb")
def stop(*_):
    out.close()
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
open(sys.argv[1] + ".ready", "w").write("ready\n")
while True:
    out.write(s.recv(65536))
"#;

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

#[test]
fn a_secured_run_gives_the_metrics_of_an_open_one_and_nothing_outside_its_keystore_sees_or_drives_it() {
    if !common::can_unshare() {
        common::skip("not root, so no network namespace to capture in");
        return;
    }
    let (report, dir) = common::scratch_script(
        "security_run",
        117,
        &format!(
            r#"
cat > "$DIR/sniff.py" <<'EOF'
{SNIFF}
EOF
sniff() {{ python3 "$DIR/sniff.py" "$1" & SNIFFER=$!; wait_for ready "$1.ready"; }}
"$BIN/platoon" security create-keystore "$DIR/ks" > /dev/null || exit 1
"$BIN/platoon" security create-enclaves "$DIR/ks" > /dev/null || exit 1

sniff "$DIR/open.cap"
"$BIN/platoon" run --seed 4 --record "$DIR/open.mcap" --json > "$DIR/open.json" 2> "$DIR/open.err" || exit 2
kill -TERM $SNIFFER; wait $SNIFFER

"$BIN/platoon" run --seed 3 --set sim_node.scenario.idm.rows=3000 --secure "$DIR/ks" --record "$DIR/secure.mcap" --json > "$DIR/secure.json" 2> "$DIR/secure.err" &
run=$!
wait_for "steps of 0.1 s" "$DIR/secure.err"
# Intruders: a bag played and a recorder without identity, and a node with a valid
# identity that may not publish commands.
"$BIN/platoon" bag play "$DIR/open.mcap" --topics /platoon/physics_command /platoon/state --loop --rate 10 --wait-for-subscribers 0 > /dev/null 2>&1 &
play=$!
"$BIN/platoon" bag record -a -o "$DIR/stranger.mcap" > /dev/null 2>&1 &
stranger=$!
# The learner with its own identity, remapped to publish its output as the commands. It
# is refused within a second; the starts that hung for good here (twice, one in a hundred)
# were RustDDS's deadlock at start (RELIABILITY.md, "Locks taken in opposite orders").
ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce ROS_SECURITY_KEYSTORE="$DIR/ks" \
    timeout 60 "$BIN/residual_learner_node" --ros-args -r platoon/residual:=platoon/physics_command > /dev/null 2> "$DIR/learner.err"
echo "learner_exit $?"
wait $run
echo "secure_exit $?"
kill -INT $play $stranger; wait $play $stranger

# The open run again, secured with a keystore of its own, captured.
TMPDIR="$DIR/tmp"; mkdir "$TMPDIR"; export TMPDIR
sniff "$DIR/own.cap"
"$BIN/platoon" run --seed 4 --secure --record "$DIR/own.mcap" --json > "$DIR/own.json" 2> "$DIR/own.err"
echo "own_exit $?"
kill -TERM $SNIFFER; wait $SNIFFER
echo "left_in_tmp $(ls "$TMPDIR" | wc -l)"
"$BIN/platoon" run --seed 3 --set sim_node.scenario.idm.rows=3000 --in-process --no-record --json > "$DIR/long.json" || exit 3
"#
        ),
    );
    let secure_err = text(&dir, "secure.err");
    assert_eq!(common::field(&report, "secure_exit"), "0", "{report}\n{secure_err}");
    assert!(secure_err.contains("[sim_node]: DDS Security: enclave /platoon/sim_node of keystore"), "{secure_err}");

    // Secured, the run is the run: the same metrics as in one process, nothing refused
    // (nothing from outside ever reached a node), and with a keystore of its own too.
    let secure = common::json_file(&dir, "secure.json");
    assert_eq!(metrics(&secure), metrics(&common::json_file(&dir, "long.json")), "the secured run differs");
    assert_eq!(secure["foreign_messages"], serde_json::json!({}), "{}", secure["foreign_messages"]);
    assert_eq!(secure["sim_diagnostics"]["foreign_messages"], "0", "{}", secure["sim_diagnostics"]);
    assert_eq!(common::field(&report, "own_exit"), "0", "{report}\n{}", text(&dir, "own.err"));
    assert_eq!(metrics(&common::json_file(&dir, "own.json")), metrics(&common::json_file(&dir, "open.json")), "--secure changed the run");
    assert_eq!(common::field(&report, "left_in_tmp"), "0", "the run's own keystore was left behind");

    // An identity without the grant for commands is refused the writer.
    assert_ne!(common::field(&report, "learner_exit"), "0", "{report}");
    let learner = text(&dir, "learner.err");
    assert!(learner.contains("Not allowed to create a DataWriter to topic rt/platoon/physics_command"), "{learner}");
    // The recorder without an identity got no state of the run, only the bag played in
    // the open.
    let payloads = |bag: &str| -> Vec<Vec<u8>> {
        let Ok(bag) = platoon_bag::Bag::open(&dir.join(bag)) else { return Vec::new() };
        let Some(channel) = bag.channel_of("/platoon/state") else { return Vec::new() };
        let mut states: Vec<Vec<u8>> = bag.messages.into_iter().filter(|m| m.channel == channel).map(|m| m.data).collect();
        // A secured plant sends its held first step again until the recorder has it.
        states.dedup();
        states
    };
    let run_states = payloads("secure.mcap");
    assert_eq!(Some(run_states.len() as u64), secure["steps"].as_u64(), "the run's own recorder");
    // The simulator's `/clock` reaches the secured recorder, which logs at simulation time
    // as the open one does, and records no `/clock` of its own (a participant's second
    // reader of it would keep the clock from everyone). A log time is the time of reception:
    // the first steps may come before the first `/clock`, and a lockstep run takes a step in
    // under a millisecond, so a recorder a few tens of milliseconds behind on its states
    // (two CPUs, three tests at once) logs them 100 steps late (measured: 16.9 s). Within
    // 60 s, then: the wall clock would be 56 years off.
    let bag = platoon_bag::Bag::open(&dir.join("secure.mcap")).unwrap();
    let channel = bag.channel_of("/platoon/state").unwrap();
    let states = bag.decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
    let (step_ns, bound_ns) = (100_000_000, 60_000_000_000);
    let log_times = bag.messages.iter().filter(|m| m.channel == channel).map(|m| m.log_time_ns as i64);
    let off: Vec<(u64, i64)> =
        states.iter().zip(log_times).filter(|(s, t)| s.step >= 5 && (t - s.step as i64 * step_ns).abs() > bound_ns).map(|(s, t)| (s.step, t)).collect();
    assert!(off.is_empty(), "{} states logged away from their step's simulation time, first {:?}", off.len(), off.first());
    assert!(bag.channel_of("/clock").is_none());
    assert!(secure_err.contains("not recording /clock under DDS Security"), "{secure_err}");
    let (stranger, played) = (payloads("stranger.mcap"), payloads("open.mcap"));
    assert!(!stranger.is_empty(), "the recorder without identity did not even get the bag played in the open");
    // (The first states of both runs are the same: the noise has not acted yet.)
    assert!(stranger.iter().all(|s| played.contains(s)), "the recorder without identity got states of the secured run");

    // On the wire: the open run shows its types and its states' bytes, the same run
    // secured neither.
    let own_states = payloads("own.mcap");
    assert_eq!(own_states, payloads("open.mcap"), "the states of the run secured and open");
    // The end of a state: vehicles' positions and speeds, no time stamp.
    let markers: Vec<&[u8]> = [10, 100, 200].iter().map(|&i| &own_states[i][own_states[i].len() - 24..]).collect();
    let (open, secured) = (std::fs::read(dir.join("open.cap")).unwrap(), std::fs::read(dir.join("own.cap")).unwrap());
    assert!(contains(&open, b"PlatoonState_") && markers.iter().all(|m| contains(&open, m)), "the capture missed the open run");
    assert!(secured.len() > 100_000, "{} bytes captured of the secured run", secured.len());
    assert!(!contains(&secured, b"PlatoonState_"), "the secured run's discovery is readable");
    assert!(!markers.iter().any(|m| contains(&secured, m)), "a state of the secured run is readable on the wire");
    std::fs::remove_dir_all(&dir).ok();
}

/// A secured participant of another CA stalls a run's own handshakes (RustDDS 0.15.1,
/// RELIABILITY.md "Handshakes that stall"): a run that chooses its domain leaves one where
/// such a participant is, and a run pinned there says so. Open participants do not count:
/// they are refused at once and start no handshake.
#[test]
fn a_secured_run_leaves_a_domain_with_a_participant_of_another_ca_and_says_so_where_it_is_pinned() {
    if !common::can_unshare() {
        common::skip("not root, so no network namespace whose domain 0 is this test's own");
        return;
    }
    let (report, dir) = common::scratch_script(
        "security_stranger",
        0,
        r#"
"$BIN/platoon" security create-keystore "$DIR/ks" > /dev/null || exit 1
"$BIN/platoon" security create-enclaves "$DIR/ks" > /dev/null || exit 1
"$BIN/platoon" security create-keystore "$DIR/other" > /dev/null || exit 1
"$BIN/platoon" security create-enclaves "$DIR/other" > /dev/null || exit 1
ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce ROS_SECURITY_KEYSTORE="$DIR/other"     "$BIN/platoon" bag record -a -o "$DIR/stranger.mcap" > /dev/null 2> "$DIR/stranger.err" &
stranger=$!
"$BIN/platoon" bag record -a -o "$DIR/open.mcap" > /dev/null 2> "$DIR/open.err" &
open=$!
wait_for "recording to" "$DIR/stranger.err"
wait_for "recording to" "$DIR/open.err"
env -u ROS_DOMAIN_ID "$BIN/platoon" run --secure "$DIR/ks" --set sim_node.scenario.idm.rows=300 --no-record > /dev/null 2> "$DIR/unset.err"
echo "unset_exit $?"
"$BIN/platoon" run --secure "$DIR/ks" --no-record > /dev/null 2> "$DIR/pinned.err" &
pinned=$!
wait_for "outside this run" "$DIR/pinned.err"
kill -INT $pinned; wait $pinned
echo "pinned_exit $?"
kill -INT $stranger $open; wait $stranger $open
"#,
    );
    let unset = text(&dir, "unset.err");
    assert_eq!(common::field(&report, "unset_exit"), "0", "{report}\n{unset}");
    assert!(unset.contains("domain 0 has 1 participant(s) with DDS Security outside this run"), "{unset}");
    assert!(unset.contains("DDS domain 1, namespace /"), "{unset}");
    let pinned = text(&dir, "pinned.err");
    assert!(pinned.contains("ROS_DOMAIN_ID=0: 1 participant(s) with DDS Security outside this run"), "{pinned}");
    assert!(pinned.contains("leave ROS_DOMAIN_ID unset"), "{pinned}");
    assert_eq!(common::field(&report, "pinned_exit"), "130", "{report}\n{pinned}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_expired_certificate_another_cas_certificate_and_altered_permissions_are_refused_by_name() {
    let (report, dir) = common::scratch_script(
        "security_refused",
        118,
        r#"
"$BIN/platoon" security create-keystore "$DIR/ks" > /dev/null || exit 1
"$BIN/platoon" security create-enclaves "$DIR/ks" > /dev/null || exit 1
"$BIN/platoon" security create-keystore "$DIR/other" > /dev/null || exit 1
"$BIN/platoon" security create-enclave "$DIR/other" /platoon/sim_node > /dev/null || exit 1
for k in expired foreign altered; do cp -r "$DIR/ks" "$DIR/$k"; done
rm -r "$DIR/expired/enclaves/platoon/sim_node"
"$BIN/platoon" security create-enclave "$DIR/expired" /platoon/sim_node --valid-days 0 > /dev/null || exit 1
cp "$DIR/other/enclaves/platoon/sim_node/cert.pem" "$DIR/other/enclaves/platoon/sim_node/key.pem" "$DIR/foreign/enclaves/platoon/sim_node/"
sed -i 's#<topic>rt/platoon/residual</topic>#<topic>rt/platoon/state</topic>#' "$DIR/altered/enclaves/platoon/sim_node/permissions.p7s"
sleep 1
for k in expired foreign altered; do
    "$BIN/platoon" run --secure "$DIR/$k" --no-record > /dev/null 2> "$DIR/$k.err"
    echo "${k}_exit $?"
done
# A node started alone, enforced, on the altered enclave, and on one that is not there.
ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce ROS_SECURITY_KEYSTORE="$DIR/altered" "$BIN/sim_node" 2> "$DIR/node.err"
echo "node_exit $?"
ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce ROS_SECURITY_KEYSTORE="$DIR/ks" "$BIN/sim_node" --ros-args --enclave /platoon/nobody 2> "$DIR/missing.err"
echo "missing_exit $?"
"$BIN/platoon" security create-enclave "$DIR/ks" /platoon/intruder 2> "$DIR/unknown.err"
echo "unknown_exit $?"
"#,
    );
    let expect = |key: &str, file: &str, lines: &[&str]| {
        assert_ne!(common::field(&report, key), "0", "{report}");
        let err = text(&dir, file);
        assert!(lines.iter().all(|l| err.contains(l)), "{file} should say {lines:?}:\n{err}");
    };
    expect("expired_exit", "expired.err", &["DDS Security refuses", "enclaves/platoon/sim_node/cert.pem: the certificate expired on"]);
    expect("foreign_exit", "foreign.err", &["sim_node/cert.pem: the certificate is not signed by identity_ca.cert.pem"]);
    expect("altered_exit", "altered.err", &["sim_node/permissions.p7s: its signature does not verify against the permissions CA"]);
    expect("node_exit", "node.err", &["sim_node/permissions.p7s: its signature does not verify"]);
    expect("missing_exit", "missing.err", &["enclaves/platoon/nobody/cert.pem: missing: no enclave /platoon/nobody"]);
    expect("unknown_exit", "unknown.err", &["no node of the platoon has the enclave `/platoon/intruder`"]);
    std::fs::remove_dir_all(&dir).ok();
}
