//! The paper's Table 2 "Physics" rows, reproduced with `params/reference_code.yaml` and the
//! scenario files `params/paper/scenario1_*.yaml` (controller physics, seed 1,
//! NumPy-compatible noise, IDM_trajectory_1.csv).

mod common;

use platoon::config::RunConfig;
use platoon::nodes::SIM_NODE;
use platoon::pipeline::run;
use platoon_plant::metrics::{evaluate, MetricWindow};

fn physics_on_idm_1(error_model: &str) -> Option<platoon_plant::metrics::RunMetrics> {
    let data = common::reference_data()?;
    let repo = common::repo();
    let scenario = repo.join(format!("params/paper/scenario1_{error_model}.yaml"));
    let mut config = RunConfig { param_files: vec![repo.join("params/reference_code.yaml"), scenario], ..Default::default() };
    let csv = data.join("IDM_trajectory_1.csv");
    config.set(SIM_NODE, "scenario.reference_csv", &format!("{:?}", csv.display().to_string()));
    config.set(SIM_NODE, "sim.seed", "1");
    let params = config.resolve().unwrap();
    let sim = params.sim().unwrap();
    let scenario = sim.scenario().clone();
    let record = run(sim, params.mpc().unwrap(), None).unwrap();
    assert_eq!(record.states.len(), 295, "the reference code runs T - N = 295 steps");
    assert!(record.solutions.iter().all(|s| !s.fallback), "every QP solves");
    Some(evaluate(&record.states, &scenario, MetricWindow::default()))
}

fn check(got: f64, paper: f64, what: &str) {
    // Table 2 prints 4 significant digits for CAE; the maxima with 2 decimals.
    let tol = if paper < 10.0 { 0.005 / paper + 0.002 } else { 0.002 };
    assert!(common::rel(got, paper) <= tol, "{what}: {got} vs the paper's {paper}");
}

#[test]
fn table_2_physics_affine_error() {
    let Some(m) = physics_on_idm_1("affine") else { return };
    check(m.total.cae_p, 3689.0, "CAE_p");
    check(m.total.cae_v, 268.6, "CAE_v");
    check(m.total.max_e_p, 6.96, "max |e_p|");
    check(m.total.max_e_v, 0.59, "max |e_v|");
}

#[test]
fn table_2_physics_quadratic_error() {
    let Some(m) = physics_on_idm_1("quadratic") else { return };
    check(m.total.cae_p, 5503.2, "CAE_p");
    check(m.total.cae_v, 367.7, "CAE_v");
    check(m.total.max_e_p, 8.08, "max |e_p|");
    check(m.total.max_e_v, 0.81, "max |e_v|");
}

#[test]
fn same_seed_is_bit_identical_and_another_seed_differs() {
    let run = |seed: &str| {
        let mut config = RunConfig::default();
        config.set(SIM_NODE, "sim.seed", seed);
        let params = config.resolve().unwrap();
        let sim = params.sim().unwrap();
        let record = run(sim, params.mpc().unwrap(), None).unwrap();
        record.states.iter().flat_map(|s| s.vehicles.iter().map(|v| v.position_m.to_bits())).collect::<Vec<_>>()
    };
    assert_eq!(run("7"), run("7"));
    assert_ne!(run("7"), run("8"));
}
