//! The launcher leaves nothing behind. SIGINT or SIGTERM to `platoon run` stops the run
//! within seconds: every node is stopped, the bag is closed, the metrics of the steps run
//! are printed marked partial, and the exit code is 130 or 143; after SIGKILL the nodes go
//! too (the parent-death signal). `timeout` leaves nothing running. In robot runs the
//! launcher watches the emulator: one that cannot listen fails the run at once with its
//! reason, and the ports of the `--emulator` file are the ones the bridge connects to.

mod common;

/// Shell functions for the scripts below: `left` prints the node processes of this ROS
/// domain still running (after `settle`, which waits up to 10 s for them to go).
const HELPERS: &str = r#"
left() {
  for p in /proc/[0-9]*; do
    c=$(cat $p/comm 2>/dev/null) || continue
    case $c in
      platoon|sim_node|platoon_mpc_nod|residual_learne|platoon_recorde|robot_bridge_no|zumo_emulator)
        tr '\0' '\n' < $p/environ 2>/dev/null | grep -qx "ROS_DOMAIN_ID=$ROS_DOMAIN_ID" && echo "$c";;
    esac
  done
}
settle() {
  for i in $(seq 100); do [ -z "$(left)" ] && return; sleep 0.1; done
}
"#;

/// Runs `script` (after [`HELPERS`]) in its own network namespace and domain, with `$DIR`
/// a scratch folder; returns its stdout and the folder.
fn script(domain: u16, name: &str, script: &str) -> (String, std::path::PathBuf) {
    let dir = common::scratch(name);
    let out = common::isolated_script(domain, &format!("DIR={}\n{HELPERS}\n{}\n{script}", common::quote(dir.to_str().unwrap()), common::WAIT_FOR));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    (stdout, dir)
}

/// A long simulated run (20000 steps of PERL, recorded) stopped by `signal` once it steps.
fn stop_a_run_with(domain: u16, signal: &str) -> (String, std::path::PathBuf) {
    let body = format!(
        r#"
"$BIN/platoon" run --controller perl --set sim_node.scenario.idm.rows=20000 --record "$DIR/run.mcap" > "$DIR/out" 2> "$DIR/err" &
launcher=$!
wait_for "steps of 0.1 s" "$DIR/err"
sleep 1
echo "nodes $(left | grep -v '^platoon$' | sort | tr '\n' ' ')"
kill -{signal} $launcher
wait $launcher
echo "exit $?"
settle
echo "left $(left | tr '\n' ' ')"
"#
    );
    script(domain, &format!("lifecycle_{signal}"), &body)
}

