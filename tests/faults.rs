//! Faults injected into running pipelines of separate node processes, each test in a
//! network namespace of its own (loopback) and bounded in time: a learner killed and
//! restarted mid-run, an MPC killed and restarted mid-run. What happened is read back from
//! the recorded bag.

mod common;

use std::path::Path;
use std::process::Command;

use platoon_bag::Bag;
use platoon_msgs::{DiagnosticArray, LearnerStatus, PlatoonCommand, PlatoonState, ResidualCorrection};

/// Runs `script` in `dir` (in a namespace, domain `domain`) and opens the bag it recorded.
fn run(domain: u16, dir: &Path, script: &str, logs: &[&str]) -> Bag {
    let out = common::isolated_script(domain, &format!("cd {}\n{script}", common::quote(dir.to_str().unwrap())));
    let logs: Vec<String> = logs.iter().map(|f| format!("== {f}\n{}", std::fs::read_to_string(dir.join(f)).unwrap_or_default())).collect();
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr), logs.join("\n"));
    Bag::open(&dir.join("run.mcap")).unwrap()
}

type Reports = (Vec<(u64, u8, String)>, std::collections::HashMap<String, String>);

/// `node`'s reports on `/diagnostics`: (step, level, message) of each, the step read from a
/// message "step K: ...", and every key-value it reported, the latest of each.
fn reports(bag: &Bag, node: &str) -> Reports {
    let mut reports = Vec::new();
    let mut values = std::collections::HashMap::new();
    for d in bag.decode::<DiagnosticArray>("/diagnostics").unwrap() {
        for s in d.status.iter().filter(|s| s.name == node) {
            let step = s.message.strip_prefix("step ").and_then(|m| m.split(':').next()).and_then(|k| k.parse().ok()).unwrap_or(u64::MAX);
            reports.push((step, s.level, s.message.clone()));
            values.extend(s.values.iter().map(|kv| (kv.key.clone(), kv.value.clone())));
        }
    }
    (reports, values)
}

/// The first report whose message contains `text`.
fn find(reports: &[(u64, u8, String)], text: &str) -> (u64, u8, String) {
    reports.iter().find(|r| r.2.contains(text)).unwrap_or_else(|| panic!("no `{text}` in {reports:?}")).clone()
}

/// Stops the background nodes with SIGINT, and with SIGKILL after 10 s if one hangs.
const STOP: &str = r#"
stop() {
    kill -INT "$@" 2>/dev/null
    ( sleep 10; kill -KILL "$@" 2>/dev/null ) >/dev/null 2>&1 &
    GUARD=$!
    wait "$@"
    kill $GUARD 2>/dev/null
}
"#;

