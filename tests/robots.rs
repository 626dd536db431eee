//! The Zumo emulator as a separate process over TCP on loopback, driven by a client speaking
//! PROTOCOL.md: a robot drives when commanded, its watchdog stops it when commands stop,
//! hostile frames are dropped while the robot keeps serving, a robot accepts a new
//! connection after one closes, and a newer one takes over a version 1 robot from one that
//! holds it. A version 2 robot answers only a PC with its key, refuses replays, and is
//! never taken from a PC that drives it. Then the bridge node drives emulated robots over
//! DDS and authenticated TCP, a robot that restarts mid-run rejoins, and a port that never
//! says HELLO, a version 1 robot and a robot of another key are let go, with the reason.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use platoon_plant::robots::link::{LinkEnd, LinkKey, Security};
use platoon_plant::robots::protocol::{status, Command as MotorCommand, Decoder, Frame, MotorMode, Telemetry};

/// A running emulator and the ports of its robots, by robot id.
struct Emulator {
    child: Child,
    ports: Vec<(u8, u16)>,
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.child.kill().ok();
        self.child.wait().ok();
    }
}

fn start_emulator(yaml: &str) -> Emulator {
    let dir = std::env::temp_dir().join(format!("platoon-robots-{}-{}", std::process::id(), yaml.len()));
    std::fs::create_dir_all(&dir).unwrap();
    start_emulator_in(&dir, yaml)
}

fn start_emulator_in(dir: &std::path::Path, yaml: &str) -> Emulator {
    let config = dir.join("emulator.yaml");
    std::fs::write(&config, yaml).unwrap();
    let mut child = Command::new(common::bin("zumo_emulator")).arg(&config).stderr(Stdio::piped()).spawn().unwrap();
    let robots = yaml.matches("port:").count();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut ports = Vec::new();
    while ports.len() < robots {
        let line = lines.next().expect("emulator output").unwrap();
        // "[INFO] [1765000000.123456789] [zumo_emulator]: robot 1 listening on 127.0.0.1:40123"
        if let Some(rest) = line.split_once("[zumo_emulator]: robot ").map(|(_, r)| r).filter(|r| r.contains(" listening on ")) {
            let (id, addr) = rest.split_once(" listening on ").unwrap();
            ports.push((id.parse().unwrap(), addr.rsplit(':').next().unwrap().parse().unwrap()));
        }
    }
    // Keep draining its messages so it never blocks on a full pipe.
    std::thread::spawn(move || lines.for_each(drop));
    Emulator { child, ports }
}

/// A PC-side connection to one robot, speaking the link version of its `end`.
struct Link {
    stream: TcpStream,
    decoder: Decoder,
    end: LinkEnd,
}

impl Link {
    /// Version 1.
    fn connect(port: u16) -> Self {
        Self::connect_as(port, Security::Version1)
    }

    fn connect_as(port: u16, security: Security) -> Self {
        let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
        stream.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        Self { stream, decoder: Decoder::default(), end: LinkEnd::pc(security) }
    }

    /// Frames received and taken by the link within `window` (the handshake's answers
    /// sent on the way).
    fn receive(&mut self, window: Duration) -> Vec<Frame> {
        let end = Instant::now() + window;
        let mut out = Vec::new();
        let mut buf = [0u8; 1024];
        while Instant::now() < end {
            match self.stream.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => self.decoder.push(&buf[..n]),
                Err(_) => {}
            }
            let packets: Vec<_> = self.decoder.by_ref().flatten().collect();
            for p in packets {
                if let Ok(o) = self.end.open(p) {
                    if let Some(reply) = o.reply {
                        self.send(&reply);
                    }
                    out.extend(o.frame);
                }
            }
        }
        out
    }

    fn last_telemetry(&mut self, window: Duration) -> Telemetry {
        self.receive(window)
            .into_iter()
            .filter_map(|f| match f {
                Frame::Telemetry(t) => Some(t),
                _ => None,
            })
            .next_back()
            .expect("telemetry")
    }

    /// Whether the robot closed this connection within `window`.
    fn closed_within(&mut self, window: Duration) -> bool {
        let end = Instant::now() + window;
        let mut buf = [0u8; 4096];
        while Instant::now() < end {
            match self.stream.read(&mut buf) {
                Ok(0) => return true,
                Err(e) if !matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => return true,
                _ => {}
            }
        }
        false
    }

    fn send(&mut self, bytes: &[u8]) {
        self.stream.write_all(bytes).unwrap();
    }

    /// The bytes of a duty command, sealed by this link.
    fn duty_frame(&mut self, seq: u32, duty: i16) -> Vec<u8> {
        self.end.seal(&Frame::Command(MotorCommand { seq, mode: MotorMode::Duty, left: duty, right: duty, watchdog_ms: 300 })).unwrap()
    }

    fn duty(&mut self, seq: u32, duty: i16) {
        let bytes = self.duty_frame(seq, duty);
        self.send(&bytes);
    }
}

const ONE_ROBOT: &str = "seed: 3\nrobots:\n  - {id: 4, port: 0, start_m: 0.0}\n";

