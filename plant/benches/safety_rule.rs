//! Time per step of the plant's braking rule (`platoon_plant::safety`) that every applied
//! command passes: a platoon at 20 m/s with 20 m gaps whose commands keep the gaps (the rule
//! looks ahead and lets them pass), and one whose commands would close them on a stopped
//! vehicle (the rule searches the largest safe command), for 4 and 100 followers.
//!
//! `cargo bench -p platoon_plant --bench safety_rule`

use std::time::Instant;

use platoon_plant::metrics::percentile;
use platoon_plant::safety::{Follower, SafetyLayer, SafetyParams};
use platoon_plant::vehicle::VehicleKinematics;

fn at(position_m: f64, speed_mps: f64) -> VehicleKinematics {
    VehicleKinematics { position_m, speed_mps, acceleration_mps2: 0.0 }
}

/// Median time of one `limit` call [s] over `runs`, with the interventions it made.
fn time(followers: usize, leader: VehicleKinematics, runs: usize) -> (f64, u64) {
    let mut layer = SafetyLayer::new(SafetyParams::default()).unwrap();
    let platoon: Vec<Follower> = (0..followers).map(|i| Follower { now: at(-20.0 * (i as f64 + 1.0), 20.0), tau_s: 0.15, actuator_error_mps: -3.0 }).collect();
    let commands = vec![20.0; followers];
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(layer.limit(std::hint::black_box(&commands), leader, &platoon, 0.1));
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    (percentile(&times, 0.5), layer.interventions / runs as u64)
}

fn main() {
    println!("| followers | commands | median per step | lowered per step | runs |");
    println!("|---|---|---|---|---|");
    for followers in [4, 100] {
        for (what, leader) in [("keep the gaps", at(0.0, 20.0)), ("close on a stopped vehicle", at(0.0, 0.0))] {
            let runs = 20_000;
            let (median_s, lowered) = time(followers, leader, runs);
            println!("| {followers} | {what} | {:.2} us | {lowered} | {runs} |", median_s * 1e6);
        }
    }
}
