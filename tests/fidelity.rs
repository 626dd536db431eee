//! The paper's Table 2 "Physics" rows, reproduced with `params/reference_code.yaml` and the
//! scenario files `params/paper/scenario1_*.yaml` (controller physics, seed 1,
//! NumPy-compatible noise), on IDM_trajectory_1.csv and on the built-in IDM generator.

mod common;

use platoon::config::RunConfig;
use platoon::nodes::SIM_NODE;
use platoon::pipeline::run;
use platoon_plant::metrics::{evaluate, MetricWindow};

/// Scenario 1's physics run with `error_model`: on the paper's IDM_trajectory_1.csv when
/// `from_file` (`None` and the test skipped without the data), else on the built-in IDM
/// generator with that file's parameters (300 rows, headway 1.6 s), which reproduces it to
/// its two decimals (tests/scenarios.rs), so the check runs without any file.
fn physics_on_idm_1(error_model: &str, from_file: bool) -> Option<platoon_plant::metrics::RunMetrics> {
    let repo = common::repo();
    let scenario = repo.join(format!("params/paper/scenario1_{error_model}.yaml"));
    let mut config = RunConfig { param_files: vec![repo.join("params/reference_code.yaml"), scenario], ..Default::default() };
    if from_file {
        let csv = common::reference_data_for_part("the check on IDM_trajectory_1.csv (the generator's ran)")?.join("IDM_trajectory_1.csv");
        config.set(SIM_NODE, "scenario.reference_csv", &format!("{:?}", csv.display().to_string()));
    } else {
        config.set(SIM_NODE, "scenario.reference_csv", "\"\"");
        config.set(SIM_NODE, "scenario.idm.rows", "300");
    }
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

/// The four totals of Table 2's Physics row against the paper's, on the file and on the
/// generator.
fn table_2_physics(error_model: &str, paper: [f64; 4]) {
    for from_file in [false, true] {
        let Some(m) = physics_on_idm_1(error_model, from_file) else { continue };
        let source = if from_file { "IDM_trajectory_1.csv" } else { "the IDM generator" };
        check(m.total.cae_p, paper[0], &format!("CAE_p on {source}"));
        check(m.total.cae_v, paper[1], &format!("CAE_v on {source}"));
        check(m.total.max_e_p, paper[2], &format!("max |e_p| on {source}"));
        check(m.total.max_e_v, paper[3], &format!("max |e_v| on {source}"));
    }
}

#[test]
fn table_2_physics_affine_error() {
    table_2_physics("affine", [3689.0, 268.6, 6.96, 0.59]);
}

#[test]
fn table_2_physics_quadratic_error() {
    table_2_physics("quadratic", [5503.2, 367.7, 8.08, 0.81]);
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