#[test]
fn a_commanded_robot_drives_and_its_watchdog_stops_it() {
    let emulator = start_emulator(ONE_ROBOT);
    let mut link = Link::connect(emulator.ports[0].1);
    let hello = link.receive(Duration::from_millis(100));
    assert!(matches!(hello.first(), Some(Frame::Hello(h)) if h.robot_id == 4 && h.counts_per_rev_x100 == 90972), "{hello:?}");

    // 2 s at 3/4 duty, a command every 80 ms as the bridge sends them.
    let start = link.last_telemetry(Duration::from_millis(50));
    for k in 0..25 {
        link.duty(k, 300);
        link.receive(Duration::from_millis(80));
    }
    let moving = link.last_telemetry(Duration::from_millis(40));
    assert_eq!(moving.ack_seq, 24);
    assert_eq!(moving.status & status::WATCHDOG_STOPPED, 0);
    let metres = f64::from(moving.left_counts - start.left_counts) * std::f64::consts::PI * 0.039 / 909.72;
    assert!((0.3..1.5).contains(&metres), "{metres} m in 2 s");
    assert!(moving.battery_mv > 4000 && moving.battery_mv < 5200, "{}", moving.battery_mv);

    // No more commands: after the 300 ms watchdog the motors stop, friction stops the robot.
    link.receive(Duration::from_millis(1200));
    let stopped = link.last_telemetry(Duration::from_millis(40));
    assert_ne!(stopped.status & status::WATCHDOG_STOPPED, 0);
    let later = link.last_telemetry(Duration::from_millis(300));
    assert_eq!(later.left_counts, stopped.left_counts, "still");
}

#[test]
fn hostile_frames_are_dropped_and_the_robot_keeps_serving() {
    let emulator = start_emulator(ONE_ROBOT);
    let mut link = Link::connect(emulator.ports[0].1);
    link.receive(Duration::from_millis(100));
    // Seeded junk: random bytes, fake magics with huge lengths, bad checksums, unknown kinds
    // and versions, oversized frames, commands out of range.
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut rnd = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    for i in 0..300u32 {
        let junk: Vec<u8> = match i % 5 {
            0 => (0..rnd() % 200).map(|_| rnd() as u8).collect(),
            1 => [&[0x5A, 0x55, 1, 3, 0xFF, 0xFF][..], &[0u8; 16]].concat(),
            2 => {
                let mut f = Frame::Command(MotorCommand { seq: i, mode: MotorMode::Duty, left: 400, right: 400, watchdog_ms: 300 }).encode_v1();
                let n = f.len();
                f[n - 1] ^= 0x55;
                f
            }
            3 => {
                let mut f = Frame::Heartbeat { seq: i }.encode_v1();
                f[2] = 7;
                f
            }
            _ => Frame::Command(MotorCommand { seq: i, mode: MotorMode::Duty, left: 900, right: -900, watchdog_ms: 300 }).encode_v1(),
        };
        link.send(&junk);
    }
    link.receive(Duration::from_millis(100));
    let t = link.last_telemetry(Duration::from_millis(60));
    // Nothing of that moved the robot; the refused command is reported.
    assert_eq!(t.ack_seq, 0);
    assert_ne!(t.status & status::COMMAND_REFUSED, 0);
    // A valid command is still understood.
    for k in 1..10 {
        link.duty(1000 + k, 300);
        link.receive(Duration::from_millis(80));
    }
    let t = link.last_telemetry(Duration::from_millis(40));
    assert_eq!(t.ack_seq, 1009);
    assert_eq!(t.status & status::COMMAND_REFUSED, 0);
    assert!(link.decoder.counters.frames > 10 && link.decoder.counters.bad_checksum == 0, "{:?}", link.decoder.counters);
}

#[test]
fn a_robot_stops_when_its_connection_drops_and_accepts_the_next_one() {
    let emulator = start_emulator("robots:\n  - {id: 1, port: 0, start_m: 0.0}\n  - {id: 2, port: 0, start_m: 0.5}\n");
    let port = |id: u8| emulator.ports.iter().find(|(i, _)| *i == id).unwrap().1;
    let mut link = Link::connect(port(2));
    link.receive(Duration::from_millis(50));
    for k in 0..10 {
        link.duty(k, 300);
        link.receive(Duration::from_millis(80));
    }
    drop(link);
    std::thread::sleep(Duration::from_millis(800));
    let mut again = Link::connect(port(2));
    let frames = again.receive(Duration::from_millis(100));
    assert!(matches!(frames.first(), Some(Frame::Hello(h)) if h.robot_id == 2));
    let a = again.last_telemetry(Duration::from_millis(60));
    let b = again.last_telemetry(Duration::from_millis(200));
    assert_eq!(a.left_counts, b.left_counts, "stopped at once when the PC went away");
    assert!(a.left_counts > 0);
    // Robot 1 is its own connection and never moved.
    let mut one = Link::connect(port(1));
    one.receive(Duration::from_millis(50));
    assert_eq!(one.last_telemetry(Duration::from_millis(60)).left_counts, 0);
}

