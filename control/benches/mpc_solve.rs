//! MPC solve time per step, median and p99, for I followers and horizon N, for each QP
//! backend and formulation, in one run so the ratios are fair. Closed loop on the built-in
//! IDM scenario (I + 1 vehicles, quadratic actuator error), so the solver sees realistic
//! data. The time is `MpcCore::solve`'s own: the QP's data update and the solve. A second
//! table drives the leader's speed through a swing of +-15 m/s (up to 19 m/s^2 asked of the
//! followers, against limits of +-5), so many constraints are active and change every step:
//! the active-set backend's hard case.
//!
//! `cargo bench -p platoon_control --bench mpc_solve [-- I,N ...]`

use platoon_control::mpc::{Backend, Formulation, MpcCore, MpcInput, MpcParams, SolverParams};
use platoon_plant::metrics::percentile;
use platoon_plant::SimNodeParams;

/// Solve times [s] of a closed-loop run of `steps` steps, and the mean iterations.
fn run(followers: usize, horizon: usize, backend: Backend, formulation: Formulation, steps: u64, swing: bool) -> (Vec<f64>, f64) {
    let mut p = SimNodeParams::default();
    if swing {
        p.scenario.idm.leader_amplitude_mps = 15.0;
    }
    p.scenario.idm.vehicles = followers + 1;
    p.scenario.idm.rows = steps as usize + horizon + 1;
    p.sim.steps = steps;
    p.sim.preview_steps = horizon + 1;
    let (mut sim, _) = p.build().expect("scenario");
    let solver = SolverParams { backend, ..SolverParams::default() };
    let mut mpc = MpcCore::new(MpcParams { horizon, formulation, solver, ..MpcParams::default() }).expect("params");
    let mut times = Vec::new();
    let mut iterations = 0u64;
    while !sim.is_finished() {
        let input = MpcInput::from_msgs(mpc.params(), &sim.state(), &sim.reference()).expect("input");
        let sol = mpc.solve(&input).expect("solve");
        times.push(sol.solve_time_s);
        iterations += sol.iterations as u64;
        sim.apply(&sol.speed_command_mps, None).expect("apply");
    }
    assert_eq!(mpc.backend(), Some((backend, formulation)), "the backend asked for");
    let mean_iter = iterations as f64 / times.len() as f64;
    times.sort_by(f64::total_cmp);
    (times, mean_iter)
}

fn main() {
    let mut sizes: Vec<(usize, usize)> = std::env::args()
        .skip(1)
        .filter(|a| a.contains(','))
        .map(|a| {
            let (i, n) = a.split_once(',').expect("I,N");
            (i.parse().expect("I"), n.parse().expect("N"))
        })
        .collect();
    if sizes.is_empty() {
        for i in [4, 20, 100] {
            for n in [5, 10, 20, 50] {
                sizes.push((i, n));
            }
        }
    }
    // Warm the CPU and caches so the first row is measured like the others.
    run(4, 5, Backend::Clarabel, Formulation::Sparse, 300, false);
    for swing in [false, true] {
        if swing {
            println!();
            println!("Leader swinging by +-15 m/s:");
            println!();
        }
        table(&sizes, swing);
    }
}

fn table(sizes: &[(usize, usize)], swing: bool) {
    let variants = [(Backend::Clarabel, Formulation::Sparse), (Backend::Clarabel, Formulation::Condensed), (Backend::ActiveSet, Formulation::Condensed)];
    println!("| I | N | backend | formulation | steps | median | p99 | mean iterations |");
    println!("|---|---|---|---|---|---|---|---|");
    for &(i, n) in sizes {
        for (backend, f) in variants {
            // Bounded work per row: fewer steps for the big problems.
            let steps = if i * n >= 2000 {
                30
            } else if i * n >= 400 {
                100
            } else {
                300
            };
            let (t, it) = run(i, n, backend, f, steps, swing);
            println!(
                "| {i} | {n} | {} | {} | {steps} | {:.1} us | {:.1} us | {it:.1} |",
                param_schema::spelled(&backend),
                param_schema::spelled(&f),
                percentile(&t, 0.5) * 1e6,
                percentile(&t, 0.99) * 1e6
            );
        }
    }
}