#[test]
fn sigint_and_sigterm_stop_the_run_close_the_bag_and_print_partial_metrics() {
    for (domain, signal, code) in [(100, "INT", "130"), (101, "TERM", "143")] {
        let (report, dir) = stop_a_run_with(domain, signal);
        let err = std::fs::read_to_string(dir.join("err")).unwrap_or_default();
        assert_eq!(common::field(&report, "nodes"), "platoon_mpc_nod platoon_recorde residual_learne sim_node", "{report}");
        assert_eq!(common::field(&report, "exit"), code, "{report}\n{err}");
        assert_eq!(common::field(&report, "left"), "", "SIG{signal} left nodes running: {report}");
        // Partial metrics, marked, over the steps run; the bag holds exactly those steps.
        let out = std::fs::read_to_string(dir.join("out")).unwrap();
        let line = out.lines().find(|l| l.starts_with("partial run: stopped by SIG")).unwrap_or_else(|| panic!("{out}\n{err}"));
        assert!(line.contains(&format!("SIG{signal}")), "{line}");
        let steps: usize = line.split(" after ").nth(1).and_then(|s| s.split(' ').next()).and_then(|n| n.parse().ok()).unwrap();
        assert!(steps > 0 && steps < 20000, "{line}");
        let eval = std::process::Command::new(common::bin("platoon")).args(["bag", "eval", "--json"]).arg(dir.join("run.mcap")).output().unwrap();
        assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
        let e: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
        let bag = if e.is_array() { e[0].clone() } else { e };
        assert_eq!(bag["steps"].as_u64(), Some(steps as u64), "{bag}");
        assert!(bag["finding"].is_null(), "the bag was not closed: {bag}");
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[test]
fn after_sigkill_the_nodes_go_too_and_timeout_leaves_nothing_running() {
    let (report, dir) = stop_a_run_with(102, "KILL");
    assert_eq!(common::field(&report, "exit"), "137", "{report}");
    assert_eq!(common::field(&report, "left"), "", "SIGKILL left nodes running: {report}");
    // The recorder, told by the parent-death signal, closed the bag.
    let eval = std::process::Command::new(common::bin("platoon")).args(["bag", "eval"]).arg(dir.join("run.mcap")).output().unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    std::fs::remove_dir_all(&dir).ok();

    let (report, dir) = script(
        103,
        "lifecycle_timeout",
        r#"
timeout 3 "$BIN/platoon" run --no-record --set sim_node.scenario.idm.rows=20000 > "$DIR/out" 2> "$DIR/err"
echo "exit $?"
settle
echo "left $(left | tr '\n' ' ')"
"#,
    );
    assert_eq!(common::field(&report, "exit"), "124", "{report}");
    assert_eq!(common::field(&report, "left"), "", "timeout left nodes running: {report}");
    assert!(std::fs::read_to_string(dir.join("out")).unwrap().contains("partial run: stopped by SIGTERM"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn robot_runs_use_the_emulators_ports_fail_at_once_when_it_cannot_listen_and_stop_whole() {
    let robots = common::repo().join("params");
    let params = format!(
        "--plant robots --params {} --params {}",
        common::quote(robots.join("robots_platoon.yaml").to_str().unwrap()),
        common::quote(robots.join("robots_single.yaml").to_str().unwrap())
    );
    let emulator = std::fs::read_to_string(robots.join("emulator/ring_1_robot.yaml")).unwrap();
    assert!(emulator.contains("port: 47001"));
    let body = format!(
        r#"
cat > "$DIR/other_port.yaml" <<'YAML'
{}
YAML
# The robot's port taken by something else: the run fails at once, saying why.
python3 -c "import socket,time; s=socket.socket(); s.bind(('127.0.0.1',47001)); s.listen(); time.sleep(30)" &
squatter=$!
sleep 0.5
start=$(date +%s%N)
"$BIN/platoon" run --no-record {params} --emulator "$DIR/other_port.yaml" --set robot_bridge_node.reference.laps=0.2 > /dev/null 2> "$DIR/busy"
echo "busy_exit $?"
echo "busy_ms $(( ($(date +%s%N) - start) / 1000000 ))"
kill $squatter
# On a port of its own, the bridge finds it; the bridge's own addresses say 47001.
sed -i 's/47001/47101/' "$DIR/other_port.yaml"
"$BIN/platoon" run --no-record {params} --emulator "$DIR/other_port.yaml" --set robot_bridge_node.reference.laps=0.2 --json > "$DIR/short.json" 2> "$DIR/short.err"
echo "short_exit $?"
# A long run stopped by SIGINT: the bridge and the emulator stop with the rest.
"$BIN/platoon" run --no-record {params} --controller perl --emulator "$DIR/other_port.yaml" > "$DIR/out" 2> "$DIR/err" &
launcher=$!
wait_for "robots connected" "$DIR/err"
sleep 1
echo "nodes $(left | grep -v '^platoon$' | sort | tr '\n' ' ')"
kill -INT $launcher
wait $launcher
echo "exit $?"
settle
echo "left $(left | tr '\n' ' ')"
"#,
        emulator.trim_end()
    );
    let (report, dir) = script(104, "lifecycle_robots", &body);
    let busy = std::fs::read_to_string(dir.join("busy")).unwrap();
    assert_eq!(common::field(&report, "busy_exit"), "1", "{report}\n{busy}");
    assert!(busy.contains("cannot listen on 127.0.0.1:47001") && busy.contains("Address already in use"), "{busy}");
    let busy_ms: u64 = common::field(&report, "busy_ms").parse().unwrap();
    assert!(busy_ms < 10_000, "the run went on for {busy_ms} ms against the port's squatter");
    let short_err = std::fs::read_to_string(dir.join("short.err")).unwrap();
    assert_eq!(common::field(&report, "short_exit"), "0", "{report}\n{short_err}");
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("short.json")).unwrap()).unwrap();
    assert!(m["steps"].as_u64().unwrap() > 10, "{m}");
    assert!(short_err.contains("listening on 127.0.0.1:47101") && short_err.contains("connection from"), "{short_err}");
    assert_eq!(common::field(&report, "nodes"), "platoon_mpc_nod residual_learne robot_bridge_no zumo_emulator", "{report}");
    assert_eq!(common::field(&report, "exit"), "130", "{report}");
    assert_eq!(common::field(&report, "left"), "", "SIGINT left robot-run nodes running: {report}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_sigint_at_once_stops_a_launcher_started_in_the_background() {
    // A script's background job starts with SIGINT ignored; before, one sent within the
    // launcher's first 0.05 s was lost and the run went on to exit 0.
    let (report, _dir) = script(
        104,
        "lifecycle_early",
        r#"
for i in 1 2 3; do
  "$BIN/platoon" run --no-record --set sim_node.scenario.idm.rows=3000 > /dev/null 2>&1 &
  launcher=$!
  kill -INT $launcher
  wait $launcher
  echo "exit$i $?"
done
settle
echo "left $(left | tr '\n' ' ')"
"#,
    );
    for i in 1..=3 {
        assert_eq!(common::field(&report, &format!("exit{i}")), "130", "{report}");
    }
    assert_eq!(common::field(&report, "left"), "", "{report}");
}