#[test]
fn a_killed_learner_leaves_physics_control_and_a_restarted_one_rejoins_and_retrains() {
    let dir = common::scratch("faults_learner");
    // About 20000 lockstep steps (some 0.7 ms each over DDS): the kill and the restart land
    // mid-run, and more than 8192 steps follow the kill. A killed reader stays matched until
    // its participant lease ends (50 s) and RustDDS's reliable writers stop 8192 samples past
    // what it acknowledged: the simulator and the MPC wait there, then go on.
    let script = format!(
        r#"{STOP}
"$BIN/platoon_recorder" --ros-args -p output:=run.mcap -p use_sim_time:=true 2>recorder.log &
REC=$!
"$BIN/platoon_mpc_node" --ros-args -p horizon:=30 2>mpc.log &
MPC=$!
"$BIN/residual_learner_node" 2>learner1.log &
L1=$!
"$BIN/sim_node" --ros-args -p scenario.idm.rows:=20007 -p sim.preview_steps:=31 -p timing.wait_for_subscribers:=3 \
    -p residual.enabled:=true -p residual.timeout_s:=0.3 2>sim.log &
SIM=$!
sleep 2.5
kill -KILL $L1
sleep 2
"$BIN/residual_learner_node" 2>learner2.log &
L2=$!
timeout 150 sh -c "while kill -0 $SIM 2>/dev/null; do sleep 0.1; done"
wait $SIM; S=$?
stop $MPC $L2 $REC
exit $S
"#
    );
    let bag = run(84, &dir, &script, &["sim.log", "learner1.log", "learner2.log", "mpc.log"]);
    // The writer whose window filled first (the simulator's state or the MPC's command; the
    // other then had nothing new to send) waited for DDS to drop the killed reader, said so
    // and went on.
    let logs =
        [("sim.log", "platoon/state"), ("mpc.log", "platoon/physics_command")].map(|(log, topic)| (topic, std::fs::read_to_string(dir.join(log)).unwrap()));
    let waited: Vec<&str> =
        logs.iter().filter(|(topic, text)| text.contains(&format!("{topic}: a subscriber has stopped acknowledging"))).map(|l| l.0).collect();
    assert!(!waited.is_empty(), "no writer waited: {logs:?}");
    for (topic, text) in logs.iter().filter(|l| waited.contains(&l.0)) {
        assert!(text.contains(&format!("{topic}: publishing again after")), "{text}");
    }
    let (reports, counters) = reports(&bag, "/sim_node");
    let lost = find(&reports, "physics commands alone until the learner answers again");
    let back = find(&reports, "residuals are back");
    let done = find(&reports, "run complete");
    assert_eq!(lost.1, 1, "a warning: {lost:?}");
    assert!(lost.0 < back.0, "{reports:?}");
    // Every step from the loss to the return went without, but perhaps the last: the
    // residual that announced the restarted learner may have come in time for its step.
    assert!(counters["residuals_missing"].parse::<u64>().unwrap() >= back.0 - lost.0 - 1, "{counters:?} {reports:?}");
    assert_eq!(counters["commands_rejected"], "0");

    // Physics alone from the lost step until the learner was back: the states after those
    // steps carry no residual. Before and after, residuals were applied.
    let states = bag.decode::<PlatoonState>("/platoon/state").unwrap();
    // No step was lost to the wait: 20007 rows less a preview of 31 are 19976 steps.
    let steps: std::collections::BTreeSet<u64> = states.iter().map(|s| s.step).collect();
    assert!(steps.iter().copied().eq(0..19976), "{} distinct steps, last {:?}", steps.len(), steps.last());
    let residual_in = |s: &PlatoonState| s.vehicles.iter().any(|v| v.residual_mps != 0.0);
    assert!(states.iter().filter(|s| s.step > lost.0 && s.step <= back.0).all(|s| !residual_in(s)), "a residual was applied while the learner was gone");
    assert!(states.iter().any(|s| s.step < lost.0 && residual_in(s)), "no residual before the kill");
    assert!(states.iter().any(|s| s.step > back.0 && residual_in(s)), "no residual after the restart");
    assert!(done.2.contains("run complete"), "{done:?}");

    // The restarted learner trained models of its own: its versions start again at 1 (it
    // may train before the simulator hears its first residual, when its subscriptions are
    // matched before its publisher).
    let retrains: Vec<(u64, u64)> =
        bag.decode::<LearnerStatus>("/platoon/learner_status").unwrap().iter().filter(|s| s.accepted).map(|s| (s.step, s.model_version)).collect();
    assert!(retrains.iter().any(|&(k, v)| k > lost.0 && v == 1), "no retrain after the restart: {retrains:?}");
    let residuals = bag.decode::<ResidualCorrection>("/platoon/residual").unwrap();
    assert!(residuals.iter().any(|r| r.step > back.0 && r.model_version >= 1), "the restarted learner's model was not used");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_killed_mpc_makes_the_vehicles_hold_then_slow_down_and_a_restarted_one_takes_over() {
    let dir = common::scratch("faults_mpc");
    // Real time: 100 steps of 0.1 s (10 s); the MPC is away from about 3 s to 6.5 s.
    let script = format!(
        r#"{STOP}
"$BIN/platoon_recorder" --ros-args -p output:=run.mcap -p use_sim_time:=true 2>recorder.log &
REC=$!
"$BIN/platoon_mpc_node" 2>mpc1.log &
M1=$!
"$BIN/sim_node" --ros-args -p timing.mode:=real_time -p sim.steps:=100 \
    -p timing.wait_for_subscribers:=2 -p timing.command_hold_s:=0.5 -p timing.stop_decel_mps2:=2.0 2>sim.log &
SIM=$!
sleep 3
kill -KILL $M1
sleep 3.5
"$BIN/platoon_mpc_node" 2>mpc2.log &
M2=$!
timeout 60 sh -c "while kill -0 $SIM 2>/dev/null; do sleep 0.1; done"
wait $SIM; S=$?
stop $M2 $REC
exit $S
"#
    );
    let bag = run(85, &dir, &script, &["sim.log", "mpc1.log", "mpc2.log", "recorder.log"]);
    let (reports, counters) = reports(&bag, "/sim_node");
    let hold = find(&reports, "no command: holding the last one");
    let slow = find(&reports, "ramping every follower's command down");
    let back = find(&reports, "commands are back");
    assert!(hold.0 < slow.0 && slow.0 < back.0 && (hold.1, slow.1, back.1) == (1, 1, 0), "{reports:?}");
    // 0.5 s of hold at 0.1 s per step.
    assert_eq!(slow.0 - hold.0, 5, "{reports:?}");
    assert!(counters["slowing_steps"].parse::<u64>().unwrap() >= back.0 - slow.0 - 1, "{counters:?}");

    let states = bag.decode::<PlatoonState>("/platoon/state").unwrap();
    let at = |k: u64| states.iter().find(|s| s.step == k).unwrap_or_else(|| panic!("no state {k}"));
    // Held: the command of the step before the loss, unchanged.
    let last = at(hold.0).vehicles.iter().map(|v| v.applied_command_mps).collect::<Vec<_>>();
    for k in hold.0 + 1..=slow.0 {
        assert_eq!(at(k).vehicles.iter().map(|v| v.applied_command_mps).collect::<Vec<_>>(), last, "step {k} holds");
    }
    // Slowing: every follower's held command ramped down at 2 m/s^2, so the speeds fall
    // whatever the actuator error; the platoon stays in order (no vehicle reaches the one
    // ahead).
    for k in slow.0..back.0 {
        let missing_s = (k - hold.0 + 1) as f64 * 0.1;
        for (held, v) in last.iter().zip(&at(k + 1).vehicles) {
            assert!((v.applied_command_mps - (held - 2.0 * (missing_s - 0.5)).max(0.0)).abs() < 1e-9, "step {k}: {v:?}");
        }
    }
    // The plant answers a command through a lag of about tau / dt steps (1.5 s here): the
    // speeds come down, by less than the commands.
    for (start, end) in at(slow.0).vehicles.iter().zip(&at(back.0).vehicles) {
        assert!(
            end.speed_mps < start.speed_mps - 0.5,
            "follower {} from {} to {} m/s without a controller {reports:?}",
            start.id,
            start.speed_mps,
            end.speed_mps
        );
    }
    for s in &states {
        assert!(s.vehicles.windows(2).all(|w| w[0].position_m > w[1].position_m), "step {}: vehicles out of order", s.step);
    }
    // The restarted MPC commands again to the end.
    let commands = bag.decode::<PlatoonCommand>("/platoon/physics_command").unwrap();
    assert!(commands.iter().any(|c| c.step > back.0), "no command after the restart");
    assert!(reports.iter().any(|r| r.2.contains("run complete: 100 steps")), "{reports:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn hostile_messages_on_every_input_topic_are_refused_counted_and_never_reach_a_command() {
    use platoon_bag::{BagWriter, RecordedQos};
    let dir = common::scratch("faults_hostile");
    // Well-formed inputs from an in-process run of the built-in scenario.
    let config = platoon::config::RunConfig::default();
    let params = config.resolve().unwrap();
    let sim = params.sim().unwrap();
    let scenario = sim.scenario().clone();
    let preview = params.sim.sim.preview_steps;
    let record = platoon::pipeline::run(sim, params.mpc().unwrap(), None).unwrap();
    let state = |k: usize| record.states[k].clone();
    let reference = |k: usize| scenario.reference(k as u64, preview, record.states[k].header.clone());
    let qos = RecordedQos::of(&node_runtime::TopicKind::Data.qos());

    // The MPC's inputs: steps 5-10 corrupt, step 11 twice, then step 3 again (stale).
    let mut bag = BagWriter::create(&dir.join("mpc_in.mcap"), platoon_bag::WriterOptions { chunk_size_bytes: 1 << 16, ..Default::default() }).unwrap();
    let mut t = 0u64;
    let mut put = |bag: &mut BagWriter, s: &PlatoonState, r: &platoon_msgs::PlatoonReference| {
        t += 20_000_000;
        bag.write("/platoon/reference", qos, r, t).unwrap();
        bag.write("/platoon/state", qos, s, t + 1).unwrap();
    };
    for k in 0..30 {
        let (mut s, mut r) = (state(k), reference(k));
        match k {
            5 => s.vehicles[0].position_m = f64::NAN,
            6 => s.vehicles[1].speed_mps = f64::INFINITY,
            7 => s.vehicles[2].acceleration_mps2 = 1e300,
            8 => drop(s.vehicles.pop()),
            9 => r.followers[0].speed_mps[1] = f64::NAN,
            10 => r.dt_s = -0.1,
            _ => {}
        }
        put(&mut bag, &s, &r);
        if k == 11 {
            put(&mut bag, &s, &r);
        }
        if k == 20 {
            put(&mut bag, &state(3), &reference(3));
        }
    }
    bag.finish().unwrap();

    // The learner's inputs: the run's states and commands; commands 5-7 corrupt, state 8's
    // measurements not finite.
    let mut bag = BagWriter::create(&dir.join("learner_in.mcap"), platoon_bag::WriterOptions { chunk_size_bytes: 1 << 16, ..Default::default() }).unwrap();
    for (k, (s, solution)) in record.states.iter().zip(&record.solutions).enumerate().take(60) {
        let mut s = s.clone();
        let mut c = solution.to_msg(s.header.clone());
        match k {
            5 => c.speed_command_mps[0] = f64::NAN,
            6 => drop(c.speed_command_mps.pop()),
            7 => c.speed_command_mps[1] = f64::NEG_INFINITY,
            8 => s.vehicles.iter_mut().for_each(|v| v.actuator_speed_mps = f64::NAN),
            _ => {}
        }
        let t = (k as u64 + 1) * 20_000_000;
        bag.write("/platoon/state", qos, &s, t).unwrap();
        bag.write("/platoon/physics_command", qos, &c, t + 1).unwrap();
    }
    bag.finish().unwrap();

    let script = format!(
        r#"{STOP}
"$BIN/platoon_recorder" --ros-args -p output:=mpc_out.mcap -p "topics:=[/platoon/physics_command, /diagnostics]" 2>recorder1.log &
REC=$!
"$BIN/platoon_mpc_node" 2>mpc.log &
MPC=$!
sleep 1
"$BIN/platoon" bag play mpc_in.mcap --wait-for-subscribers 20 2>play1.log || exit 31
sleep 1
stop $MPC
stop $REC
"$BIN/platoon_recorder" --ros-args -p output:=learner_out.mcap -p "topics:=[/platoon/residual, /diagnostics]" 2>recorder2.log &
REC=$!
"$BIN/residual_learner_node" 2>learner.log &
LEARNER=$!
sleep 1
"$BIN/platoon" bag play learner_in.mcap --wait-for-subscribers 20 2>play2.log || exit 32
sleep 1
stop $LEARNER
stop $REC
"#
    );
    let logs = ["mpc.log", "learner.log", "play1.log", "play2.log", "recorder1.log", "recorder2.log"];
    let out = common::isolated_script(86, &format!("cd {}\n{script}", common::quote(dir.to_str().unwrap())));
    let text: Vec<String> = logs.iter().map(|f| format!("== {f}\n{}", std::fs::read_to_string(dir.join(f)).unwrap_or_default())).collect();
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr), text.join("\n"));

    // The MPC answered exactly the sound steps (11 twice), with finite commands within the
    // speed limits, and counted the rest.
    let bag = Bag::open(&dir.join("mpc_out.mcap")).unwrap();
    let commands = bag.decode::<PlatoonCommand>("/platoon/physics_command").unwrap();
    let steps: Vec<u64> = commands.iter().map(|c| c.step).collect();
    let want: Vec<u64> = (0..5).chain([11]).chain(11..30).collect();
    assert_eq!(steps, want, "{}", text.join("\n"));
    let limits = platoon_control::mpc::MpcParams::default();
    assert!(commands.iter().flat_map(|c| &c.speed_command_mps).all(|v| (limits.speed_min_mps..=limits.speed_max_mps).contains(v)));
    let (mpc_reports, values) = reports(&bag, "/platoon_mpc_node");
    let messages: Vec<&String> = mpc_reports.iter().map(|r| &r.2).collect();
    assert_eq!(values.get("invalid_inputs").map(String::as_str), Some("6"), "{messages:?}");
    assert_eq!(values.get("out_of_order").map(String::as_str), Some("1"), "{messages:?}");
    for needle in [
        "contains NaN",
        "contains inf",
        "1e300 (beyond ±1e3)",
        "state has 3 vehicles, reference 4 followers",
        "dt_s = -0.1",
        "step 3: refused, older than step",
    ] {
        assert!(messages.iter().any(|m| m.contains(needle)), "no `{needle}` in {messages:?}");
    }

    // The learner answered every step but the three with a bad command, always finite and
    // within its bound.
    let bag = Bag::open(&dir.join("learner_out.mcap")).unwrap();
    let residuals = bag.decode::<ResidualCorrection>("/platoon/residual").unwrap();
    let steps: Vec<u64> = residuals.iter().map(|r| r.step).collect();
    assert_eq!(steps, (0..60).filter(|k| !(5..=7).contains(k)).collect::<Vec<u64>>(), "{}", text.join("\n"));
    let bound = platoon_control::learner::LearnerParams::default().residual_bound_mps;
    assert!(residuals.iter().flat_map(|r| &r.residual_mps).all(|r| r.is_finite() && r.abs() <= bound));
    assert!(residuals.iter().any(|r| r.model_version > 0), "the learner trained despite the bad inputs");
    let (learner_reports, _) = reports(&bag, "/residual_learner_node");
    let messages: Vec<&String> = learner_reports.iter().map(|r| &r.2).collect();
    assert_eq!(messages.iter().filter(|m| m.contains("physics command does not fit the state")).count(), 3, "{messages:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn hostile_commands_and_residuals_are_refused_by_the_simulator_which_applies_the_sound_ones() {
    use platoon_bag::{BagWriter, RecordedQos};
    let dir = common::scratch("faults_hostile_sim");
    let qos = RecordedQos::of(&node_runtime::TopicKind::Data.qos());
    let followers = 4;
    // For each of 3 steps: four corrupt commands, two corrupt residuals, then a sound
    // residual and a sound command, 50 ms apart.
    let mut bag = BagWriter::create(&dir.join("sim_in.mcap"), platoon_bag::WriterOptions { chunk_size_bytes: 1 << 16, ..Default::default() }).unwrap();
    let mut t = 0u64;
    for step in 0..3u64 {
        let command = |speeds: Vec<f64>| PlatoonCommand { step, speed_command_mps: speeds, ..Default::default() };
        let residual = |r: Vec<f64>| ResidualCorrection { step, residual_mps: r, ..Default::default() };
        let mut next = || {
            t += 50_000_000;
            t
        };
        for speeds in [vec![f64::NAN; followers], vec![20.0; followers - 1], vec![f64::INFINITY; followers], vec![1e300; followers]] {
            bag.write("/platoon/physics_command", qos, &command(speeds), next()).unwrap();
        }
        for r in [vec![f64::NAN; followers], vec![0.5; followers + 1]] {
            bag.write("/platoon/residual", qos, &residual(r), next()).unwrap();
        }
        bag.write("/platoon/residual", qos, &residual(vec![0.5; followers]), next()).unwrap();
        bag.write("/platoon/physics_command", qos, &command(vec![20.0; followers]), next()).unwrap();
    }
    bag.finish().unwrap();
    let script = format!(
        r#"{STOP}
"$BIN/platoon_recorder" --ros-args -p output:=run.mcap -p "topics:=[/platoon/state, /diagnostics]" 2>recorder.log &
REC=$!
"$BIN/sim_node" --ros-args -p sim.steps:=3 -p residual.enabled:=true -p timing.wait_for_subscribers:=1 2>sim.log &
SIM=$!
"$BIN/platoon" bag play sim_in.mcap --wait-for-subscribers 20 2>play.log || exit 31
timeout 30 sh -c "while kill -0 $SIM 2>/dev/null; do sleep 0.1; done"
wait $SIM || exit 32
stop $REC
"#
    );
    let bag = run(92, &dir, &script, &["sim.log", "play.log", "recorder.log"]);
    let (reports, counters) = reports(&bag, "/sim_node");
    assert!(reports.iter().any(|r| r.2.contains("run complete: 3 steps")), "{reports:?}");
    assert_eq!(counters["commands_rejected"], "12", "{counters:?}");
    assert_eq!(counters["residuals_rejected"], "6", "{counters:?}");
    // Steps 0 and 1 were applied with the sound command plus the sound residual.
    let states = bag.decode::<PlatoonState>("/platoon/state").unwrap();
    for s in states.iter().filter(|s| s.step > 0) {
        assert!(s.vehicles.iter().all(|v| v.applied_command_mps == 20.5 && v.residual_mps == 0.5), "{s:?}");
    }
    assert_eq!(states.iter().filter(|s| s.step > 0).count(), 2);
    std::fs::remove_dir_all(&dir).ok();
}

/// A recorder killed with SIGKILL mid-run. Reading reliably, it used to hold the run's
/// reliable writers back once 8192 of their messages were unacknowledged, until its
/// participant lease ran out: a 32 s stall with residuals missed, which changed the run.
/// It reads best effort: the run goes on at its own pace, its metrics are those of the
/// same run in one process, and the recording it lost fails the run.
#[test]
fn a_recorder_killed_mid_run_holds_nothing_back_and_changes_nothing() {
    recorder_killed_mid_run(107, "", 14000);
}

/// The same under DDS Security, where a best-effort reader loses what comes before it has
/// the writer's keys: the plant sends its held first step again until the recorder has it.
/// Reading reliably there, the killed recorder stalled the run as above.
#[test]
fn a_recorder_killed_mid_run_of_a_secured_platoon_holds_nothing_back_and_changes_nothing() {
    recorder_killed_mid_run(131, " --secure", 6000);
}

/// `platoon run` of PERL on `rows` rows of the built-in scenario with `extra` arguments, its
/// recorder killed once the run steps, in ROS domain `domain`.
fn recorder_killed_mid_run(domain: u16, extra: &str, rows: usize) {
    let dir = common::scratch(&format!("recorder-killed-{domain}"));
    let set = format!("--controller perl --set sim_node.scenario.idm.rows={rows} --json");
    let script = format!(
        r#"cd {dir}
"$BIN/platoon" run {set}{extra} --record run.mcap > dds.json 2> dds.err &
L=$!
{WAIT_FOR}
wait_for "retrain of step" dds.err
sleep 1
pkill -KILL -P $L -x platoon_recorde || exit 31
wait $L
echo $? > dds.exit
"#,
        dir = common::quote(dir.to_str().unwrap()),
        WAIT_FOR = common::WAIT_FOR,
    );
    let out = common::isolated_script(domain, &script);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let err = std::fs::read_to_string(dir.join("dds.err")).unwrap();
    assert_eq!(std::fs::read_to_string(dir.join("dds.exit")).unwrap().trim(), "1", "{err}");
    assert!(err.contains("recording is incomplete: platoon_recorder exited during the run"), "{err}");
    assert!(!err.contains("stopped acknowledging") && !err.contains("no residual within"), "{err}");
    let alone = Command::new(common::bin("platoon")).args(["run", "--in-process", "--no-record"]).args(set.split(' ')).output().unwrap();
    assert!(alone.status.success(), "{}", String::from_utf8_lossy(&alone.stderr));
    // The metrics and retrains as the run in one process reports them (timings and the bag aside).
    let report = |json: &[u8]| -> serde_json::Map<String, serde_json::Value> {
        let mut v: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(json).unwrap();
        for r in v["retrains"].as_array_mut().unwrap() {
            r.as_object_mut().unwrap().remove("train_time_s");
        }
        v
    };
    let (alone, dds) = (report(&alone.stdout), report(&std::fs::read(dir.join("dds.json")).unwrap()));
    assert_eq!(dds["steps"], rows - 6);
    for (key, value) in alone.iter().filter(|(k, _)| !["mode", "wall_time_s", "solve_time_median_s", "solve_time_p99_s", "bag"].contains(&k.as_str())) {
        assert_eq!(&dds[key], value, "{key}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
