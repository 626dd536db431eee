//! Parameters: the documentation is generated from the code (each node's JSON Schema, its
//! parameter file with every default and the README's tables match what `platoon param
//! generate` makes, and a stale copy is caught), and a parameter set on a running node
//! takes effect at a defined step.

mod common;

use std::process::Command;

#[test]
fn schemas_default_files_and_readme_tables_match_the_code() {
    let repo = common::repo();
    let out = Command::new(common::bin("platoon")).args(["param", "generate", "--check", "--repo", repo.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    // A copy whose README table and schema are out of date is refused, naming both files.
    let copy = std::env::temp_dir().join(format!("platoon-params-drift-{}", std::process::id()));
    std::fs::remove_dir_all(&copy).ok();
    std::fs::create_dir_all(copy.join("params/schema")).unwrap();
    for entry in std::fs::read_dir(repo.join("params/schema")).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, copy.join("params/schema").join(path.file_name().unwrap())).unwrap();
    }
    for entry in std::fs::read_dir(repo.join("params")).unwrap() {
        let path = entry.unwrap().path();
        if path.to_string_lossy().ends_with(".param.yaml") {
            std::fs::copy(&path, copy.join("params").join(path.file_name().unwrap())).unwrap();
        }
    }
    let readme = std::fs::read_to_string(repo.join("README.md")).unwrap();
    std::fs::write(copy.join("README.md"), readme.replacen("| `horizon` | `5` |", "| `horizon` | `6` |", 1)).unwrap();
    let schema = copy.join("params/schema/residual_learner_node.schema.json");
    let text = std::fs::read_to_string(&schema).unwrap();
    std::fs::write(&schema, text.replacen("\"maximum\": 100000", "\"maximum\": 99999", 1)).unwrap();
    let out = Command::new(common::bin("platoon")).args(["param", "generate", "--check", "--repo", copy.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success(), "{text}");
    assert!(text.contains("README.md") && text.contains("residual_learner_node.schema.json"), "{text}");
    assert_eq!(text.lines().count(), 2, "{text}");
    // Generating repairs it.
    let out = Command::new(common::bin("platoon")).args(["param", "generate", "--repo", copy.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success());
    let out = Command::new(common::bin("platoon")).args(["param", "generate", "--check", "--repo", copy.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    std::fs::remove_dir_all(&copy).ok();
}

/// A weight changed through `set_parameters` while the platoon runs over DDS: the MPC
/// takes it from a defined step on. Before that step every command equals a run without the
/// change, bit for bit; from it on they differ. A value out of range is refused with the
/// key and the range, and changes nothing.
#[test]
fn a_weight_set_mid_run_changes_the_commands_from_a_defined_step() {
    let set = |name: &str, value: &str, timeout: u32| format!("\"$BIN/platoon\" param set /platoon_mpc_node {name} {value} --timeout {timeout}");
    // A horizon the simulator's 31-entry reference cannot serve is refused too.
    let refusals = [
        (set("weights.speed", "10000000.0", 10), vec!["refused weights.speed", "weights.speed = 10000000.0", "[0, 1e6]"]),
        (set("horizon", "40", 10), vec!["refused horizon", "horizon = 40 needs 41 reference entries", "carries 31"]),
    ];
    // An integer for a double parameter is sent as a double by `platoon param set`.
    weight_set_mid_run("platoon", &refusals, &set("weights.speed", "20", 20), |script| Some(common::isolated_script(77, script)));
}

/// The same change from rclpy's parameter client (ROS 2 Kilted, Fast DDS), in a namespace
/// with multicast so that Fast DDS discovers our nodes as on a LAN.
#[test]
fn a_weight_set_mid_run_by_rclpy_changes_the_commands_from_a_defined_step() {
    let python = std::env::var("PLATOON_PYTHON").unwrap_or_else(|_| common::repo().join(".venv/bin/python").display().to_string());
    let client = common::repo().join("tests/ros2_peer/set_parameter.py");
    let set = |value: &str, timeout: u32| {
        format!("{} {} /platoon_mpc_node weights.speed {value} --timeout {timeout}", common::quote(&python), common::quote(client.to_str().unwrap()))
    };
    let refusals = [(set("10000000.0", 10), vec!["refused weights.speed", "weights.speed = 10000000.0", "[0, 1e6]"])];
    weight_set_mid_run("rclpy", &refusals, &set("20.0", 20), |script| common::isolated_lan_script(79, script));
}

/// A long lockstep run in which each refusal's command is refused (its error naming the
/// needles) and then `accept` sets weights.speed to 20, mid-run, against the same run
/// unchanged: the commands are equal up to the logged step and differ from it, and only the
/// accepted change is announced.
fn weight_set_mid_run(name: &str, refusals: &[(String, Vec<&str>)], accept: &str, isolated: impl Fn(&str) -> Option<std::process::Output>) {
    let dir = std::env::temp_dir().join(format!("platoon-live-params-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (changed, baseline) = (dir.join("changed.mcap"), dir.join("baseline.mcap"));
    // 20000 steps of the IDM scenario take over 10 s in lockstep over DDS (about 0.7 ms per
    // step, the exchange of messages more than the solve), so the change lands mid-run even
    // after the refusals, each of which first discovers the node.
    let run = "\"$BIN/platoon\" run --set sim_node.scenario.idm.rows=20007 --set platoon_mpc_node.horizon=30";
    let script = format!(
        r#"
{run} --record {changed} >/dev/null &
RUN=$!
sleep 1.5
{refuse}
{accept} || exit 22
wait $RUN || exit 23
{run} --record {baseline} >/dev/null || exit 24
cat refused.txt >&2
"#,
        refuse = refusals.iter().map(|(cmd, _)| format!("{cmd} 2>>refused.txt && exit 21")).collect::<Vec<_>>().join("\n"),
        changed = common::quote(changed.to_str().unwrap()),
        baseline = common::quote(baseline.to_str().unwrap()),
    );
    let Some(out) = isolated(&format!("cd {}\n{script}", common::quote(dir.to_str().unwrap()))) else { return };
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}\n{err}", out.status.code());
    for needle in refusals.iter().flat_map(|(_, needles)| needles) {
        assert!(err.contains(needle), "`{needle}` missing: {err}");
    }

    let commands = |path: &std::path::Path| -> Vec<Vec<f64>> {
        let bag = platoon_bag::Bag::open(path).unwrap();
        bag.decode::<platoon_msgs::PlatoonCommand>("/platoon/physics_command").unwrap().into_iter().map(|c| c.speed_command_mps).collect()
    };
    let logs = platoon_bag::Bag::open(&changed).unwrap().decode::<platoon_msgs::Log>("/rosout").unwrap();
    let from: usize = logs
        .iter()
        .filter(|l| l.name == "platoon_mpc_node")
        .find_map(|l| l.msg.strip_prefix("new parameters from step ").and_then(|k| k.parse().ok()))
        .unwrap_or_else(|| panic!("no change logged: {:?}", logs.iter().map(|l| &l.msg).collect::<Vec<_>>()));
    let (a, b) = (commands(&changed), commands(&baseline));
    assert_eq!(a.len(), b.len());
    assert!(from > 0 && from + 10 < a.len(), "changed at step {from} of {}", a.len());
    assert!(a[..from] == b[..from], "the commands before step {from} are those of the unchanged run");
    assert!(a[from..from + 10].iter().zip(&b[from..from + 10]).all(|(x, y)| x != y), "from step {from} the new weight acts");
    // Only the accepted change was logged, and announced on /parameter_events.
    assert_eq!(logs.iter().filter(|l| l.msg.starts_with("new parameters")).count(), 1);
    let events = platoon_bag::Bag::open(&changed).unwrap().decode::<platoon_msgs::ParameterEvent>("/parameter_events").unwrap();
    let changes: Vec<(String, u8, f64)> = events
        .iter()
        .filter(|e| e.node == "/platoon_mpc_node")
        .flat_map(|e| e.changed_parameters.iter().map(|p| (p.name.clone(), p.value.r#type, p.value.double_value)))
        .collect();
    assert_eq!(changes, [("weights.speed".to_owned(), 3, 20.0)], "{events:?}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The `ros2 param` verbs on a running node: `dump` writes a parameter file that loads back
/// to the parameters the node was started with, `get` prints one value with its type (or
/// alone), `list` prints YAML values, and `load` applies what the node accepts and names
/// what it refuses, failing then.
#[test]
fn param_get_list_dump_and_load_work_on_a_running_node() {
    let dir = common::scratch("param_verbs");
    std::fs::write(dir.join("load.yaml"), "/platoon_mpc_node:\n  ros__parameters:\n    weights:\n      speed: 20\n      position: -1.0\n").unwrap();
    // In real time, 200 steps of 0.1 s: the run outlasts the six verbs (each first discovers
    // the node) however fast the steps are computed.
    let script = format!(
        r#"cd {dir}
"$BIN/platoon" run --no-record --set sim_node.timing.mode=real_time --set sim_node.scenario.idm.rows=231 --set platoon_mpc_node.horizon=30 --set platoon_mpc_node.weights.position=0.25 > run.out 2> run.err &
RUN=$!
"$BIN/platoon" param dump /platoon_mpc_node > dump.yaml || exit 31
"$BIN/platoon" param get /platoon_mpc_node horizon > get.txt || exit 32
"$BIN/platoon" param get /platoon_mpc_node weights.position --hide-type >> get.txt || exit 33
"$BIN/platoon" param get /platoon_mpc_node no.such.parameter 2> missing.err && exit 34
"$BIN/platoon" param list /sim_node > list.txt || exit 35
"$BIN/platoon" param load /platoon_mpc_node load.yaml > load.out 2> load.err && exit 36
wait $RUN || exit 37
"#,
        dir = common::quote(dir.to_str().unwrap())
    );
    let out = common::isolated_script(89, &script);
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr), read("run.err"));

    let mut set = node_runtime::ParamSet::default();
    set.add_file(&dir.join("dump.yaml"), "/platoon_mpc_node").unwrap();
    let dumped: platoon_control::mpc::MpcParams = set.resolve("/platoon_mpc_node", node_runtime::node::RUNTIME_KEYS).unwrap();
    let mut started = platoon_control::mpc::MpcParams { horizon: 30, ..Default::default() };
    started.weights.position = 0.25;
    assert_eq!(dumped, started, "{}", read("dump.yaml"));
    assert!(read("dump.yaml").starts_with("/platoon_mpc_node:\n  ros__parameters:\n"), "{}", read("dump.yaml"));

    assert_eq!(read("get.txt"), "Integer value is: 30\n0.25\n");
    assert!(read("missing.err").contains("no parameter `no.such.parameter`"), "{}", read("missing.err"));
    let list = read("list.txt");
    assert!(list.lines().any(|l| l == "scenario.idm.rows: 231") && list.lines().any(|l| l == "timing.mode: \"real_time\""), "{list}");
    assert!(!list.contains("Double(") && !list.contains("Integer("), "{list}");

    let load = read("load.out");
    assert!(load.contains("Set parameter weights.speed successful"), "{load}");
    assert!(load.contains("Set parameter weights.position failed: parameter weights.position = -1.0 is out of range: [0, 1e6]"), "{load}");
    assert!(read("load.err").contains("refused 1 of 2 parameters"), "{}", read("load.err"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A live change is checked exactly as a value at start, sizes included, and the node
/// answers at once: a weight under which the forced backend cannot solve the platoon's
/// problem, an array of 100001 entries and a string of a megabyte are refused with their
/// reasons, and the run goes on, every step solved. Before, the first was accepted and every later step failed,
/// and the others kept the parameter service from answering for seconds.
#[test]
fn live_changes_that_cannot_work_or_are_too_large_are_refused_and_the_run_goes_on() {
    let dir = common::scratch("param_refused");
    std::fs::write(
        dir.join("backend.yaml"),
        "/platoon_mpc_node:\n  ros__parameters:\n    solver:\n      backend: active_set\n    weights:\n      control_change: 0.0\n",
    )
    .unwrap();
    let taus: Vec<String> = (0..100_001).map(|_| "0.5".to_owned()).collect();
    std::fs::write(dir.join("taus.yaml"), format!("/platoon_mpc_node:\n  ros__parameters:\n    tau_s: [{}]\n", taus.join(", "))).unwrap();
    std::fs::write(dir.join("string.yaml"), format!("/platoon_mpc_node:\n  ros__parameters:\n    solver:\n      backend: \"{}\"\n", "x".repeat(1 << 20)))
        .unwrap();
    // In real time, 150 steps of 0.1 s: the run outlasts the three loads.
    let script = format!(
        r#"cd {dir}
"$BIN/platoon" run --no-record --json --set sim_node.timing.mode=real_time --set sim_node.scenario.idm.rows=156 > run.json 2> run.err &
RUN=$!
# Once the MPC has solved a state, it knows the platoon a change must solve.
for i in $(seq 300); do grep -q "QP solved by" run.err && break; sleep 0.1; done
for f in backend taus string; do
  "$BIN/platoon" param load /platoon_mpc_node $f.yaml > $f.out 2> $f.err
  echo "$f $?" >> exits.txt
done
wait $RUN || exit 37
"#,
        dir = common::quote(dir.to_str().unwrap())
    );
    let out = common::isolated_script(115, &script);
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr), read("run.err"));
    assert_eq!(read("exits.txt"), "backend 1\ntaus 1\nstring 1\n", "{}{}{}", read("backend.err"), read("taus.err"), read("string.err"));
    // As `ros2 param load`, one parameter at a time: the backend alone is accepted (it
    // applies with the run's weights), the weight that would make it inapplicable is not.
    assert!(read("backend.out").contains("Set parameter solver.backend successful"), "{}", read("backend.out"));
    assert!(
        read("backend.out")
            .contains("Set parameter weights.control_change failed: parameter solver.backend = active_set is out of range: auto or clarabel here"),
        "{}",
        read("backend.out")
    );
    assert!(read("taus.out").contains("100001 entries, above the limit of 10000"), "{}", read("taus.out"));
    assert!(read("string.out").contains("a string of 1048576 bytes, above the limit of 4096"), "{}", read("string.out"));
    // Every step was solved.
    let run: serde_json::Value = serde_json::from_str(&read("run.json")).unwrap_or_else(|e| panic!("{e}: {}", read("run.err")));
    assert_eq!(run["steps"], 150);
    assert!(!read("run.err").contains("no command"), "{}", read("run.err"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A `/**` section gives each node the parameters it declares, as in ROS 2 (before: a key
/// of the MPC's was refused for the simulator), and a key that no node of the run declares
/// is refused, naming file and line.
#[test]
fn a_wildcard_section_gives_each_node_what_it_declares() {
    let dir = common::scratch("param_wildcard");
    std::fs::write(dir.join("all.yaml"), "/**:\n  ros__parameters:\n    horizon: 6\n    sim:\n      seed: 3\n").unwrap();
    std::fs::write(dir.join("typo.yaml"), "/**:\n  ros__parameters:\n    horizon: 6\n    horizont: 6\n").unwrap();
    let script = format!(
        r#"cd {dir}
"$BIN/platoon" run --no-record --json --params all.yaml > dds.json 2> dds.err || exit 31
"$BIN/platoon" run --no-record --json --in-process --params all.yaml > inproc.json 2> inproc.err || exit 32
"$BIN/platoon" run --no-record --in-process --params typo.yaml > /dev/null 2> typo.err && exit 33
exit 0
"#,
        dir = common::quote(dir.to_str().unwrap())
    );
    let out = common::isolated_script(116, &script);
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), read("dds.err"), read("inproc.err"));
    assert!(read("dds.err").contains("[platoon_mpc_node]: horizon 6,"), "{}", read("dds.err"));
    let (dds, inproc): (serde_json::Value, serde_json::Value) =
        (serde_json::from_str(&read("dds.json")).unwrap(), serde_json::from_str(&read("inproc.json")).unwrap());
    assert_eq!(dds["cae_p"], inproc["cae_p"]);
    // The seed of the simulator's noise came from the file too: not the default run.
    let default: serde_json::Value = serde_json::from_slice(
        &Command::new(common::bin("platoon"))
            .args(["run", "--no-record", "--json", "--in-process", "--set", "platoon_mpc_node.horizon=6"])
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    assert_ne!(inproc["cae_p"], default["cae_p"]);
    assert!(read("typo.err").contains("typo.yaml:4: parameter `horizont` is declared by no node of the run"), "{}", read("typo.err"));
    std::fs::remove_dir_all(&dir).ok();
}