#[test]
fn a_newer_connection_takes_over_a_version_1_robot_from_one_that_never_speaks() {
    let emulator = start_emulator(ONE_ROBOT);
    let port = emulator.ports[0].1;
    let mut silent = Link::connect(port);
    assert!(matches!(silent.receive(Duration::from_millis(100)).first(), Some(Frame::Hello(_))));
    // A PC connecting while that one holds the robot is served at once...
    let mut pc = Link::connect(port);
    assert!(matches!(pc.receive(Duration::from_millis(100)).first(), Some(Frame::Hello(h)) if h.robot_id == 4));
    // ...the old connection is closed...
    assert!(silent.closed_within(Duration::from_secs(2)), "the connection taken over stays open");
    // ...and the robot drives for the new one.
    for k in 0..10 {
        pc.duty(k, 300);
        pc.receive(Duration::from_millis(80));
    }
    assert!(pc.last_telemetry(Duration::from_millis(60)).left_counts > 0);
}

/// A robot with a key (link version 2) in its own emulator, and the key.
fn keyed_robot(name: &str) -> (Emulator, LinkKey, std::path::PathBuf) {
    let dir = common::scratch(name);
    let key = LinkKey::create(&dir.join("robot4.key")).unwrap();
    // The key file is named relative to the configuration's folder.
    (start_emulator_in(&dir, "seed: 3\nrobots:\n  - {id: 4, port: 0, start_m: 0.0, key_file: robot4.key}\n"), key, dir)
}

/// Drives `link` at 3/4 duty for `periods` periods of 80 ms from command `first`; the
/// distance it made [encoder counts].
fn drive_for(link: &mut Link, first: u32, periods: u32) -> i32 {
    let start = link.last_telemetry(Duration::from_millis(60)).left_counts;
    for k in first..first + periods {
        link.duty(k, 300);
        link.receive(Duration::from_millis(80));
    }
    link.last_telemetry(Duration::from_millis(60)).left_counts - start
}

#[test]
fn an_authenticated_robot_answers_only_its_key_and_refuses_replays() {
    let (emulator, key, dir) = keyed_robot("link-v2");
    let port = emulator.ports[0].1;
    // Without the key: a HELLO (tagged, with a challenge), then nothing, whatever is sent;
    // the robot closes the connection when no AUTH came within 1 s.
    let mut stranger = Link::connect(port);
    let mut raw = [0u8; 256];
    std::thread::sleep(Duration::from_millis(100));
    let n = stranger.stream.read(&mut raw).unwrap();
    assert_eq!((raw[0], raw[1], raw[2], raw[3]), (0x5A, 0x55, 2, 1), "a version 2 HELLO");
    assert!(n >= 6 + 4 + 27 + 16 + 2);
    for k in 0..5 {
        stranger.send(&Frame::Command(MotorCommand { seq: k, mode: MotorMode::Duty, left: 400, right: 400, watchdog_ms: 300 }).encode_v1());
        stranger.send(&Frame::Command(MotorCommand { seq: k, mode: MotorMode::Duty, left: 400, right: 400, watchdog_ms: 300 }).encode_v2(k + 1, |_| [0; 16]));
    }
    assert!(stranger.closed_within(Duration::from_secs(3)), "an unauthenticated connection stays open");
    // Another key: the PC refuses the robot's HELLO, and an AUTH forged anyway gets no telemetry.
    let mut wrong = Link::connect_as(port, Security::Version2(LinkKey::generate()));
    assert!(wrong.receive(Duration::from_millis(300)).is_empty());
    assert_eq!(wrong.end.counters.bad_tag, 1);
    assert!(wrong.closed_within(Duration::from_secs(3)));

    // With the key: the handshake, telemetry, and the robot drives.
    let mut pc = Link::connect_as(port, Security::Version2(key.clone()));
    let frames = pc.receive(Duration::from_millis(200));
    assert!(matches!(frames.first(), Some(Frame::Hello(h)) if h.robot_id == 4), "{frames:?}");
    assert!(pc.end.authenticated(), "telemetry under the session keys came");
    let old = pc.duty_frame(1, 300);
    assert!(drive_for(&mut pc, 2, 12) > 100);
    // A command replayed (from this session) changes nothing: the robot still acks 13.
    pc.send(&old);
    assert_eq!(pc.last_telemetry(Duration::from_millis(100)).ack_seq, 13);

    // A second PC with the key never takes the robot from the one driving it...
    let mut second = Link::connect_as(port, Security::Version2(key.clone()));
    let mut driven = 0;
    for k in 14..30 {
        pc.duty(k, 300);
        driven += pc.receive(Duration::from_millis(80)).iter().filter(|f| matches!(f, Frame::Telemetry(_))).count();
        second.receive(Duration::from_millis(1));
    }
    assert!(driven > 40, "{driven} telemetry frames to the driving PC");
    assert!(second.closed_within(Duration::from_secs(2)), "the second PC is closed");
    assert!(!second.end.authenticated());
    // ...but once its commands stop for the watchdog time, another authenticated PC may.
    std::thread::sleep(Duration::from_millis(400));
    let mut next = Link::connect_as(port, Security::Version2(key));
    next.receive(Duration::from_millis(200));
    assert!(next.end.authenticated());
    assert!(drive_for(&mut next, 1, 8) > 0);
    assert!(pc.closed_within(Duration::from_secs(2)), "the silent PC was let go");
    std::fs::remove_dir_all(&dir).ok();
}

