//! PERL (physics MPC + online residual learning) against the physics MPC alone, on the
//! paper's four tests and on the built-in scenario.

mod common;

use platoon::config::{RunConfig, LEARNER_NODE, SIM_NODE};
use platoon::metrics::{evaluate, MetricWindow, RunMetrics};
use platoon::pipeline::run;

fn metrics(csv: Option<&std::path::Path>, error_model: &str, perl: bool, seed: u32) -> RunMetrics {
    let mut config = RunConfig { param_files: vec![common::repo().join("params/reference_code.yaml")], overrides: vec![] };
    if let Some(csv) = csv {
        config.set(SIM_NODE, "scenario.reference_csv", &format!("{:?}", csv.display().to_string()));
    }
    config.set(SIM_NODE, "sim.error_model.kind", error_model);
    config.set(SIM_NODE, "sim.seed", &seed.to_string());
    config.set(LEARNER_NODE, "seed", &seed.to_string());
    let sim = config.sim().unwrap();
    let scenario = sim.scenario().clone();
    let learner = perl.then(|| config.learner().unwrap());
    let record = run(sim, config.mpc().unwrap(), learner).unwrap();
    evaluate(&record.states, &scenario, MetricWindow::default())
}

fn gap(x: f64, perl: f64) -> f64 {
    (x - perl) / x * 100.0
}

#[test]
fn perl_beats_physics_on_the_four_tests_by_at_least_the_papers_average_gaps() {
    let Some(data) = common::reference_data() else { return };
    let mut gaps_p = Vec::new();
    let mut gaps_v = Vec::new();
    for file in ["IDM_trajectory_1.csv", "OpenACC_trajectory_1.csv"] {
        for error_model in ["affine", "quadratic"] {
            let csv = data.join(file);
            let physics = metrics(Some(&csv), error_model, false, 1);
            let perl = metrics(Some(&csv), error_model, true, 1);
            assert!(perl.total.cae_p < physics.total.cae_p, "{file} {error_model}: CAE_p {} vs {}", perl.total.cae_p, physics.total.cae_p);
            assert!(perl.total.cae_v < physics.total.cae_v, "{file} {error_model}: CAE_v {} vs {}", perl.total.cae_v, physics.total.cae_v);
            gaps_p.push(gap(physics.total.cae_p, perl.total.cae_p));
            gaps_v.push(gap(physics.total.cae_v, perl.total.cae_v));
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    // The paper's Table 2 averages: 58.5% (CAE_p) and 40.1% (CAE_v).
    assert!(mean(&gaps_p) >= 58.5, "CAE_p gaps {gaps_p:?}");
    assert!(mean(&gaps_v) >= 40.1, "CAE_v gaps {gaps_v:?}");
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
