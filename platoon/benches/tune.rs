//! Configurations per second of `platoon tune` on the paper-sized built-in scenario (295
//! steps, I = 4, N = 5), one seed, with 1 and 2 threads, for each controller.
//!
//! `cargo bench -p platoon --bench tune`

use std::path::Path;
use std::time::Instant;

use platoon::tune::Space;

fn main() {
    println!("| controller | configurations | threads | wall time | configurations/s |");
    println!("|---|---|---|---|---|");
    for (controller, n) in [("physics", 32), ("perl", 16), ("nn", 16)] {
        let text = format!(
            "controller: {controller}\nsearch: {{method: lhs, budget: {n}, seed: 1}}\nparameters:\n  platoon_mpc_node.weights.position: {{min: 0.01, max: 1.0, log: true}}\n  platoon_mpc_node.weights.speed: {{min: 0.1, max: 10.0, log: true}}\nobjective: cae_p + 10 * cae_v\n"
        );
        let space = Space::parse(Path::new("bench.yaml"), &text).unwrap();
        let configs = space.configurations().unwrap();
        space.check(&configs).unwrap();
        for jobs in [1, 2] {
            let t = Instant::now();
            let evals = space.evaluate(&configs, &[1], jobs, |_| ());
            let elapsed = t.elapsed().as_secs_f64();
            assert!(evals.iter().all(|e| e.error.is_none()), "every run completes");
            println!("| {controller} | {n} | {jobs} | {elapsed:.2} s | {:.1} |", n as f64 / elapsed);
        }
    }
}