/// A client written from PROTOCOL.md alone, with Python's hmac and hashlib, drives a
/// version 2 robot: the tags, the session keys and the counters are the specified ones.
#[test]
fn a_python_client_written_from_the_protocol_document_drives_a_version_2_robot() {
    let (emulator, _, dir) = keyed_robot("link-v2-python");
    let out = Command::new("python3")
        .arg(common::repo().join("tests/zumo_link_v2.py"))
        .arg(emulator.ports[0].1.to_string())
        .arg(dir.join("robot4.key"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((r["robot_id"].as_u64(), r["counts_x100"].as_u64(), r["wheel_um"].as_u64()), (Some(4), Some(90972), Some(39000)), "{r}");
    // 1.5 s of telemetry every 20 ms; a command every 4th frame, the last one acknowledged.
    assert!(r["telemetry"].as_u64().unwrap() > 60, "{r}");
    let sent = r["sent"].as_u64().unwrap();
    assert!(r["last_ack"].as_u64().unwrap() >= 100 + sent - 1, "{r}");
    assert!(r["moved_counts"].as_i64().unwrap() > 50, "{r}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_bridge_lets_go_of_a_port_that_accepts_but_never_says_hello_and_says_why() {
    let script = format!(
        r#"python3 -c "import socket,time; s=socket.socket(); s.bind(('127.0.0.1',47001)); s.listen(); c=s.accept(); time.sleep(30)" > /dev/null 2>&1 &
squatter=$!
sleep 0.5
{} run --no-record --plant robots --params {} --params {} --set robot_bridge_node.timing.startup_timeout_s=3 --set robot_bridge_node.robot_addresses=[127.0.0.1:47001] --set robot_bridge_node.robot_start_m=[0.0] --set robot_bridge_node.link.allow_version_1=true
code=$?
kill $squatter
exit $code
"#,
        common::quote(common::bin("platoon").to_str().unwrap()),
        common::quote(common::repo().join("params/robots_platoon.yaml").to_str().unwrap()),
        common::quote(common::repo().join("params/robots_single.yaml").to_str().unwrap()),
    );
    let out = common::isolated_script(105, &script);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("0 of 1 robots connected (connected, but no HELLO within 1 s (reconnect.connect_timeout_s)"), "{err}");
}

#[test]
fn the_bridge_refuses_a_version_1_robot_and_one_of_another_key_and_says_why() {
    let dir = common::scratch("bridge-refuses");
    for key in ["r1.key", "r2.key", "other.key"] {
        LinkKey::create(&dir.join(key)).unwrap();
    }
    std::fs::write(dir.join("e.yaml"), "robots:\n  - {id: 1, port: 47301, start_m: 0.3}\n  - {id: 2, port: 47302, start_m: 0.0, key_file: r2.key}\n").unwrap();
    let params = common::quote(common::repo().join("params/robots_platoon.yaml").to_str().unwrap());
    let bridge = format!(
        r#""$BIN/robot_bridge_node" --ros-args --params-file {params} -p 'robot_addresses:=["127.0.0.1:47301", "127.0.0.1:47302"]' -p 'robot_start_m:=[0.3, 0.0]' -p timing.wait_for_subscribers:=0 -p timing.startup_timeout_s:=3"#
    );
    let script = format!(
        r#"cd {dir}
"$BIN/zumo_emulator" e.yaml 2>e.log &
EMU=$!
sleep 0.3
{bridge} -p 'link.key_files:=["r1.key", "other.key"]' 2>keyed.log && exit 31
{bridge} 2>unkeyed.log && exit 32
kill $EMU
"#,
        dir = common::quote(dir.to_str().unwrap())
    );
    let out = common::isolated_script(106, &script);
    let keyed = std::fs::read_to_string(dir.join("keyed.log")).unwrap_or_default();
    assert!(out.status.success(), "exit {:?}:\n{keyed}\n{}", out.status.code(), String::from_utf8_lossy(&out.stderr));
    assert!(keyed.contains("0 of 2 robots connected"), "{keyed}");
    assert!(keyed.contains("the robot speaks the unauthenticated link version 1, and link.key_files ask for version 2"), "{keyed}");
    assert!(keyed.contains("the HELLO frame's tag is wrong: another key, or altered on the way: the robot's key is not the one in link.key_files"), "{keyed}");
    let unkeyed = std::fs::read_to_string(dir.join("unkeyed.log")).unwrap_or_default();
    assert!(unkeyed.contains("link.key_files") && unkeyed.contains("create-robot-key") && unkeyed.contains("allow_version_1"), "{unkeyed}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The whole chain as separate processes over DDS in ROS domain `domain`: one
/// `zumo_emulator` per robot (`E1`, `E2`, ... in the script; robot i at `port`, starting at
/// `start_m`), `platoon_mpc_node` (`MPC`), `platoon_recorder` and `robot_bridge_node` driving
/// `laps` laps; `fault` is shell text run while the bridge drives. Returns the recording.
fn bridge_chain(domain: u16, dir: &std::path::Path, robots: &[(u16, f64)], laps: f64, fault: &str) -> platoon_bag::Bag {
    let params = common::quote(common::repo().join("params/robots_platoon.yaml").to_str().unwrap());
    let mut script = format!("cd {}\n", common::quote(dir.to_str().unwrap()));
    let mut emulators = Vec::new();
    let mut keys = Vec::new();
    for (i, (port, start_m)) in robots.iter().enumerate() {
        let id = i + 1;
        LinkKey::create(&dir.join(format!("e{id}.key"))).unwrap();
        keys.push(format!("\"e{id}.key\""));
        std::fs::write(dir.join(format!("e{id}.yaml")), format!("robots:\n  - {{id: {id}, port: {port}, start_m: {start_m}, key_file: e{id}.key}}\n")).unwrap();
        script += &format!("\"$BIN/zumo_emulator\" e{id}.yaml 2>e{id}.log &\nE{id}=$!\n");
        emulators.push(format!("$E{id}"));
    }
    let addresses: Vec<String> = robots.iter().map(|(port, _)| format!("\"127.0.0.1:{port}\"")).collect();
    let starts: Vec<String> = robots.iter().map(|(_, start)| format!("{start:?}")).collect();
    script += &format!(
        r#""$BIN/platoon_mpc_node" --ros-args --params-file {params} 2>mpc.log &
MPC=$!
"$BIN/platoon_recorder" --ros-args -p output:=run.mcap 2>rec.log &
REC=$!
"$BIN/robot_bridge_node" --ros-args --params-file {params} -p 'robot_addresses:=[{}]' -p 'robot_start_m:=[{}]' -p 'link.key_files:=[{}]' -p reference.laps:={laps:?} -p timing.wait_for_subscribers:=2 2>bridge.log &
BRIDGE=$!
{fault}
wait $BRIDGE
STATUS=$?
kill -INT $REC
wait $REC
kill $MPC {}
exit $STATUS
"#,
        addresses.join(", "),
        starts.join(", "),
        keys.join(", "),
        emulators.join(" ")
    );
    let out = common::isolated_script(domain, &script);
    let log = std::fs::read_to_string(dir.join("bridge.log")).unwrap_or_default();
    assert!(out.status.success(), "bridge failed:\n{log}\n{}", String::from_utf8_lossy(&out.stderr));
    platoon_bag::Bag::open(&dir.join("run.mcap")).unwrap()
}

/// The robot bridge's last report on `/diagnostics` in `bag`.
fn last_bridge_report(bag: &platoon_bag::Bag) -> platoon_msgs::DiagnosticStatus {
    let diags = bag.decode::<platoon_msgs::DiagnosticArray>("/diagnostics").unwrap();
    diags.into_iter().flat_map(|d| d.status).rfind(|s| s.name == "/robot_bridge_node").expect("bridge diagnostics")
}

/// The whole chain as separate processes: two emulated robots (one emulator process each),
/// `platoon_mpc_node`, `platoon_recorder` and `robot_bridge_node` over DDS, the bridge
/// talking TCP to the robots. Robot 2's emulator is killed mid-run and started again.
#[test]
fn the_bridge_drives_the_robots_and_a_restarted_robot_rejoins() {
    let dir = common::scratch("bridge");
    // Robot 2's emulator is killed and started again while the bridge drives.
    let fault = "sleep 4\nkill -KILL $E2\nwait $E2\nsleep 1.5\n\"$BIN/zumo_emulator\" e2.yaml 2>e2b.log &\nE2=$!";
    let bag = bridge_chain(74, &dir, &[(47101, 0.3), (47102, 0.0)], 0.5, fault);
    let states = bag.decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
    let commands = bag.decode::<platoon_msgs::PlatoonCommand>("/platoon/physics_command").unwrap();
    assert!(states.len() > 100 && states.iter().enumerate().all(|(k, s)| s.step == k as u64), "{} states", states.len());
    assert!(commands.len() * 10 >= states.len() * 9, "{} commands for {} states", commands.len(), states.len());
    let robot = |s: &platoon_msgs::PlatoonState, i: usize| s.vehicles[i].clone();
    // Robot 1 is never stale and keeps driving through robot 2's outage.
    assert!(states.iter().all(|s| !robot(s, 0).stale));
    assert!(states.windows(2).all(|w| robot(&w[1], 0).position_m >= robot(&w[0], 0).position_m - 1e-3));
    let driven = robot(states.last().unwrap(), 0).position_m - robot(&states[0], 0).position_m;
    assert!(driven > 2.5, "robot 1 drove {driven} m of 3.5");
    // Robot 2 is stale while its emulator is down (about 1.5 s, 19 periods), fresh before
    // and after.
    let stale: Vec<usize> = states.iter().enumerate().filter(|(_, s)| robot(s, 1).stale).map(|(k, _)| k).collect();
    assert!(stale.len() >= 10 && stale.len() < states.len() / 2, "{} stale states of robot 2", stale.len());
    let (first, last) = (stale[0], *stale.last().unwrap());
    assert!(first > 20 && last + 20 < states.len(), "stale over {first}..={last} of {}", states.len());
    assert!(!robot(states.last().unwrap(), 1).stale, "robot 2 rejoined");
    // After rejoining it drives on from where it was.
    let after = robot(states.last().unwrap(), 1).position_m - robot(&states[last], 1).position_m;
    assert!(after > 0.5, "robot 2 drove {after} m after rejoining");
    // The bridge reported the second connection of robot 2.
    let bridge = last_bridge_report(&bag);
    let value = |k: &str| bridge.values.iter().find(|v| v.key == k).map(|v| v.value.clone()).unwrap_or_default();
    assert_eq!(value("robot2.connections"), "2", "{bridge:?}");
    assert_eq!(value("robot1.connections"), "1");
    std::fs::remove_dir_all(&dir).ok();
}

/// The MPC killed mid-run (SIGKILL) and started again: the bridge's step arbiter, the same
/// as the simulator's, holds the last command for `timing.command_hold_s`, then ramps it
/// down at `timing.stop_decel_mps2` to a stop, and takes the restarted MPC's commands.
#[test]
fn without_the_mpc_the_bridge_holds_then_ramps_the_robots_down_and_recovers() {
    let dir = common::scratch("bridge-mpc-lost");
    let params = common::quote(common::repo().join("params/robots_platoon.yaml").to_str().unwrap());
    let fault = format!("sleep 4\nkill -KILL $MPC\nwait $MPC\nsleep 1.5\n\"$BIN/platoon_mpc_node\" --ros-args --params-file {params} 2>mpc2.log &\nMPC=$!");
    let bag = bridge_chain(73, &dir, &[(47111, 0.0)], 0.4, &fault);
    let states = bag.decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
    let command_steps: std::collections::BTreeSet<u64> =
        bag.decode::<platoon_msgs::PlatoonCommand>("/platoon/physics_command").unwrap().iter().map(|c| c.step).collect();
    // The command the robot was told at step k, as the state of step k + 1 reports it.
    let told = |k: usize| states[k + 1].vehicles[0].applied_command_mps;
    // The outage: the longest run of steps without a command (a loaded machine may miss a
    // deadline elsewhere too).
    let missing: Vec<usize> = (20..states.len() - 1).filter(|&k| !command_steps.contains(&(k as u64))).collect();
    let runs: Vec<&[usize]> = missing.chunk_by(|a, b| b - a == 1).collect();
    let gap = runs.iter().max_by_key(|r| r.len()).expect("steps without a command");
    assert!(gap.len() >= 12, "{} steps without a command: {missing:?}", gap.len());
    let (first, last) = (gap[0], *gap.last().unwrap());
    // Held for command_hold_s = 0.5 s (6 periods of 80 ms), then ramped down at 2 m/s^2 for
    // the time past the hold, to 0.
    let held = told(first - 1);
    assert!(held > 0.2, "cruising before the outage: {held} m/s");
    for k in first..first + 6 {
        assert_eq!(told(k), held, "step {k} holds");
    }
    for k in first + 6..=last {
        let missing_s = (k + 1 - first) as f64 * 0.08;
        let want = (held - 2.0 * (missing_s - 0.5)).max(0.0);
        assert!((told(k) - want).abs() < 1e-9, "step {k}: told {} m/s, the ramp gives {want}", told(k));
    }
    assert_eq!(told(last), 0.0, "ramped down to a stop before the MPC came back");
    let speed = |k: usize| states[k].vehicles[0].speed_mps;
    assert!(speed(last + 1) < 0.05, "the robot stopped: {} m/s", speed(last + 1));
    // The restarted MPC drives the robot again.
    assert!(states.len() > last + 30 && speed(states.len() - 1) > 0.2, "{} m/s at the end", speed(states.len() - 1));
    let bridge = last_bridge_report(&bag);
    let value = |k: &str| bridge.values.iter().find(|v| v.key == k).map_or(0, |v| v.value.parse::<usize>().unwrap());
    assert!(value("commands_missing") >= gap.len(), "{bridge:?}");
    assert!(value("slowing_steps") >= gap.len() - 6, "{bridge:?}");
    let log = std::fs::read_to_string(dir.join("bridge.log")).unwrap();
    assert!(log.contains("ramping every follower's command down") && log.contains("commands are back"), "{log}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A bridge that hangs (SIGSTOP: its connections stay open, its commands stop) leaves the
/// robots to their firmware watchdog, which stops the motors.
#[test]
fn the_watchdog_stops_a_robot_whose_bridge_hangs() {
    let dir = common::scratch("hang");
    LinkKey::create(&dir.join("e.key")).unwrap();
    std::fs::write(dir.join("e.yaml"), "robots:\n  - {id: 1, port: 47201, start_m: 0.0, key_file: e.key}\n").unwrap();
    let params = common::repo().join("params/robots_platoon.yaml");
    let script = format!(
        r#"
cd {dir}
"$BIN/zumo_emulator" e.yaml 2>e.log &
EMU=$!
"$BIN/platoon_mpc_node" --ros-args --params-file {params} 2>mpc.log &
MPC=$!
"$BIN/robot_bridge_node" --ros-args --params-file {params} -p 'robot_addresses:=["127.0.0.1:47201"]' -p 'robot_start_m:=[0.0]' -p 'link.key_files:=["e.key"]' -p reference.laps:=1.0 2>bridge.log &
BRIDGE=$!
sleep 3
grep -q "motors stopped" e.log && exit 31
kill -STOP $BRIDGE
sleep 1
kill -KILL $BRIDGE
kill $MPC $EMU
grep -q "motors stopped" e.log || exit 32
"#,
        dir = common::quote(dir.to_str().unwrap()),
        params = common::quote(params.to_str().unwrap())
    );
    let out = common::isolated_script(75, &script);
    let log = std::fs::read_to_string(dir.join("e.log")).unwrap_or_default();
    assert!(out.status.success(), "exit {:?}:\n{log}", out.status.code());
    std::fs::remove_dir_all(&dir).ok();
}

/// `platoon run --plant robots` starts the emulator, the bridge and the controllers and
/// measures the robots against the bridge's reference.
#[test]
fn platoon_run_drives_emulated_robots() {
    let dir = common::scratch("launch-robots");
    let emulator = dir.join("ring.yaml");
    std::fs::write(
        &emulator,
        "robots:\n  - {id: 1, port: 47001, start_m: 0.6}\n  - {id: 2, port: 47002, start_m: 0.3}\n  - {id: 3, port: 47003, start_m: 0.0}\n",
    )
    .unwrap();
    let params = common::repo().join("params/robots_platoon.yaml");
    let args = [
        "run",
        "--no-record",
        "--plant",
        "robots",
        "--emulator",
        emulator.to_str().unwrap(),
        "--params",
        params.to_str().unwrap(),
        "--set",
        "robot_bridge_node.reference.laps=0.2",
        "--json",
    ];
    let out = common::isolated(76, &common::bin("platoon"), &args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // 0.2 laps of 7.07 m: the 1.5 s ramp covers 0.225 m, the remaining 1.19 m at 0.3 m/s
    // take 3.96 s; 5.46 s are 69 steps of 80 ms.
    assert_eq!(run["steps"], 69, "{run}");
    assert_eq!(run["fallbacks"], 0);
    assert_eq!(run["per_vehicle"].as_array().unwrap().len(), 3);
    // Within a few centimetres and centimetres per second of the reference.
    assert!(run["max_e_p"].as_f64().unwrap() < 0.3 && run["mse_v"].as_f64().unwrap() < 0.01, "{run}");
    assert_eq!(run["sim_diagnostics"]["commands_applied"], "69");
    // The same 0.2 laps in virtual time: ideal links, so close to the real-time run, not equal.
    let mut in_process = args.to_vec();
    in_process.insert(1, "--in-process");
    let out = Command::new(common::bin("platoon")).args(&in_process).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let virtual_time: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((virtual_time["steps"].clone(), virtual_time["mode"].clone()), (69.into(), "in-process".into()));
    assert!((virtual_time["max_e_p"].as_f64().unwrap() - run["max_e_p"].as_f64().unwrap()).abs() < 0.05, "{virtual_time} vs {run}");
    let refused =
        Command::new(common::bin("platoon")).args(["run", "--no-record", "--plant", "robots", "--in-process", "--reference", "x.csv"]).output().unwrap();
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("drop --reference"));
    std::fs::remove_dir_all(&dir).ok();
}

/// The braking rule on the robots: every follower held to at least 0.5 m/s (an MPC bound
/// set so) at a 0.6 m/s reference, and robot 1's battery losing 3.5 V at 2 s so that it
/// slows. The rule lowers what would run a robot into the one ahead, in one process and
/// over DDS and TCP in real time: the fronts stay at least its 0.15 m apart (measured
/// 0.157 and 0.155), where with the rule's minimum at the lowest the parameters take (for a
/// bridge told its robots are 5 mm long) they come to 0.040 m, a collision (a Zumo is 0.10
/// m long).
#[test]
fn the_braking_rule_keeps_robots_forced_too_fast_off_the_one_ahead() {
    let dir = common::scratch("robots-braking");
    let emulator = dir.join("weak.yaml");
    std::fs::write(
        &emulator,
        "robots:\n  - {id: 1, port: 0, start_m: 0.6}\n  - {id: 2, port: 0, start_m: 0.3}\n  - {id: 3, port: 0, start_m: 0.0}\n\
         disturbances:\n  - {kind: battery_drop, at_s: 2.0, drop_v: 3.5, robot: 1}\n",
    )
    .unwrap();
    let params = common::repo().join("params/robots_platoon.yaml");
    // The run's bag, and the smallest distance between the fronts of two robots in it [m]
    // (the metrics' gaps include the first robot's to the reference's virtual leader).
    let run = |name: &str, extra: &[&str], over_dds: bool| -> (f64, String) {
        let bag = dir.join(format!("{name}.mcap"));
        let mut args: Vec<&str> = vec!["run", "--plant", "robots", "--emulator", emulator.to_str().unwrap(), "--params", params.to_str().unwrap()];
        let reference =
            ["robot_bridge_node.reference.laps=0.8", "robot_bridge_node.reference.target_speed_mps=0.6", "robot_bridge_node.reference.acceleration_mps2=2.0"];
        for set in reference.iter().chain(&["platoon_mpc_node.speed_min_mps=0.5"]) {
            args.extend(["--set", set]);
        }
        args.extend(["--record", bag.to_str().unwrap()]);
        args.extend(extra);
        if !over_dds {
            args.insert(1, "--in-process");
        }
        let out =
            if over_dds { common::isolated(108, &common::bin("platoon"), &args) } else { Command::new(common::bin("platoon")).args(&args).output().unwrap() };
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{err}");
        let states = platoon_bag::Bag::open(&bag).unwrap().decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
        assert!(states.len() > 100, "{} states", states.len());
        let closest = states.iter().flat_map(|s| s.vehicles.windows(2).map(|w| w[0].position_m - w[1].position_m)).fold(f64::INFINITY, f64::min);
        (closest, err)
    };
    let (kept, _) = run("kept", &[], false);
    let (without, _) = run("without", &["--set", "robot_bridge_node.safety.gap_min_m=0.01", "--set", "robot_bridge_node.robot_length_m=0.005"], false);
    // The bag's positions are whole encoder counts (0.13 mm) behind the robots'.
    let floor_m = 0.15 - 3e-4;
    assert!(kept >= floor_m && without < 0.1, "{kept} m with the rule, {without} m without");
    let (over_dds, err) = run("dds", &[], true);
    assert!(over_dds >= floor_m, "{over_dds} m");
    assert!(err.contains("the bridge braked (up to 2 m/s^2)"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// On the ring the first robot's vehicle ahead is the last one, a lap on, not the
/// reference's virtual leader, and robots touch when their fronts are a robot's length
/// apart. On the disturbed ring with the MPC's commands held almost still
/// (`weights.control_change` 1e6) the first robot runs past its virtual leader (a gap to
/// it of -0.66 m, which the metrics took for 99 collisions and a failed run) while the
/// braking rule keeps the robots 0.15 m apart: the run, and `bag eval` of its bag, report
/// the smallest distance between robots that the bag's positions give, and no collision.
#[test]
fn on_the_ring_the_metrics_measure_the_gaps_between_robots_not_to_the_virtual_leader() {
    let dir = common::scratch("robots-ring-gaps");
    let bag = dir.join("held.mcap");
    let repo = common::repo();
    let (params, emulator) = (repo.join("params/robots_platoon.yaml"), repo.join("params/emulator/ring_3_robots_disturbed.yaml"));
    let args = [
        "run",
        "--in-process",
        "--plant",
        "robots",
        "--json",
        "--params",
        params.to_str().unwrap(),
        "--emulator",
        emulator.to_str().unwrap(),
        "--set",
        "platoon_mpc_node.weights.control_change=1e6",
        "--record",
        bag.to_str().unwrap(),
    ];
    let out = Command::new(common::bin("platoon")).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // The gaps from the bag's positions: the ring's centre line is 2 pi (1.10 + 0.05 / 2) m.
    let lap_m = 2.0 * std::f64::consts::PI * 1.125;
    let states = platoon_bag::Bag::open(&bag).unwrap().decode::<platoon_msgs::PlatoonState>("/platoon/state").unwrap();
    let reference = platoon_bag::Bag::open(&bag).unwrap().decode::<platoon_msgs::PlatoonReference>("/platoon/reference").unwrap();
    let gaps = |s: &platoon_msgs::PlatoonState| -> Vec<f64> {
        let x: Vec<f64> = s.vehicles.iter().map(|v| v.position_m).collect();
        std::iter::once(x[x.len() - 1] + lap_m - x[0]).chain(x.windows(2).map(|w| w[0] - w[1])).collect()
    };
    let closest = states.iter().flat_map(gaps).fold(f64::INFINITY, f64::min);
    let leader: std::collections::BTreeMap<u64, f64> = reference.iter().map(|r| (r.step, r.leader.position_m[0])).collect();
    let to_leader = states.iter().filter_map(|s| Some(leader.get(&s.step)? - s.vehicles[0].position_m)).fold(f64::INFINITY, f64::min);
    assert!(to_leader < -0.3, "the first robot's gap to its virtual leader was never below {to_leader} m");
    // Held commands would drive the robots into each other: the braking rule keeps its
    // 0.15 m (less 0.3 mm of encoder quantization).
    assert!(closest >= 0.15 - 3e-4, "robots came {closest} m apart");
    assert_eq!(run["collisions"], 0, "{}", run["collisions"]);
    assert!((run["min_gap_m"].as_f64().unwrap() - closest).abs() < 1e-9, "{} against {closest} from the bag", run["min_gap_m"]);
    assert_eq!(run["vehicle_length_m"], 0.1);
    // `bag eval` reads the ring and the robots' length from the bag's reference.
    let eval = Command::new(common::bin("platoon")).args(["bag", "eval", "--json", bag.to_str().unwrap()]).output().unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let eval = if eval.is_array() { eval[0].clone() } else { eval };
    assert_eq!((eval["min_gap_m"].clone(), eval["collisions"].clone()), (run["min_gap_m"].clone(), run["collisions"].clone()), "{eval}");
    std::fs::remove_dir_all(&dir).ok();
}
