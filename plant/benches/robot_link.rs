//! Time per frame of the Zumo link at the PC (`platoon_plant::robots`): a telemetry frame
//! decoded and taken, a command sealed, in version 1 (checksum only) and version 2 (a
//! counter and an HMAC-SHA256 tag each way), and version 2's handshake.
//!
//! `cargo bench -p platoon_plant --bench robot_link`

use std::time::Instant;

use platoon_plant::metrics::percentile;
use platoon_plant::robots::link::{LinkEnd, LinkKey, Security};
use platoon_plant::robots::protocol::{Command, Decoder, Frame, Hello, MotorMode, Telemetry};

const HELLO: Hello = Hello { robot_id: 1, firmware_version: 2, counts_per_rev_x100: 90972, wheel_diameter_um: 39000, challenge: [0; 16] };

fn telemetry(seq: u32) -> Frame {
    Frame::Telemetry(Telemetry { seq, time_ms: 20 * seq, left_counts: 7, right_counts: 7, ir_distance_mm: 90, battery_mv: 5000, status: 0, ack_seq: seq })
}

/// A robot and a PC with the handshake done.
fn pair(security: &Security) -> (LinkEnd, LinkEnd) {
    let (mut robot, hello) = LinkEnd::robot(security.clone(), HELLO);
    let mut pc = LinkEnd::pc(security.clone());
    let mut d = Decoder::default();
    d.push(&hello);
    let reply = pc.open(d.next().unwrap().unwrap()).unwrap().reply;
    if let Some(auth) = reply {
        d.push(&auth);
        robot.open(d.next().unwrap().unwrap()).unwrap();
    }
    (robot, pc)
}

/// Median time [s] of `f` over `runs`.
fn median(runs: usize, mut f: impl FnMut(u32)) -> f64 {
    let mut times: Vec<f64> = (0..runs as u32)
        .map(|i| {
            let t = Instant::now();
            f(i);
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    percentile(&times, 0.5)
}

fn main() {
    let runs = 20_000;
    println!("| link | telemetry decoded and taken | command sealed | handshake (HELLO, AUTH, both keys) | runs |");
    println!("|---|---|---|---|---|");
    for security in [Security::Version1, Security::Version2(LinkKey::generate())] {
        let (mut robot, mut pc) = pair(&security);
        let frames: Vec<Vec<u8>> = (0..runs as u32).map(|k| robot.seal(&telemetry(k)).unwrap()).collect();
        let mut decoder = Decoder::default();
        let take = median(runs, |i| {
            decoder.push(&frames[i as usize]);
            let p = decoder.next().unwrap().unwrap();
            std::hint::black_box(pc.open(p).unwrap());
        });
        let command = Frame::Command(Command { seq: 1, mode: MotorMode::Duty, left: 200, right: 200, watchdog_ms: 300 });
        let seal = median(runs, |_| {
            std::hint::black_box(pc.seal(std::hint::black_box(&command)).unwrap());
        });
        let handshake = median(runs / 10, |_| {
            std::hint::black_box(pair(&security));
        });
        println!("| version {} | {:.2} us | {:.2} us | {:.1} us | {runs} |", security.version(), take * 1e6, seal * 1e6, handshake * 1e6);
    }
}
