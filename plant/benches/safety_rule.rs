//! Time per step of the plant's braking rule (`platoon_plant::safety`) that every applied
//! command passes: a platoon at 20 m/s with 20 m gaps whose commands keep the gaps (the rule
//! looks ahead and lets them pass), and one whose commands would close them on a stopped
//! vehicle (the rule searches the largest safe command), for 4 and 100 followers of
//! equation (1); and the robot bridge's case, 3 robots of a 10 ms first-order lag at
//! 0.6 m/s, 0.25 m apart, a command every 80 ms that arrives within 10 ms.
//!
//! `cargo bench -p platoon_plant --bench safety_rule`

use std::time::Instant;

use platoon_plant::metrics::percentile;
use platoon_plant::safety::{Follower, Lag, SafetyLayer, SafetyParams, Timing};
use platoon_plant::vehicle::VehicleKinematics;

fn at(position_m: f64, speed_mps: f64) -> VehicleKinematics {
    VehicleKinematics { position_m, speed_mps, acceleration_mps2: 0.0 }
}

/// Median time of one `limit` call [s] over `runs`, with the interventions it made.
fn time(params: SafetyParams, platoon: &[Follower], command_mps: f64, leader: VehicleKinematics, timing: Timing, runs: usize) -> (f64, u64) {
    let mut layer = SafetyLayer::new(params).unwrap();
    let commands = vec![command_mps; platoon.len()];
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(layer.limit(std::hint::black_box(&commands), leader, platoon, timing));
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    (percentile(&times, 0.5), layer.interventions / runs as u64)
}

fn main() {
    let runs = 20_000;
    println!("| followers | lag | commands | median per step | lowered per step | runs |");
    println!("|---|---|---|---|---|---|");
    for followers in [4, 100] {
        let platoon: Vec<Follower> = (0..followers)
            .map(|i| Follower {
                now: at(-20.0 * (i as f64 + 1.0), 20.0),
                lag: Lag::Equation1 { tau_s: 0.15 },
                actuator_error_mps: -3.0,
                previous_actuator_mps: 17.0,
            })
            .collect();
        for (what, leader) in [("keep the gaps", at(0.0, 20.0)), ("close on a stopped vehicle", at(0.0, 0.0))] {
            let (median_s, lowered) = time(SafetyParams::default(), &platoon, 20.0, leader, Timing { period_s: 0.1, delay_s: 0.0 }, runs);
            println!("| {followers} | equation (1) | {what} | {:.2} us | {lowered} | {runs} |", median_s * 1e6);
        }
    }
    let robots: Vec<Follower> = (0..3)
        .map(|i| Follower { now: at(-0.25 * (i as f64 + 1.0), 0.6), lag: Lag::FirstOrder { tau_s: 0.01 }, actuator_error_mps: 0.0, previous_actuator_mps: 0.6 })
        .collect();
    let params = SafetyParams { gap_min_m: 0.15, max_decel_mps2: 2.0 };
    for (what, leader) in [("keep the gaps", at(0.0, 0.6)), ("close on a stopped robot", at(0.0, 0.0))] {
        let (median_s, lowered) = time(params, &robots, 0.6, leader, Timing { period_s: 0.08, delay_s: 0.01 }, runs);
        println!("| 3 | first order | {what} | {:.2} us | {lowered} | {runs} |", median_s * 1e6);
    }
}
