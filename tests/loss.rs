//! Packet loss and delay inside a network namespace the test makes: every UDP packet into
//! loopback dropped with probability 10% or 30% (nft), or held a fixed time (an iptables
//! NFQUEUE rule and `packet_delay`; the kernel here has no netem). Lockstep runs complete with
//! exactly the metrics of the clean run, reliable delivery resending what was lost, and the
//! simulator counts the resent states; real-time runs complete too, counting the steps whose
//! command or residual came late or not at all.

mod common;

use std::process::Command;

use serde_json::Value;

/// `platoon run args` in a namespace dropping `percent`% of UDP packets; the run's JSON and
/// the number of packets dropped. `None` without root or nft.
fn lossy_run(domain: u16, percent: u32, args: &[&str]) -> Option<(Value, u64)> {
    if !common::can_unshare() || Command::new("nft").arg("--version").output().is_err() {
        common::skip("no root or no nft, so no packet loss in a namespace");
        return None;
    }
    let args: Vec<String> = args.iter().map(|a| common::quote(a)).collect();
    let script = format!(
        r#"nft add table inet loss || exit 41
nft add chain inet loss in '{{ type filter hook input priority 0; }}' || exit 42
nft add rule inet loss in meta l4proto udp numgen random mod 100 lt {percent} counter drop || exit 43
"$BIN/platoon" run --no-record --json {} || exit 44
nft list ruleset >&2
"#,
        args.join(" ")
    );
    let out = common::isolated_script(domain, &script);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}\n{err}", out.status.code());
    let dropped = err.split("counter packets ").nth(1).and_then(|r| r.split_whitespace().next()).and_then(|n| n.parse().ok()).unwrap_or(0);
    Some((serde_json::from_slice(&out.stdout).unwrap(), dropped))
}

const METRICS: [&str; 8] = ["steps", "cae_p", "cae_v", "max_e_p", "max_e_v", "mse_p", "mse_v", "per_vehicle"];

#[test]
fn lockstep_runs_lose_nothing_at_10_and_30_percent_packet_loss() {
    let args = ["--controller", "perl", "--set", "sim_node.sim.steps=60", "--set", "sim_node.timing.linger_s=5"];
    let mut alone = vec!["run", "--no-record", "--json", "--in-process"];
    alone.extend(&args[..4]);
    let lossless: Value = serde_json::from_slice(&Command::new(common::bin("platoon")).args(&alone).output().unwrap().stdout).unwrap();
    let runs: Vec<_> = std::thread::scope(|s| {
        let h: Vec<_> = [(89, 10), (90, 30)].map(|(d, p)| s.spawn(move || (p, lossy_run(d, p, &args)))).into();
        h.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (percent, run) in runs {
        let Some((run, dropped)) = run else { return };
        assert!(dropped > 0, "{percent}%: nothing dropped");
        for key in METRICS {
            assert_eq!(run[key], lossless[key], "{percent}%: {key}");
        }
        let d = &run["sim_diagnostics"];
        eprintln!("{percent}% loss: {dropped} packets dropped; {d}");
        assert_eq!(d["commands_rejected"], "0", "{percent}%: {d}");
        assert_eq!(d["residuals_missing"], "0", "{percent}%: {d}");
        assert!(d["state_resends"].as_str().unwrap().parse::<u64>().is_ok(), "{percent}%: the final report came through: {d}");
    }
}

#[test]
fn a_real_time_run_completes_at_30_percent_packet_loss_and_counts_what_came_late() {
    let args =
        ["--controller", "physics", "--set", "sim_node.timing.mode=\"real_time\"", "--set", "sim_node.sim.steps=60", "--set", "sim_node.timing.linger_s=5"];
    let Some((run, dropped)) = lossy_run(91, 30, &args) else { return };
    assert!(dropped > 0);
    let d = &run["sim_diagnostics"];
    eprintln!("real time, 30% loss: {dropped} packets dropped; {d}");
    let count = |k: &str| d[k].as_str().unwrap_or_else(|| panic!("{k} missing: {d}")).parse::<u64>().unwrap();
    // Every step was applied, with a command or, where none came in time, with the held one.
    assert_eq!(run["steps"], 60);
    assert!(count("commands_missing") + count("commands_received") >= 60, "{d}");
    assert!(count("commands_missing") > 0 || count("commands_late") > 0, "30% loss and nothing late: {d}");
    assert!(run["cae_p"].as_f64().unwrap().is_finite());
}

/// `platoon run args` in a namespace where every UDP packet into loopback is held `ms`
/// milliseconds (NFQUEUE and `packet_delay`). `None` without root or iptables.
fn delayed_run(domain: u16, ms: u32, args: &[&str]) -> Option<Value> {
    if !common::can_unshare() || Command::new("iptables").arg("--version").output().is_err() {
        common::skip("no root or no iptables, so no packet delay in a namespace");
        return None;
    }
    let args: Vec<String> = args.iter().map(|a| common::quote(a)).collect();
    let script = format!(
        r#""$BIN/packet_delay" {ms} &
DELAY=$!
iptables -A INPUT -i lo -p udp -j NFQUEUE --queue-num 0 || exit 41
"$BIN/platoon" run --no-record --json {}
STATUS=$?
kill $DELAY
exit $STATUS
"#,
        args.join(" ")
    );
    let out = common::isolated_script(domain, &script);
    assert!(out.status.success(), "exit {:?}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr));
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

#[test]
fn a_20_ms_delay_slows_lockstep_runs_without_changing_them_and_makes_real_time_commands_late() {
    let args = ["--controller", "perl", "--set", "sim_node.sim.steps=60"];
    let lossless: Value = serde_json::from_slice(
        &Command::new(common::bin("platoon")).args(["run", "--no-record", "--json", "--in-process"]).args(args).output().unwrap().stdout,
    )
    .unwrap();
    let Some(run) = delayed_run(93, 20, &args) else { return };
    for key in METRICS {
        assert_eq!(run[key], lossless[key], "{key}");
    }
    // A step is three hops (state to the controllers, command to the learner and the
    // simulator, residual to the simulator), each held 20 ms.
    let d = &run["sim_diagnostics"];
    let p50: f64 = d["step_time_p50_ms"].as_str().unwrap().parse().unwrap();
    assert!(p50 >= 50.0, "a median step of {p50} ms under a 20 ms delay: {d}");
    eprintln!("20 ms delay, lockstep: {d}");

    // In real time, 0.1 s steps: a 40 ms delay puts the state and the command of a step 80 ms
    // apart and the residual later still; the simulator counts what misses its step.
    let rt = ["--controller", "perl", "--set", "sim_node.timing.mode=\"real_time\"", "--set", "sim_node.sim.steps=60"];
    let Some(run) = delayed_run(94, 40, &rt) else { return };
    let d = &run["sim_diagnostics"];
    eprintln!("40 ms delay, real time: {d}");
    assert_eq!(run["steps"], 60);
    let count = |k: &str| d[k].as_str().unwrap().parse::<u64>().unwrap();
    assert!(count("residuals_missing") > 0 || count("commands_late") > 0, "a 40 ms delay and nothing late: {d}");
}
