//! The command line as a ROS 2 user expects it: `--help` on every binary, lines in the ROS 2
//! console format at the `--log-level` asked for, every run recorded unless told not to
//! (an existing bag never overwritten silently), and several controllers run side by side.

mod common;

use std::process::Command;

use serde_json::Value;

/// Every binary prints its usage and exits 0; the nodes list each parameter with its
/// default and unit. An invalid `ROS_DOMAIN_ID` does not matter: help touches no DDS.
#[test]
fn every_binary_has_help_with_its_parameters() {
    let nodes = [
        ("sim_node", "sim.tau_s (default [0.15])", "Unit: s."),
        ("platoon_mpc_node", "horizon (default 5)", "Range: [2, 200] steps."),
        ("residual_learner_node", "retrain_every_steps (default", "steps"),
        ("robot_bridge_node", "control_period_s (default", " s."),
        ("platoon_recorder", "output (default \"\")", "bags/run_"),
        ("zumo_emulator", "telemetry_period_s (default 0.02)", "Range: [0.005, 1] s."),
    ];
    for (bin, parameter, unit) in nodes {
        for flag in ["--help", "-h"] {
            let out = Command::new(common::bin(bin)).arg(flag).env("ROS_DOMAIN_ID", "999").output().unwrap();
            let text = String::from_utf8_lossy(&out.stdout);
            assert!(out.status.success(), "{bin} {flag}: {:?}\n{}", out.status, String::from_utf8_lossy(&out.stderr));
            assert!(text.contains("Usage:") && text.contains(parameter) && text.contains(unit), "{bin} {flag}:\n{text}");
        }
    }
    let out = Command::new(common::bin("packet_delay")).arg("--help").output().unwrap();
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("Usage: packet_delay DELAY_MS"));
    let out = Command::new(common::bin("platoon_mpc_node")).arg("--help").output().unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("--log-level"));
    // Anything else outside --ros-args is refused, not ignored.
    let out = Command::new(common::bin("sim_node")).arg("--bogus").env("ROS_DOMAIN_ID", "999").output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("unexpected argument `--bogus`"));
    for sub in [&["run"][..], &["bag", "play"], &["param", "dump"], &["tune"], &["paper-table"], &["road-table"]] {
        let out = Command::new(common::bin("platoon")).args(sub).arg("--help").output().unwrap();
        assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("Usage:"), "platoon {sub:?} --help");
    }
}

/// Over DDS, every node's line on standard error is `[LEVEL] [seconds.nanoseconds]
/// [logger]: message`; `--log-level warn` silences INFO everywhere but where a node's own
/// level says otherwise, on the console and on /rosout alike.
#[test]
fn logs_follow_the_ros2_console_format_and_level() {
    let script = r#"
"$BIN/platoon" run --no-record --controller perl --json > default.json 2> default.err || exit 41
"$BIN/platoon" run --no-record --controller perl --log-level warn --log-level platoon_mpc_node:=info --json > warn.json 2> warn.err || exit 42
cat default.err; echo ====; cat warn.err
"#;
    let dir = common::scratch("cli_logs");
    let out = common::isolated_script(90, &format!("cd {}\n{script}", common::quote(dir.to_str().unwrap())));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "exit {:?}\n{text}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr));
    let (default, warn) = text.split_once("====\n").unwrap();
    let line = regex::Regex::new(r"^\[(DEBUG|INFO|WARN|ERROR|FATAL)\] \[\d{10}\.\d{9}\] \[([a-z_.]+)\]: \S").unwrap();
    for l in default.lines().chain(warn.lines()) {
        assert!(line.is_match(l), "not in the ROS 2 console format: {l}");
        assert!(!l.contains(" { ") && !l.contains("Some(") && !l.contains("Sparse"), "Rust debug text: {l}");
    }
    let loggers = |text: &str, level: &str| -> Vec<String> {
        text.lines().filter_map(|l| line.captures(l)).filter(|c| &c[1] == level).map(|c| c[2].to_owned()).collect()
    };
    for node in ["sim_node", "platoon_mpc_node", "residual_learner_node"] {
        assert!(loggers(default, "INFO").iter().any(|n| n == node), "{node} logs INFO by default:\n{default}");
    }
    let info = loggers(warn, "INFO");
    assert!(info.iter().all(|n| n == "platoon_mpc_node" || n == "launch"), "{warn}");
    assert!(info.iter().any(|n| n == "platoon_mpc_node"), "{warn}");
    let rosout = |file: &str| -> Vec<String> {
        let v: Value = serde_json::from_str(&std::fs::read_to_string(dir.join(file)).unwrap()).unwrap();
        v["rosout"].as_array().unwrap().iter().map(|r| r["name"].as_str().unwrap().to_owned()).collect()
    };
    assert!(rosout("default.json").iter().any(|n| n == "sim_node"));
    assert!(!rosout("warn.json").iter().any(|n| n == "sim_node"), "sim_node's INFO stays off /rosout at warn");
    // The same run either way.
    let cae = |file: &str| serde_json::from_str::<Value>(&std::fs::read_to_string(dir.join(file)).unwrap()).unwrap()["cae_p"].clone();
    assert_eq!(cae("default.json"), cae("warn.json"));
    std::fs::remove_dir_all(&dir).ok();
}

