//! Bags: a run recorded with `platoon run --record` is a bag that the ROS 2 Python readers
//! `mcap-ros2-support` and `rosbags` decode completely, with the values of the run; it
//! evaluates to the metrics the run printed, replays to the learner's own residuals, plots;
//! record -> play -> record keeps every message byte for byte; a killed recorder leaves its
//! completed chunks readable; a full disk stops the recording, not the run.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use common::{isolated, isolated_script, quote};
use platoon_bag::Bag;
use serde_json::Value;

fn platoon(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(common::bin("platoon")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// Publish time (the header stamp) and bytes of every message, per topic, in file order.
fn messages_by_topic(path: &Path) -> BTreeMap<String, Vec<(u64, Vec<u8>)>> {
    let bag = Bag::open(path).unwrap();
    let mut out: BTreeMap<String, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
    for m in &bag.messages {
        out.entry(bag.channels[m.channel].topic.clone()).or_default().push((m.publish_time_ns, m.data.clone()));
    }
    out
}

#[test]
fn a_recorded_run_decodes_with_both_python_readers() {
    let dir = common::scratch("decode");
    let bag = dir.join("run.mcap");
    let args = ["run", "--controller", "perl", "--set", "sim_node.sim.steps=30", "--record", bag.to_str().unwrap(), "--json"];
    let out = isolated(71, &common::bin("platoon"), &args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(run["recorded"]["/platoon/state"], 30, "{}", run["recorded"]);
    let platoon_bin = common::bin("platoon");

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
        assert ch.metadata["topic_type_hash"].startswith("RIHS01_") and len(ch.metadata["topic_type_hash"]) == 71, ch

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
# The first model comes from the retrain at step 5 (Cth) and is used from step 6.
assert [r.model_version for r in residuals][:6] == [0] * 6 and residuals[-1].model_version >= 1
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
    let out = Command::new(common::python()).args(["-c", script, bag.to_str().unwrap()]).output().expect("python from scripts/test's .venv");
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    // `platoon bag info` reads the same counts back from the bag's summary.
    let out = Command::new(&platoon_bin).args(["bag", "info", bag.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    // Log times are the recorder's /clock at reception: 30 steps of 0.1 s span 2.9 s.
    let duration: f64 = text.lines().find_map(|l| l.strip_prefix("Duration:")).and_then(|d| d.trim().trim_end_matches(" s").parse().ok()).unwrap();
    assert!((2.8..=3.0).contains(&duration), "{text}");
    let kib = std::fs::metadata(&bag).unwrap().len() as f64 / 1024.0;
    assert_eq!(common::field(&text, "Bag size:"), format!("{kib:.1} KiB"), "{text}");
    assert_eq!(common::field(&text, "Storage id:"), "mcap");
    assert_eq!(common::field(&text, "Compression:"), "zstd", "the recorder compresses its chunks with zstd");
    // Sim-time bags start at the epoch; the time is given as a date and in seconds.
    assert!(common::field(&text, "Start:").starts_with("1970-01-01 00:00:00.") && common::field(&text, "Start:").ends_with(" s)"), "{text}");
    for topic in ["/platoon/state", "/platoon/physics_command", "/platoon/residual", "/platoon/reference"] {
        let line = text.lines().find(|l| l.trim_start().starts_with(topic)).unwrap_or_else(|| panic!("{topic} missing:\n{text}"));
        assert!(line.contains(" 30 msgs") && line.contains(" Hz"), "{line}");
    }
    let bad = dir.join("bad.mcap");
    std::fs::write(&bad, b"not a bag").unwrap();
    let out = Command::new(&platoon_bin).args(["bag", "info", bad.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not an MCAP file"), "{}", String::from_utf8_lossy(&out.stderr));

    // The bag evaluates to exactly the metrics the run printed (equal JSON text is equal
    // bits), with the solver and learner statistics of the run.
    let (ok, text, err) = platoon(&["bag", "eval", bag.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let eval: Value = serde_json::from_str(&text).unwrap();
    let eval = &eval[0];
    for k in [
        "cae_p",
        "cae_v",
        "max_e_p",
        "max_e_v",
        "mse_p",
        "mse_v",
        "per_vehicle",
        "steps",
        "min_time_to_collision_s",
        "string_stability",
        "rms_acceleration_mps2",
        "rms_jerk_mps3",
    ] {
        assert_eq!(eval[k].to_string(), run[k].to_string(), "metric {k}");
    }
    assert_eq!(
        run["string_stability"]["gains_l2"].as_array().map(Vec::len),
        Some(run["per_vehicle"].as_array().unwrap().len() - 1),
        "{}",
        run["string_stability"]
    );
    assert_eq!(eval["solver"]["fallbacks"], run["fallbacks"]);
    assert_eq!(eval["solver"]["solve_time_median_s"], run["solve_time_median_s"]);
    assert_eq!(eval["solver"]["commands"], 30);
    assert_eq!(eval["learner"]["accepted"].as_u64(), Some(run["retrains"].as_array().unwrap().iter().filter(|r| r["accepted"] == true).count() as u64));

    // Replayed open-loop with the run's own learner parameters, the learner gives the
    // recorded residuals exactly; with other parameters it does not.
    let (ok, text, err) = platoon(&["bag", "replay-learner", bag.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let same: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(same["max_abs_replayed_vs_recorded"], 0.0, "{same}");
    assert_eq!(same["mse_replayed_vs_realized"], same["mse_recorded_vs_realized"]);
    assert_eq!(same["samples"], 29 * 4);
    let (ok, text, err) = platoon(&["bag", "replay-learner", bag.to_str().unwrap(), "--set", "residual_learner_node.retrain_every_steps=10", "--json"]);
    assert!(ok, "{err}");
    let other: Value = serde_json::from_str(&text).unwrap();
    assert!(other["max_abs_replayed_vs_recorded"].as_f64().unwrap() > 1e-3, "{other}");
    assert_eq!(other["retrains"].as_array().unwrap().len(), 2, "retrains at steps 10 and 20: {other}");
    let (ok, _, err) = platoon(&["bag", "replay-learner", bag.to_str().unwrap(), "--set", "residual_learner_node.retrain_every_step=10"]);
    assert!(!ok && err.contains("retrain_every_steps"), "a misspelt key is refused with a suggestion: {err}");

    // Figures: a PNG and an SVG of each kind, labelled with units.
    let figs = dir.join("figs");
    let (ok, text, err) = platoon(&["bag", "plot", bag.to_str().unwrap(), "--out", figs.to_str().unwrap()]);
    assert!(ok, "{err}");
    for kind in ["trajectories", "errors", "spacing", "learner"] {
        let png = std::fs::read(figs.join(format!("run_{kind}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{kind}");
        assert!(png.len() > 20_000, "{kind}: a drawn figure, not an empty canvas");
        let svg = std::fs::read_to_string(figs.join(format!("run_{kind}.svg"))).unwrap();
        assert!(svg.contains("time [s]") && svg.contains("<polyline"), "{kind}");
        assert!(text.contains(&format!("run_{kind}.svg")));
    }
    let svg = std::fs::read_to_string(figs.join("run_trajectories.svg")).unwrap();
    // The texts with their x [px]: the labels, ticks and legends.
    let texts: Vec<(f64, String)> = regex::Regex::new(r#"<text x="([0-9.]+)"[^>]*>\s*([^<]*?)\s*</text>"#)
        .unwrap()
        .captures_iter(&svg)
        .map(|c| (c[1].parse().unwrap(), c[2].to_owned()))
        .collect();
    let has = |t: &str| texts.iter().any(|(_, x)| x == t);
    assert!(has("gap [m]") && has("speed [m/s]") && has("vehicle 4") && has("desired") && has("actual"), "{texts:?}");
    // Titled with what the recorder was told was run, not the file's name.
    let title = platoon_bag::Bag::open(&bag).unwrap().run_title().map(str::to_owned).expect("the run's title in the bag");
    assert!(title.starts_with("PERL on "), "{title}");
    assert!(has(&format!("{title}: gap to the vehicle ahead, desired and actual")), "{texts:?}");
    // Tick labels without -0 or needless decimals.
    let ticks: Vec<&str> = texts.iter().map(|(_, t)| t.as_str()).filter(|t| t.parse::<f64>().is_ok()).collect();
    assert!(ticks.len() > 20 && ticks.iter().all(|t| *t != "-0" && !t.ends_with(".0") && !t.starts_with("-0.0")), "{ticks:?}");
    // The legend beside the data: every data line (hundreds of points; the legend's samples
    // have two) ends left of the legend, whose texts start 48 px into its column.
    let legend_x = texts.iter().filter(|(_, t)| t.starts_with("vehicle") || t.starts_with("desired")).map(|(x, _)| *x).fold(f64::INFINITY, f64::min);
    let line_x = regex::Regex::new(r#"<polyline[^>]*points="([^"]*)""#)
        .unwrap()
        .captures_iter(&svg)
        .map(|c| c[1].split_whitespace().filter_map(|p| p.split(',').next().and_then(|x| x.parse::<f64>().ok())).collect::<Vec<_>>())
        .filter(|xs| xs.len() > 10)
        .flatten()
        .fold(0.0, f64::max);
    assert!(line_x > 500.0 && line_x <= legend_x - 48.0, "a line reaches x = {line_x}, the legend's column starts at {}", legend_x - 48.0);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn record_play_record_keeps_every_message_byte_for_byte_and_a_killed_recorder_leaves_a_readable_bag() {
    let dir = common::scratch("replay");
    let (a, b, c, d, e, f) = (dir.join("a.mcap"), dir.join("b.mcap"), dir.join("c.mcap"), dir.join("d.mcap"), dir.join("e.mcap"), dir.join("f.mcap"));
    let [a_q, b_q, c_q, d_q, e_q, f_q] = [&a, &b, &c, &d, &e, &f].map(|p| quote(p.to_str().unwrap()));
    let f_log = quote(dir.join("f.log").to_str().unwrap());
    // A: a PERL run. B: a standalone recorder while A plays in lockstep (rate 0, each
    // message acknowledged). C: a recorder flushing every 0.1 s, killed with SIGKILL while
    // A plays at its recorded speed. D: a recorder of two topics while A's state plays
    // renamed, with /clock from the bag's times. E: A's state played in a loop until
    // SIGINT. F: E into a recorder reading best effort.
    let script = format!(
        r#"
"$BIN/platoon" run --controller perl --set sim_node.sim.steps=40 --record {a_q} >/dev/null || exit 11
"$BIN/platoon_recorder" --ros-args -p output:={b_q} &
REC=$!
"$BIN/platoon" bag play {a_q} --rate 0 --wait-for-subscribers 20 || exit 12
sleep 0.5
kill -INT $REC
wait $REC || exit 13
"$BIN/platoon_recorder" --ros-args -p output:={c_q} -p flush_period_s:=0.1 &
REC=$!
"$BIN/platoon" bag play {a_q} --rate 1 --wait-for-subscribers 20 &
PLAY=$!
sleep 2.5
kill -KILL $REC
wait $PLAY || exit 14
"$BIN/platoon_recorder" --ros-args -p output:={d_q} -p "topics:=[/replayed/state, /clock]" &
REC=$!
"$BIN/platoon" bag play {a_q} --rate 0 --topics /platoon/state --remap /platoon/state:=/replayed/state --clock --wait-for-subscribers 20 || exit 15
sleep 0.5
kill -TERM $REC
wait $REC || exit 16
"$BIN/platoon_recorder" --ros-args -p output:={e_q} -p "topics:=[/platoon/state]" &
REC=$!
timeout -k 5 -s INT 2 "$BIN/platoon" bag play {a_q} --loop --rate 0 --topics /platoon/state --wait-for-subscribers 20
[ $? -eq 124 ] || exit 17
sleep 0.5
kill -INT $REC
wait $REC || exit 18
# F: the same flood into a recorder reading best effort: what it misses is counted, and
# the recording ends with an error.
"$BIN/platoon_recorder" --ros-args -p output:={f_q} -p "topics:=[/platoon/state]" -p reliability:=best_effort 2> {f_log} &
REC=$!
timeout -k 5 -s INT 2 "$BIN/platoon" bag play {a_q} --loop --rate 0 --topics /platoon/state --wait-for-subscribers 20
sleep 0.5
kill -INT $REC
if wait $REC; then exit 19; fi
"#
    );
    let out = isolated_script(72, &script);
    assert!(out.status.success(), "exit {:?}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr));

    let (recorded, replayed) = (messages_by_topic(&a), messages_by_topic(&b));
    assert!(recorded["/platoon/state"].len() == 40 && recorded.len() >= 7, "{:?}", recorded.keys());
    assert_eq!(recorded.keys().collect::<Vec<_>>(), replayed.keys().collect::<Vec<_>>());
    for (topic, msgs) in &recorded {
        assert!(replayed[topic] == *msgs, "{topic}: {} recorded, {} after play and record", msgs.len(), replayed[topic].len());
    }

    // D: only the state, renamed, with /clock at the state's recorded log times.
    let selected = messages_by_topic(&d);
    assert_eq!(selected.keys().collect::<Vec<_>>(), ["/clock", "/replayed/state"]);
    assert!(selected["/replayed/state"] == recorded["/platoon/state"]);
    let a_bag = Bag::open(&a).unwrap();
    let state_channel = a_bag.channel_of("/platoon/state").unwrap();
    let mut state_log_times: Vec<i64> = a_bag.messages.iter().filter(|m| m.channel == state_channel).map(|m| m.log_time_ns as i64).collect();
    state_log_times.dedup();
    let clocks = Bag::open(&d).unwrap().decode::<platoon_msgs::Clock>("/clock").unwrap();
    let clock_ns: Vec<i64> = clocks.iter().map(|c| c.clock.to_nanos()).collect();
    // Best effort: the first ones may go before the match.
    assert!(clock_ns.len() + 2 >= state_log_times.len() && state_log_times.ends_with(&clock_ns), "{clock_ns:?} vs {state_log_times:?}");

    // E: the states of A over and over, none lost.
    let looped = &messages_by_topic(&e)["/platoon/state"];
    let once = &recorded["/platoon/state"];
    assert!(looped.len() >= 2 * once.len(), "{} messages in the loop", looped.len());
    assert!(looped.iter().enumerate().all(|(i, m)| *m == once[i % once.len()]));

    // F: a flood no best-effort reader keeps up with; the losses are named.
    let f_text = std::fs::read_to_string(dir.join("f.log")).unwrap();
    assert!(f_text.contains("messages of a writer never arrived") && f_text.contains("the recording to") && f_text.contains("is incomplete"), "{f_text}");

    // C has no summary; its completed chunks hold the first messages of A, unchanged.
    let killed = Bag::open(&c).unwrap();
    // Killed between two chunks or inside one: unfinished or truncated, never corrupt.
    assert!(matches!(killed.finding, Some(platoon_bag::Finding::Unfinished(_) | platoon_bag::Finding::Truncated(_))), "{:?}", killed.finding);
    let states = killed.decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
    assert!(states.len() >= 5 && states.len() < 40, "{} states survived", states.len());
    assert!(states.iter().enumerate().all(|(k, s)| s.step == k as u64));
    // Every surviving message is one of A's, in A's order (best-effort /clock may miss its
    // first messages before the match).
    let partial = messages_by_topic(&c);
    for (topic, msgs) in &partial {
        let mut of_a = recorded[topic].iter();
        assert!(msgs.iter().all(|m| of_a.any(|a| a == m)), "{topic}");
    }
    let info = Command::new(common::bin("platoon")).args(["bag", "info", c.to_str().unwrap()]).output().unwrap();
    let text = String::from_utf8_lossy(&info.stdout);
    let code = killed.finding.as_ref().map(platoon_bag::Finding::exit_code);
    assert_eq!(info.status.code(), code, "{text}");
    assert!(text.contains(&format!("Finding:     {}", killed.finding.unwrap())), "{text}");
    // The Python MCAP stream reader reads the same messages before the unfinished chunk.
    let script = "import sys\nfrom mcap.stream_reader import StreamReader\nfrom mcap.records import Message\nn = 0\ntry:\n    for r in StreamReader(open(sys.argv[1], 'rb')).records:\n        n += isinstance(r, Message)\nexcept Exception:\n    pass\nprint(n)\n";
    let out = Command::new(common::python()).args(["-c", script, c.to_str().unwrap()]).output().unwrap();
    let n: usize = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap_or_else(|_| panic!("{}", String::from_utf8_lossy(&out.stderr)));
    assert_eq!(n, killed.messages.len());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_unwritable_bag_is_refused_before_the_run_and_a_full_disk_stops_only_the_recording() {
    // An output that cannot be created: the recorder stops at once, naming the file.
    let out = Command::new(common::bin("platoon_recorder")).args(["--ros-args", "-p", "output:=/proc/no/such/dir/x.mcap"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/proc/no/such/dir/x.mcap") && err.contains("cannot create the bag"), "{err}");
    let (ok, _, err) = platoon(&["run", "--record", "/proc/no/such/dir/x.mcap"]);
    assert!(!ok && err.contains("/proc/no/such/dir"), "{err}");

    // A disk that fills up mid-run: a 24 KiB tmpfs in a mount namespace of this test.
    let as_root = common::is_root();
    if !as_root {
        common::skip("not root, so no private tmpfs: the full-disk case is not tried");
        return;
    }
    let dir = common::scratch("full");
    let small = dir.join("small");
    std::fs::create_dir_all(&small).unwrap();
    let script = format!(
        "mount -t tmpfs -o size=24k tmpfs {s} || exit 21\nip link set lo up || exit 22\nexec \"$BIN/platoon\" run --controller perl --record {s}/run.mcap --json",
        s = quote(small.to_str().unwrap())
    );
    let out = Command::new("unshare").args(["-m", "-n", "sh", "-c", &script]).env("ROS_DOMAIN_ID", "73").env("BIN", common::bin_dir()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a lost recording is an error");
    assert!(err.contains("No space left on device") && err.contains("recording is incomplete"), "{err}");
    // The run itself completed and printed its metrics.
    let run: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    assert_eq!(run["steps"], 295);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn corrupt_truncated_and_unfinished_bags_are_told_apart_with_their_exit_codes() {
    let dir = common::scratch("bags_integrity");
    let good = dir.join("good.mcap");
    let (ok, _, err) = platoon(&["run", "--in-process", "--record", good.to_str().unwrap()]);
    assert!(ok, "{err}");
    let bytes = std::fs::read(&good).unwrap();
    // One byte changed inside a chunk (a third into the file, past the header records).
    let mut flipped = bytes.clone();
    flipped[bytes.len() / 3] ^= 0xff;
    std::fs::write(dir.join("corrupt.mcap"), &flipped).unwrap();
    // Cut off inside a record.
    std::fs::write(dir.join("cut.mcap"), &bytes[..bytes.len() * 6 / 10]).unwrap();
    // Whole records without summary and footer: a recording never closed.
    let mut writer =
        platoon_bag::BagWriter::create(&dir.join("open.mcap"), platoon_bag::WriterOptions { chunk_size_bytes: 1 << 16, ..Default::default() }).unwrap();
    let qos = platoon_bag::RecordedQos { reliable: true, transient_local: false, depth: 10 };
    writer.write("/platoon/state", qos, &platoon_msgs::PlatoonState::default(), 1).unwrap();
    writer.flush().unwrap();
    // Sound records, but a state whose bytes are no PlatoonState.
    let mut writer =
        platoon_bag::BagWriter::create(&dir.join("garbage.mcap"), platoon_bag::WriterOptions { chunk_size_bytes: 1 << 16, ..Default::default() }).unwrap();
    writer.write_raw("/platoon/state", "platoon_msgs/msg/PlatoonState", qos, &[0, 1, 0, 0, 7], 1, 1).unwrap();
    writer.finish().unwrap();
    let code = |args: &[&str]| {
        let out = Command::new(common::bin("platoon")).args(args).output().unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr))
    };
    let path = |name: &str| dir.join(name).display().to_string();

    // Corrupt: refused by every tool, exit 5, naming the check that failed (the chunk's CRC,
    // or zstd's own, as the changed byte falls).
    for tool in [&["bag", "eval"][..], &["bag", "info"], &["bag", "plot", "--out", dir.to_str().unwrap()], &["bag", "play"]] {
        let (status, text) = code(&[tool, &[path("corrupt.mcap").as_str()]].concat());
        assert_eq!(status, Some(5), "{tool:?}: {text}");
        assert!(text.contains("corrupt: unreadable after") && (text.contains("CRC") || text.contains("Data corruption detected")), "{tool:?}: {text}");
    }
    // Truncated: evaluated as far as it goes, marked, exit 4; unfinished: exit 3.
    let (status, text) = code(&["bag", "eval", &path("cut.mcap")]);
    assert_eq!(status, Some(4), "{text}");
    assert!(text.contains("truncated: the file ends inside a record"), "{text}");
    let (status, text) = code(&["bag", "info", &path("open.mcap")]);
    assert_eq!(status, Some(3), "{text}");
    assert!(text.contains("Finding:     unfinished: no footer after 1 messages"), "{text}");
    // Plotted as far as they go, and ended as `bag eval` ends (before: exit 0).
    let figs = dir.join("figs");
    let (status, text) = code(&["bag", "plot", &path("cut.mcap"), "--out", figs.to_str().unwrap()]);
    assert_eq!(status, Some(4), "{text}");
    assert!(figs.read_dir().unwrap().next().is_some(), "nothing drawn: {text}");
    // A shorter bag is not ranked against a whole one unless asked.
    let (status, text) = code(&["bag", "eval", &path("good.mcap"), &path("cut.mcap")]);
    assert_eq!(status, Some(1), "{text}");
    assert!(text.contains("the bags differ in length") && text.contains("295 steps"), "{text}");
    let (status, _) = code(&["bag", "eval", "--allow-different-lengths", &path("good.mcap"), &path("cut.mcap")]);
    assert_eq!(status, Some(4));
    let (status, text) = code(&["bag", "eval", &path("good.mcap")]);
    assert_eq!(status, Some(0), "{text}");
    // A recording stopped between a step's state and its reference (a run killed): the
    // states with a reference are evaluated, the other is left out and said so.
    let recorded = platoon_bag::Bag::open(&good).unwrap();
    let reference = recorded.channel_of("/platoon/reference").unwrap();
    let last_reference = recorded.messages.iter().rposition(|m| m.channel == reference).unwrap();
    let mut writer = platoon_bag::BagWriter::create(&dir.join("unreferenced.mcap"), platoon_bag::WriterOptions::default()).unwrap();
    for (_, m) in recorded.messages.iter().enumerate().filter(|(i, _)| *i != last_reference) {
        let c = &recorded.channels[m.channel];
        writer.write_raw(&c.topic, &c.type_name, c.qos, &m.data, m.log_time_ns, m.publish_time_ns).unwrap();
    }
    writer.finish().unwrap();
    let eval = |bag: &str| -> serde_json::Value {
        let (status, text) = code(&["bag", "eval", "--json", &path(bag)]);
        assert_eq!(status, Some(0), "{text}");
        serde_json::from_str::<serde_json::Value>(text.lines().find(|l| l.starts_with('[')).unwrap()).unwrap()[0].clone()
    };
    let (all, cut) = (eval("good.mcap"), eval("unreferenced.mcap"));
    assert_eq!((cut["steps"].as_u64().unwrap() + 1, cut["unreferenced_states"].as_u64()), (all["steps"].as_u64().unwrap(), Some(1)), "{cut}");
    let (_, text) = code(&["bag", "eval", &path("unreferenced.mcap")]);
    assert!(text.contains("1 states have no reference of their step in the bag"), "{text}");
    // A rate that would overflow the player's timers.
    let (status, text) = code(&["bag", "play", "--rate", "1e-300", &path("good.mcap")]);
    assert_eq!(status, Some(1), "{text}");
    assert!(text.contains("--rate 1e-300: must be 0 (as fast as acknowledged) or a factor in [1e-6, 1e6]"), "{text}");
    // Undecodable bytes of a known type are not played (refused before any DDS starts).
    let (status, text) = code(&["bag", "play", &path("garbage.mcap")]);
    assert_eq!(status, Some(1), "{text}");
    assert!(text.contains("/platoon/state: message 0 is not a valid platoon_msgs/msg/PlatoonState"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `bag replay-learner` on a run without a learner says there is nothing recorded to
/// compare with (no NaN), and refuses options of other nodes than the learner.
#[test]
fn replay_learner_on_a_physics_bag_says_it_has_no_residuals() {
    let dir = common::scratch("bags_replay_physics");
    let bag = dir.join("physics.mcap");
    let (ok, _, err) = platoon(&["run", "--in-process", "--set", "sim_node.sim.steps=60", "--record", bag.to_str().unwrap()]);
    assert!(ok, "{err}");
    // An in-process run's bag says what was run too.
    let title = platoon_bag::Bag::open(&bag).unwrap().run_title().map(str::to_owned);
    assert!(title.as_deref().is_some_and(|t| t.starts_with("Physics on ")), "{title:?}");
    let (ok, out, err) = platoon(&["bag", "replay-learner", bag.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("recorded residual  none: the bag holds no platoon/residual") && !out.contains("NaN"), "{out}");
    let (ok, out, _) = platoon(&["bag", "replay-learner", bag.to_str().unwrap(), "--json"]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["mse_recorded_vs_realized"].is_null() && v["mse_replayed_vs_realized"].as_f64().unwrap().is_finite(), "{v}");
    let (ok, _, err) = platoon(&["bag", "replay-learner", bag.to_str().unwrap(), "--set", "platoon_mpc_node.horizon=3"]);
    assert!(!ok && err.contains("--set `platoon_mpc_node.horizon=3`: the replay runs residual_learner_node alone"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `bag play` without options waits for the subscribers already running: a recorder
/// started just before gets every message. `--start-offset`, `--playback-duration` and
/// `--exclude` play a part of the bag, `--delay` and `--start-paused` (Enter) hold it back.
#[test]
fn play_waits_for_a_recorder_started_just_before_and_plays_the_part_asked_for() {
    let dir = common::scratch("play_options");
    let (a, b) = (dir.join("a.mcap"), dir.join("b.mcap"));
    let [a_q, b_q] = [&a, &b].map(|p| quote(p.to_str().unwrap()));
    let script = format!(
        r#"
"$BIN/platoon" run --controller perl --set sim_node.sim.steps=40 --record {a_q} >/dev/null || exit 11
"$BIN/platoon_recorder" --ros-args -p output:={b_q} &
REC=$!
"$BIN/platoon" bag play {a_q} --rate 0 || exit 12
sleep 0.5
kill -INT $REC
wait $REC || exit 13
echo | "$BIN/platoon" bag play {a_q} --rate 0 --wait-for-subscribers 0 --start-offset 1 --playback-duration 1 \
  --exclude '^/platoon/(reference|residual)$' --delay 0.2 --start-paused 2> part.log || exit 14
cat part.log
"#
    );
    let out = isolated_script(91, &format!("cd {}\n{script}", quote(dir.to_str().unwrap())));
    let log = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "exit {:?}\n{}\n{log}", out.status.code(), String::from_utf8_lossy(&out.stderr));
    let (recorded, replayed) = (messages_by_topic(&a), messages_by_topic(&b));
    assert_eq!(recorded["/platoon/state"].len(), 40);
    for topic in ["/platoon/state", "/platoon/reference", "/platoon/physics_command", "/platoon/residual"] {
        assert!(
            replayed.get(topic) == recorded.get(topic),
            "{topic}: {} recorded, {:?} after play and record",
            recorded[topic].len(),
            replayed.get(topic).map(Vec::len)
        );
    }
    // What [1 s, 2 s] of the bag holds, by the log times the recorder gave each message (its
    // /clock at reception: about 11 states, fewer or more where the clock ran ahead of the
    // states or behind them; a part of the 40 in any case).
    let bag = Bag::open(&a).unwrap();
    let first = bag.messages.iter().map(|m| m.log_time_ns).min().unwrap();
    let in_part = |topic: &str| {
        let part = first + 1_000_000_000..=first + 2_000_000_000;
        bag.messages.iter().filter(|m| bag.channels[m.channel].topic == topic && part.contains(&m.log_time_ns)).count() as u64
    };
    let published =
        |topic: &str| log.lines().find_map(|l| l.strip_prefix(&format!("{topic}: "))).and_then(|r| r.split(' ').next()).map(|n| n.parse::<u64>().unwrap());
    for topic in ["/platoon/state", "/platoon/physics_command"] {
        assert!((1..40).contains(&in_part(topic)), "{topic}: {}", in_part(topic));
        assert_eq!(published(topic), Some(in_part(topic)), "{topic}: {log}");
    }
    assert_eq!(published("/platoon/reference"), None, "excluded: {log}");
    assert_eq!(published("/platoon/residual"), None, "excluded: {log}");
    assert!(log.contains("paused: press Enter to play"), "{log}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `platoon bag record` as `ros2 bag record`: every topic but the excluded ones, in files of
/// 10 s of simulation time, lz4-compressed; without topics, -a or -e it refuses to start.
#[test]
fn bag_record_splits_by_duration_excludes_and_compresses_as_asked() {
    let dir = common::scratch("bag_record");
    let script = format!(
        r#"cd {dir}
"$BIN/platoon" bag record -a -x '^/rosout$' -o rec.mcap -d 10 --compression-format lz4 --use-sim-time 2> rec.log &
REC=$!
"$BIN/platoon" run --no-record --controller perl --external-subscribers 1 > /dev/null || exit 21
kill -INT $REC
wait $REC || exit 22
"$BIN/platoon" bag record 2> none.log && exit 23
exit 0
"#,
        dir = quote(dir.to_str().unwrap())
    );
    let out = isolated_script(92, &script);
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).unwrap_or_default();
    assert!(out.status.success(), "exit {:?}\n{}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr), read("rec.log"));
    assert!(read("none.log").contains("name the topics to record, or give -a"), "{}", read("none.log"));
    assert!(!dir.join("rec.mcap").exists());
    // Messages are logged at the /clock the recorder last received (as `ros2 bag record
    // --use-sim-time`), which may run ahead of a topic's messages when the simulator runs
    // faster than real time: so the split is checked on the log times themselves. Each file
    // spans less than 10 s of them and the next starts 10 s or more after it; the 295 states
    // (0 to 29.4 s) are all there, in order, in three files.
    let bags: Vec<Bag> = (0..3).map(|n| Bag::open(&dir.join(format!("rec_{n}.mcap"))).unwrap()).collect();
    let log_times: Vec<Vec<u64>> = bags.iter().map(|b| b.messages.iter().map(|m| m.log_time_ns).collect()).collect();
    let stamps: Vec<u64> = bags
        .iter()
        .flat_map(|b| {
            let state = b.channel_of("/platoon/state");
            b.messages.iter().filter(move |m| Some(m.channel) == state).map(|m| m.publish_time_ns)
        })
        .collect();
    assert_eq!(stamps.len(), 295, "{}", read("rec.log"));
    assert!(stamps.windows(2).all(|w| w[0] < w[1]), "states out of order across files");
    let last_stamp = stamps[294];
    assert!((29_300_000_000..=29_500_000_000).contains(&last_stamp), "last state at {last_stamp} ns");
    for (n, times) in log_times.iter().enumerate() {
        let (first, last) = (times[0], *times.last().unwrap());
        assert!(times.windows(2).all(|w| w[0] <= w[1]), "rec_{n}: log times go back");
        assert!(last - first < 10_000_000_000, "rec_{n} spans {first}..{last} ns");
        assert!(last <= last_stamp + 1_000_000_000, "rec_{n}: log time {last} ns is not simulation time");
        if let Some(next) = log_times.get(n + 1) {
            assert!(next[0] - first >= 10_000_000_000 && next[0] > last, "rec_{} starts at {} ns, rec_{n} at {first} ns", n + 1, next[0]);
        }
    }
    assert!(!dir.join("rec_3.mcap").exists());
    for n in 0..3 {
        let file = dir.join(format!("rec_{n}.mcap"));
        let info = platoon_bag::info(&file).unwrap();
        assert_eq!(info.compression, ["lz4"], "{}", file.display());
        assert!(info.topics.iter().all(|t| t.topic != "/rosout"), "excluded: {:?}", info.topics);
        assert!(info.topics.iter().any(|t| t.topic == "/platoon/residual"));
    }
    std::fs::remove_dir_all(&dir).ok();
}
