//! Retrain time of the default network (3 inputs, 64 ReLU, 1 output; batch 32, validation
//! split 0.2) for W samples, with the default 25 epochs and the paper's 100 (Table 3), and the learner's prediction time per step for 5
//! vehicles (the fixed-point correction included), with each estimator.
//!
//! `cargo bench -p platoon_control --bench retrain`

use std::time::Instant;

use platoon_plant::metrics::percentile;

use platoon_control::learner::net::{self, NetParams};
use platoon_control::learner::{EstimatorKind, LearnerParams, ResidualLearner};
use platoon_msgs::{PlatoonState, VehicleState};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Samples of the quadratic actuator error with N(0, 1) noise, as the simulator makes them.
fn samples(n: usize, seed: u64) -> Vec<(Vec<f64>, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let q: f64 = rng.gen_range(12.0..28.0);
            let v: f64 = q + rng.gen_range(-1.0..1.0);
            let r: f64 = rng.gen_range(-1.0..1.0);
            let noise: f64 = (0..12).map(|_| rng.gen_range(0.0..1.0)).sum::<f64>() - 6.0;
            (vec![q, v, r], 0.01 * q * q - 3.0 + noise)
        })
        .collect()
}

/// The median of `v`, as the other tables take it.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    percentile(&v, 0.5)
}

fn main() {
    println!("| W (samples) | epochs | median retrain | min | runs |");
    println!("|---|---|---|---|---|");
    for epochs in [25, 100] {
        let params = NetParams { epochs, ..NetParams::default() };
        for (w, runs) in [(20, 50), (80, 50), (200, 20), (400, 20), (2000, 7)] {
            let data = samples(w, 1);
            let times: Vec<f64> = (0..runs)
                .map(|i| {
                    let t = Instant::now();
                    let trained = net::train(&data, &params, None, i);
                    assert!(trained.train_loss.is_finite());
                    t.elapsed().as_secs_f64()
                })
                .collect();
            let min = times.iter().cloned().fold(f64::MAX, f64::min);
            println!("| {w} | {epochs} | {:.2} ms | {:.2} ms | {runs} |", median(times) * 1e3, min * 1e3);
        }
    }

    // Prediction: one step of the learner for 5 vehicles with what it learned from 40 steps.
    println!();
    println!("| prediction | per step, 5 vehicles |");
    println!("|---|---|");
    let offset_free = {
        let mut p = LearnerParams { estimator: EstimatorKind::Rls, feedback_gain: 1.0, ..LearnerParams::default() };
        p.rls.pooled = true;
        p
    };
    for (name, params) in [
        ("net (perl): root of the learned error, secant from the last residual", LearnerParams::default()),
        ("rls", LearnerParams { estimator: EstimatorKind::Rls, ..LearnerParams::default() }),
        ("rls, one map, feedback 1 (offset_free)", offset_free),
        ("observer", LearnerParams { estimator: EstimatorKind::Observer, ..LearnerParams::default() }),
    ] {
        println!("| {name} | {:.2} us |", prediction_s(LearnerParams { min_samples: 2, ..params }) * 1e6);
    }
}

/// Seconds per `ResidualLearner::residual` call for 5 vehicles after 40 steps of learning.
fn prediction_s(params: LearnerParams) -> f64 {
    let mut learner = ResidualLearner::new(params).unwrap();
    let vehicles: Vec<VehicleState> = (1..=5).map(|id| VehicleState { id, speed_mps: 20.0, ..Default::default() }).collect();
    let mut state = PlatoonState { vehicles, ..Default::default() };
    for k in 0..=40 {
        state.step = k;
        for v in &mut state.vehicles {
            v.applied_command_mps = 18.0 + (k as f64 * 0.3).sin() * 3.0 + v.id as f64 * 0.1;
            v.actuator_speed_mps = v.applied_command_mps + 0.01 * v.applied_command_mps.powi(2) - 3.0;
        }
        if let Some(job) = learner.observe(&state) {
            learner.install(job.run());
        }
        learner.residual(&state, &[20.0; 5]);
    }
    // As in a run: the physics commands move from step to step, and each state carries the
    // residual applied at the step before (the fixed point starts from it).
    let n = 20_000;
    let physics: Vec<[f64; 5]> = (0..n).map(|k| [19.0, 20.0, 21.0, 22.0, 23.0].map(|u| u + (k as f64 * 0.05).sin())).collect();
    let t = Instant::now();
    let mut sink = 0.0;
    for u in &physics {
        let (residual, _) = learner.residual(&state, u);
        for (v, r) in state.vehicles.iter_mut().zip(&residual) {
            v.residual_mps = *r;
        }
        sink += residual[0];
    }
    assert!(sink.is_finite() && sink != 0.0, "something was learned");
    t.elapsed().as_secs_f64() / n as f64
}
