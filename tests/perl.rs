//! PERL (physics MPC + online residual learning) against the physics MPC alone, on the
//! paper's four tests and on the built-in scenario.

mod common;

use platoon::config::RunConfig;
use platoon::controllers::Controller;
use platoon::nodes::{LEARNER_NODE, SIM_NODE};
use platoon::pipeline::run;
use platoon::sweep::run_controller;
use platoon_plant::metrics::ErrorMetrics as RunTotals;
use platoon_plant::metrics::{evaluate, MetricWindow, RunMetrics};

fn metrics(csv: Option<&std::path::Path>, error_model: &str, perl: bool, seed: u32) -> RunMetrics {
    let mut config = RunConfig { param_files: vec![common::repo().join("params/reference_code.yaml")], ..Default::default() };
    if let Some(csv) = csv {
        config.set(SIM_NODE, "scenario.reference_csv", &format!("{:?}", csv.display().to_string()));
    }
    config.set(SIM_NODE, "sim.error_model.kind", error_model);
    config.set(SIM_NODE, "sim.seed", &seed.to_string());
    config.set(LEARNER_NODE, "seed", &seed.to_string());
    let params = config.resolve().unwrap();
    let sim = params.sim().unwrap();
    let scenario = sim.scenario().clone();
    let learner = perl.then(|| params.learner().unwrap());
    let record = run(sim, params.mpc().unwrap(), learner).unwrap();
    evaluate(&record.states, &scenario, MetricWindow::default())
}

fn gap(x: f64, perl: f64) -> f64 {
    (x - perl) / x * 100.0
}

#[test]
fn table_2_perl_beats_physics_and_nn_in_every_test_by_at_least_the_papers_average_gaps() {
    let Some((tests, results)) = common::paper_table() else { return };
    let mean = |v: &[RunTotals], f: fn(&RunTotals) -> f64| v.iter().map(f).sum::<f64>() / v.len() as f64;
    let (mut gaps, mut gaps_nn) = (vec![], vec![]);
    for (t, test) in tests.iter().enumerate() {
        let [physics, nn, perl] = [0, 1, 2].map(|m| (mean(&results[t][m], |e| e.cae_p), mean(&results[t][m], |e| e.cae_v)));
        assert!(perl.0 < physics.0 && perl.0 < nn.0, "{}: CAE_p PERL {} physics {} NN {}", test.name, perl.0, physics.0, nn.0);
        assert!(perl.1 < physics.1 && perl.1 < nn.1, "{}: CAE_v PERL {} physics {} NN {}", test.name, perl.1, physics.1, nn.1);
        gaps.push((gap(physics.0, perl.0), gap(physics.1, perl.1)));
        gaps_nn.push((gap(nn.0, perl.0), gap(nn.1, perl.1)));
    }
    let avg = |g: &[(f64, f64)]| (g.iter().map(|x| x.0).sum::<f64>() / 4.0, g.iter().map(|x| x.1).sum::<f64>() / 4.0);
    let (p, v) = avg(&gaps);
    assert!(p >= 58.5 && v >= 40.1, "PERL vs physics: {p:.1}% / {v:.1}% (paper 58.5% / 40.1%)");
    let (p, v) = avg(&gaps_nn);
    assert!(p >= 58.4 && v >= 47.7, "PERL vs NN: {p:.1}% / {v:.1}% (paper 58.4% / 47.7%)");
}

#[test]
fn perl_beats_physics_on_the_built_in_scenario_for_several_seeds() {
    for seed in [1, 2, 3] {
        for error_model in ["affine", "quadratic"] {
            let physics = metrics(None, error_model, false, seed);
            let perl = metrics(None, error_model, true, seed);
            assert!(perl.total.cae_p < 0.6 * physics.total.cae_p, "seed {seed} {error_model}: {} vs {}", perl.total.cae_p, physics.total.cae_p);
            assert!(perl.total.cae_v < physics.total.cae_v, "seed {seed} {error_model}: {} vs {}", perl.total.cae_v, physics.total.cae_v);
        }
    }
}

#[test]
fn with_an_ideal_actuator_perl_stays_close_to_physics() {
    // Nothing to learn: the residual must not make things much worse.
    let physics = metrics(None, "none", false, 1);
    let perl = metrics(None, "none", true, 1);
    assert!(perl.total.cae_p < physics.total.cae_p + 50.0, "{} vs {}", perl.total.cae_p, physics.total.cae_p);
}

#[test]
fn perl_and_nn_runs_with_the_same_seed_are_bit_identical() {
    let bits = |m: RunTotals| [m.cae_p, m.cae_v, m.mse_p].map(f64::to_bits);
    for name in ["perl", "nn"] {
        let controller = Controller::by_name(name).unwrap();
        let run_once = |seed: u32| bits(run_controller(&RunConfig::default(), controller, seed).unwrap().metrics);
        assert_eq!(run_once(4), run_once(4), "{name}");
        assert_ne!(run_once(4), run_once(5), "{name}");
    }
}
