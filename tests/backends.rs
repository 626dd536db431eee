//! The MPC's QP backends on every step of the paper's four tests (reference-code physics,
//! seeds 1-5): the active-set backend, which `auto` picks there, against Clarabel solved to
//! tight tolerances, and Table 2's physics numbers the same with either backend.

mod common;

use platoon::config::RunConfig;
use platoon::controllers::Controller;
use platoon::nodes::{MPC_NODE, SIM_NODE};
use platoon::paper_table::{paper_tests, test_config};
use platoon::pipeline::run;
use platoon_control::mpc::{Backend, MpcCore, MpcInput, MpcParams, SolveStatus, SolverParams};
use platoon_plant::metrics::{evaluate, MetricWindow};

/// The configurations of the four tests, physics controller, one per seed.
fn configs() -> Option<Vec<(String, RunConfig)>> {
    let data = common::reference_data()?;
    let repo = common::repo();
    let base = RunConfig { param_files: vec![repo.join("params/reference_code.yaml")], ..Default::default() };
    let tests = paper_tests(&repo.join("params/paper"), Some(&data.join("IDM_trajectory_1.csv")), Some(&data.join("OpenACC_trajectory_1.csv")));
    let mut out = Vec::new();
    for test in &tests {
        for seed in 1..=5 {
            let mut config = test_config(&base, test).unwrap();
            config.set(SIM_NODE, "sim.seed", &seed.to_string());
            config.add_controller(Controller::by_name("physics").unwrap());
            out.push((format!("{}, seed {seed}", test.name), config));
        }
    }
    Some(out)
}

#[test]
fn on_every_step_of_the_papers_four_tests_active_set_agrees_with_clarabel() {
    let Some(configs) = configs() else { return };
    let (mut steps, mut relaxed, mut worst) = (0, 0, 0.0f64);
    for (name, mut config) in configs {
        let params = config.prepare(Controller::by_name("physics").unwrap()).unwrap();
        let mut sim = params.sim().unwrap();
        let mut reference = MpcCore::new(params.mpc.clone()).unwrap();
        let mut clarabel = MpcCore::new(MpcParams { solver: SolverParams::reference(), ..params.mpc.clone() }).unwrap();
        let mut active = MpcCore::new(params.mpc.clone()).unwrap();
        while !sim.is_finished() {
            let input = MpcInput::from_msgs(reference.params(), &sim.state(), &sim.reference()).unwrap();
            let driven = reference.solve(&input).unwrap();
            let (c, a) = (clarabel.solve(&input).unwrap(), active.solve(&input).unwrap());
            assert_eq!(active.backend().map(|b| b.0), Some(Backend::ActiveSet), "{name}: auto picks the active set here");
            // Infeasible hard problems are infeasible for both (then Clarabel solves the
            // relaxed one for either).
            assert_eq!(a.status, driven.status, "{name}, step {}", input.step);
            let (expected, tol) = match driven.status {
                SolveStatus::Relaxed => {
                    relaxed += 1;
                    (&driven, 1e-9)
                }
                _ => {
                    assert_eq!(c.status, SolveStatus::Solved, "{name}, step {}: tight Clarabel", input.step);
                    (&c, 1e-6)
                }
            };
            let d = a.speed_command_mps.iter().zip(&expected.speed_command_mps).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
            assert!(d < tol, "{name}, step {}: {:?} vs Clarabel {:?}", input.step, a.speed_command_mps, expected.speed_command_mps);
            worst = worst.max(d);
            steps += 1;
            sim.apply(&driven.speed_command_mps, None).unwrap();
        }
    }
    println!("{steps} steps ({relaxed} with an infeasible hard problem), largest difference {worst:e} m/s");
    assert_eq!(steps, 20 * 295);
}

#[test]
fn table_2_physics_is_the_same_with_either_backend() {
    let Some(configs) = configs() else { return };
    for (name, mut config) in configs {
        let mut metrics = Vec::new();
        for backend in ["clarabel", "auto"] {
            config.set(MPC_NODE, "solver.backend", &format!("{backend:?}"));
            let params = config.prepare(Controller::by_name("physics").unwrap()).unwrap();
            let sim = params.sim().unwrap();
            let scenario = sim.scenario().clone();
            let record = run(sim, params.mpc().unwrap(), None).unwrap();
            metrics.push(evaluate(&record.states, &scenario, MetricWindow::default()).total);
        }
        let (c, a) = (&metrics[0], &metrics[1]);
        for (what, x, y) in [("CAE_p", c.cae_p, a.cae_p), ("CAE_v", c.cae_v, a.cae_v), ("max e_p", c.max_e_p, a.max_e_p), ("max e_v", c.max_e_v, a.max_e_v)] {
            // Table 2 prints 4 significant digits; the runs agree far below that.
            assert!(common::rel(y, x) < 1e-6, "{name}: {what} {y} with auto vs {x} with Clarabel");
        }
    }
}