/// `platoon run` records by default to bags/run_<date>_<time>.mcap and says so; an
/// existing bag is refused unless --overwrite; `--record` without a name takes the default;
/// --no-record writes nothing.
#[test]
fn runs_are_recorded_by_default_and_never_overwrite_a_bag() {
    let dir = common::scratch("cli_record");
    let platoon = |args: &[&str]| Command::new(common::bin("platoon")).current_dir(&dir).args(["run", "--in-process"]).args(args).output().unwrap();
    let bags = || -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(dir.join("bags")).map_or_else(|_| vec![], |d| d.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect());
        v.sort();
        v
    };
    let out = platoon(&[]);
    assert!(out.status.success());
    let recorded = String::from_utf8_lossy(&out.stdout).lines().find_map(|l| l.strip_prefix("recorded to ").map(str::to_owned)).unwrap();
    assert_eq!(bags().len(), 1);
    assert!(recorded.starts_with("bags/run_") && recorded.ends_with(".mcap") && recorded.ends_with(&bags()[0]), "{recorded}");
    let eval = Command::new(common::bin("platoon")).current_dir(&dir).args(["bag", "eval", &recorded, "--json"]).output().unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    // Later runs, within the same second or not, get names of their own.
    let (a, b) = (platoon(&["--record", "--json"]), platoon(&["--json"]));
    let name = |o: &std::process::Output| serde_json::from_slice::<Value>(&o.stdout).unwrap()["bag"].as_str().unwrap().to_owned();
    assert_ne!(name(&a), name(&b));
    assert_eq!(bags().len(), 3);

    assert!(platoon(&["--record", "bags/mine.mcap"]).status.success());
    let before = std::fs::read(dir.join("bags/mine.mcap")).unwrap();
    let again = platoon(&["--record", "bags/mine.mcap", "--seed", "2"]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("bags/mine.mcap: the bag exists already"), "{}", String::from_utf8_lossy(&again.stderr));
    assert_eq!(std::fs::read(dir.join("bags/mine.mcap")).unwrap(), before, "the refused run left the bag as it was");
    assert!(platoon(&["--record", "bags/mine.mcap", "--seed", "2", "--overwrite"]).status.success());
    assert_ne!(std::fs::read(dir.join("bags/mine.mcap")).unwrap(), before);

    let n = bags().len();
    let quiet = platoon(&["--no-record", "--json"]);
    assert!(quiet.status.success());
    assert_eq!(serde_json::from_slice::<Value>(&quiet.stdout).unwrap()["bag"], Value::Null);
    assert_eq!(bags().len(), n);
    assert!(!platoon(&["--no-record", "--record", "x.mcap"]).status.success());
    std::fs::remove_dir_all(&dir).ok();
}

/// Several controllers run one after the other give each the metrics of its own run, side
/// by side, and a bag each named after it.
#[test]
fn several_controllers_run_side_by_side() {
    let dir = common::scratch("cli_compare");
    let run = |args: &[&str]| -> Value {
        let out = Command::new(common::bin("platoon")).current_dir(&dir).args(["run", "--in-process", "--json"]).args(args).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let both = run(&["--controller", "physics,offset_free", "--record", "bags/cmp.mcap"]);
    let both = both.as_array().unwrap();
    assert_eq!(both.len(), 2);
    for (v, name) in both.iter().zip(["physics", "offset_free"]) {
        let alone = run(&["--controller", name, "--no-record"]);
        assert_eq!(v["controller"], name);
        assert_eq!(v["cae_p"], alone["cae_p"]);
        assert_eq!(v["per_vehicle"], alone["per_vehicle"]);
        assert_eq!(v["bag"], format!("bags/cmp_{name}.mcap"));
        assert!(dir.join(format!("bags/cmp_{name}.mcap")).exists());
    }
    assert!(both[1]["cae_p"].as_f64().unwrap() * 10.0 < both[0]["cae_p"].as_f64().unwrap(), "offset_free corrects the actuator error");
    let out = Command::new(common::bin("platoon"))
        .current_dir(&dir)
        .args(["run", "--in-process", "--no-record", "--controller", "physics,offset_free"])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.lines().any(|l| l.starts_with("offset_free against physics: CAE_p ") && l.contains("x lower")), "{table}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Options that cannot apply are refused, not ignored: DDS options of an in-process run,
/// seeds from 0, and a `--log-level` that is no level.
#[test]
fn options_that_cannot_apply_are_refused() {
    let refused = |args: &[&str], needle: &str| {
        let out = Command::new(common::bin("platoon")).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(needle), "platoon {args:?}: {err}");
    };
    refused(&["run", "--in-process", "--no-record", "--namespace", "/p1"], "concern DDS runs");
    refused(&["run", "--in-process", "--no-record", "--log-level", "warn"], "concern DDS runs");
    refused(&["run", "--no-record", "--log-level", "loud"], "--log-level `loud`");
    refused(&["paper-table", "--seeds", "0"], "0 is not in 1..");
    refused(&["tune", "params/tune/mpc_weights.yaml", "--shard", "4/3"], "expected K/N with 1 <= K <= N");
}
