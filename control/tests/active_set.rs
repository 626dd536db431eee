//! The dual active-set backend against analytic solutions of small QPs, and against
//! Clarabel (tight tolerances) on thousands of random platoon QPs, feasible and infeasible.

use platoon_control::mpc::active_set::{ActiveSetBackend, ActiveSetSettings, NotApplicable};
use platoon_control::mpc::clarabel::ClarabelBackend;
use platoon_control::mpc::qp::{PlatoonQp, Problem, Qp, Triplets};
use platoon_control::mpc::{ControlChangeCost, Formulation, MpcInput, MpcParams, QpBackend, ReferenceWindow, SolveStatus, SolverParams, Weights};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SETTINGS: ActiveSetSettings = ActiveSetSettings { max_iter: 10_000, tol_feas: 1e-10, warm_start: true };

/// `minimize 1/2 x' P x + q' x` s.t. `A x <= b`, P given as its upper triangle.
fn qp(n: usize, p: &[(usize, usize, f64)], q: &[f64], a: &[Vec<(usize, f64)>], b: &[f64]) -> Qp {
    let mut pm = Triplets::new((n, n), true);
    for &(r, c, v) in p {
        pm.push(r, c, v);
    }
    let mut am = Triplets::new((a.len(), n), false);
    for (r, row) in a.iter().enumerate() {
        for &(c, v) in row {
            am.push(r, c, v);
        }
    }
    Qp { n_eq: 0, n_ineq: a.len(), p: pm, a: am, q: q.to_vec(), b: b.to_vec() }
}

fn solve(problem: &Qp) -> (SolveStatus, Vec<f64>, u32) {
    let mut backend = ActiveSetBackend::new(problem, SETTINGS).expect("applicable");
    let s = backend.solve(problem).unwrap();
    (s.status, s.x.to_vec(), s.iterations)
}

fn assert_close(x: &[f64], expected: &[f64], tol: f64) {
    for (a, b) in x.iter().zip(expected) {
        assert!((a - b).abs() <= tol, "{x:?} vs {expected:?}");
    }
}

#[test]
fn without_active_rows_the_solution_is_the_unconstrained_minimizer() {
    // P = [[4, 1], [1, 3]], q = [1, 2]: x = -P^-1 q = [-1/11, -7/11].
    let problem = qp(2, &[(0, 0, 4.0), (0, 1, 1.0), (1, 1, 3.0)], &[1.0, 2.0], &[vec![(0, 1.0)]], &[10.0]);
    let (status, x, iterations) = solve(&problem);
    assert_eq!((status, iterations), (SolveStatus::Solved, 0));
    assert_close(&x, &[-1.0 / 11.0, -7.0 / 11.0], 1e-14);
}

#[test]
fn projection_onto_a_box_clamps_each_coordinate() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..200 {
        let n = rng.gen_range(1..12);
        let c: Vec<f64> = (0..n).map(|_| rng.gen_range(-3.0..3.0)).collect();
        let p: Vec<_> = (0..n).map(|i| (i, i, 1.0)).collect();
        let q: Vec<f64> = c.iter().map(|c| -c).collect();
        // x_i <= 1 and -x_i <= 1.
        let rows: Vec<_> = (0..n).flat_map(|i| [vec![(i, 1.0)], vec![(i, -1.0)]]).collect();
        let (status, x, _) = solve(&qp(n, &p, &q, &rows, &vec![1.0; 2 * n]));
        assert_eq!(status, SolveStatus::Solved);
        assert_close(&x, &c.iter().map(|c| c.clamp(-1.0, 1.0)).collect::<Vec<_>>(), 1e-13);
    }
}

#[test]
fn projection_onto_halfspaces_matches_the_closed_form() {
    // One halfspace a'x <= beta: x = c - max(0, a'c - beta) / |a|^2 a. The row couples all
    // blocks (the identity Hessian has one per variable).
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..200 {
        let n = rng.gen_range(1..10);
        let c: Vec<f64> = (0..n).map(|_| rng.gen_range(-3.0..3.0)).collect();
        let a: Vec<f64> = (0..n).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let beta = rng.gen_range(-1.0..1.0);
        let p: Vec<_> = (0..n).map(|i| (i, i, 1.0)).collect();
        let q: Vec<f64> = c.iter().map(|c| -c).collect();
        let row: Vec<_> = a.iter().copied().enumerate().collect();
        // The same row twice and scaled: dependent rows must not disturb the solution.
        let rows = vec![row.clone(), row.iter().map(|&(i, v)| (i, 2.0 * v)).collect()];
        let (status, x, _) = solve(&qp(n, &p, &q, &rows, &[beta, 2.0 * beta]));
        assert_eq!(status, SolveStatus::Solved);
        let ac: f64 = a.iter().zip(&c).map(|(a, c)| a * c).sum();
        let aa: f64 = a.iter().map(|a| a * a).sum();
        let t = (ac - beta).max(0.0) / aa;
        assert_close(&x, &c.iter().zip(&a).map(|(c, a)| c - t * a).collect::<Vec<_>>(), 1e-12);
    }
}

#[test]
fn contradicting_rows_are_infeasible() {
    let p = [(0, 0, 1.0), (1, 1, 1.0)];
    // x0 <= -1 and x0 >= 1.
    assert_eq!(solve(&qp(2, &p, &[0.0, 0.0], &[vec![(0, 1.0)], vec![(0, -1.0)]], &[-1.0, -1.0])).0, SolveStatus::Infeasible);
    // x0 + x1 <= 0, x0 >= 1, x1 >= 1: each pair is feasible, the three are not.
    let rows = [vec![(0, 1.0), (1, 1.0)], vec![(0, -1.0)], vec![(1, -1.0)]];
    assert_eq!(solve(&qp(2, &p, &[0.0, 0.0], &rows, &[0.0, -1.0, -1.0])).0, SolveStatus::Infeasible);
    // With x0 + x1 <= 2 it is feasible, at exactly (1, 1).
    let (status, x, _) = solve(&qp(2, &p, &[0.0, 0.0], &rows, &[2.0, -1.0, -1.0]));
    assert_eq!(status, SolveStatus::Solved);
    assert_close(&x, &[1.0, 1.0], 1e-14);
}

#[test]
fn a_semidefinite_block_is_accepted_only_where_no_row_reaches_it() {
    // Variables 0 and 1 only in (x0 + x1)^2; variable 2 bounded: x2 >= 1 with cost (x2 - 3)^2.
    let p = [(0, 0, 2.0), (0, 1, 2.0), (1, 1, 2.0), (2, 2, 2.0)];
    let (status, x, _) = solve(&qp(3, &p, &[0.0, 0.0, -6.0], &[vec![(2, 1.0)]], &[2.0]));
    assert_eq!(status, SolveStatus::Solved);
    // The minimum-norm minimizer of the free block, and x2 at its bound.
    assert_close(&x, &[0.0, 0.0, 2.0], 1e-8);
    // A linear cost along the block's null space leaves the QP unbounded below.
    assert_eq!(solve(&qp(3, &p, &[1.0, -1.0, -6.0], &[vec![(2, 1.0)]], &[2.0])).0, SolveStatus::Infeasible);
    // A row on the semidefinite block: the backend does not apply.
    let touched = qp(3, &p, &[0.0; 3], &[vec![(0, 1.0)]], &[1.0]);
    assert!(matches!(ActiveSetBackend::new(&touched, SETTINGS), Err(NotApplicable::Singular(0 | 1))));
}

#[test]
fn an_indefinite_hessian_is_refused_and_the_iteration_limit_is_reported() {
    // -x0^2 is not convex: no factor, with or without rows.
    let indefinite = qp(2, &[(0, 0, -1.0), (1, 1, 1.0)], &[0.0; 2], &[vec![(1, 1.0)]], &[1.0]);
    assert!(matches!(ActiveSetBackend::new(&indefinite, SETTINGS), Err(NotApplicable::Singular(0))));
    // The box projection needs one change of the active set per clamped coordinate.
    let p: Vec<_> = (0..4).map(|i| (i, i, 1.0)).collect();
    let rows: Vec<_> = (0..4).map(|i| vec![(i, 1.0)]).collect();
    let problem = qp(4, &p, &[-2.0; 4], &rows, &[1.0; 4]);
    let mut limited = ActiveSetBackend::new(&problem, ActiveSetSettings { max_iter: 2, ..SETTINGS }).unwrap();
    assert_eq!(limited.solve(&problem).unwrap().status, SolveStatus::MaxIterations);
    let (status, x, iterations) = solve(&problem);
    assert_eq!((status, iterations), (SolveStatus::Solved, 4));
    assert_close(&x, &[1.0; 4], 1e-14);
}

#[test]
fn a_warm_start_from_the_solution_needs_no_iteration() {
    let p = [(0, 0, 1.0), (1, 1, 1.0)];
    let rows = [vec![(0, 1.0), (1, 1.0)], vec![(0, -1.0)]];
    let problem = qp(2, &p, &[-3.0, -3.0], &rows, &[1.0, 0.0]);
    let mut backend = ActiveSetBackend::new(&problem, SETTINGS).unwrap();
    let first = backend.solve(&problem).unwrap();
    assert!(first.iterations > 0);
    let x = first.x.to_vec();
    // x0 + x1 <= 1 holds with equality at the solution; x0 >= 0 does not.
    assert_eq!(backend.active_rows(), [0]);
    let again = backend.solve(&problem).unwrap();
    assert_eq!((again.status, again.iterations), (SolveStatus::Solved, 0));
    assert_close(again.x, &x, 1e-15);
    assert_close(&x, &[0.5, 0.5], 1e-14);
}

/// The cost `1/2 x' P x + q' x` and the largest row violation `max(A x - b)` at `x`.
fn objective_and_violation(qp: &Qp, x: &[f64]) -> (f64, f64) {
    let mut f: f64 = qp.q.iter().zip(x).map(|(a, b)| a * b).sum();
    for ((&r, &c), &v) in qp.p.rows.iter().zip(&qp.p.cols).zip(&qp.p.vals) {
        f += if r == c { 0.5 * v * x[r] * x[r] } else { v * x[r] * x[c] };
    }
    let mut ax = vec![0.0; qp.n_ineq];
    for ((&r, &c), &v) in qp.a.rows.iter().zip(&qp.a.cols).zip(&qp.a.vals) {
        ax[r] += v * x[c];
    }
    (f, ax.iter().zip(&qp.b).map(|(a, b)| a - b).fold(f64::NEG_INFINITY, f64::max))
}

/// A platoon MPC problem: a leader at constant acceleration, followers on their reference
/// gaps plus errors of a random size (large ones make the hard problem infeasible).
fn random_problem(rng: &mut ChaCha8Rng) -> (MpcParams, MpcInput) {
    let vehicles = rng.gen_range(1..=6);
    let horizon = rng.gen_range(2..=10);
    let log = |rng: &mut ChaCha8Rng, lo: f64, hi: f64| 10f64.powf(rng.gen_range(lo..hi));
    let params = MpcParams {
        horizon,
        tau_s: (0..if rng.gen_bool(0.5) { 1 } else { vehicles }).map(|_| rng.gen_range(0.1..0.8)).collect(),
        weights: Weights { position: log(rng, -2.0, 1.0), speed: log(rng, -1.0, 1.0), acceleration: log(rng, -2.0, 0.0), control_change: log(rng, -2.0, 0.0) },
        control_change_cost: if rng.gen_bool(0.5) { ControlChangeCost::SumOfSquares } else { ControlChangeCost::SquareOfSum },
        constrain_terminal_state: rng.gen_bool(0.5),
        gap_min_m: rng.gen_range(2.0..8.0),
        gap_max_m: rng.gen_range(40.0..100.0),
        speed_min_mps: rng.gen_range(0.0..5.0),
        speed_max_mps: rng.gen_range(25.0..40.0),
        accel_min_mps2: -rng.gen_range(2.0..6.0),
        accel_max_mps2: rng.gen_range(2.0..6.0),
        ..MpcParams::default()
    };
    let dt_s = [0.1, 0.2, 0.5][rng.gen_range(0..3)];
    let len = params.reference_len();
    let (v_leader, a_leader) = (rng.gen_range(8.0..24.0), rng.gen_range(-1.0..1.0));
    let at = |n: usize, offset: f64| {
        let t = n as f64 * dt_s;
        (offset + v_leader * t + 0.5 * a_leader * t * t, v_leader + a_leader * t)
    };
    let leader_position_m = (0..len).map(|n| at(n, 0.0).0).collect();
    let gap = rng.gen_range(8.0..30.0);
    // Errors around the reference, small to large; or (kinds 3 and 4) each follower closing
    // in just beyond d_min or falling back just inside d_max, which braking or accelerating
    // within the limits may not repair.
    let kind = [0, 1, 2, 3, 3, 4, 4][rng.gen_range(0..7)];
    let mut input = MpcInput { step: 0, dt_s, leader_position_m, ..Default::default() };
    let mut ahead = (0.0, v_leader);
    for i in 1..=vehicles {
        let offset = -(i as f64) * gap;
        input.reference.push(ReferenceWindow {
            position_m: (0..len).map(|n| at(n, offset).0).collect(),
            speed_mps: (0..len).map(|n| at(n, offset).1).collect(),
            acceleration_mps2: vec![a_leader; len],
        });
        let (position, speed) = match kind {
            0..=2 => {
                let (position_error, speed_error) = [(0.3, 0.5), (3.0, 2.0), (10.0, 6.0)][kind];
                (offset + rng.gen_range(-position_error..position_error), v_leader + rng.gen_range(-speed_error..speed_error))
            }
            3 => (ahead.0 - params.gap_min_m - rng.gen_range(1.0..8.0), ahead.1 + rng.gen_range(1.0..8.0)),
            _ => (ahead.0 - params.gap_max_m + rng.gen_range(1.0..8.0), ahead.1 - rng.gen_range(1.0..8.0)),
        };
        ahead = (position, speed);
        input.state.push([position, speed, rng.gen_range(-2.0..2.0)]);
        input.previous_input_mps.push(speed + rng.gen_range(-1.0..1.0));
    }
    (params, input)
}

#[test]
fn on_random_platoon_qps_the_active_set_backend_agrees_with_clarabel() {
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let (mut feasible, mut infeasible, mut inconclusive, mut not_applicable, mut worst) = (0, 0, 0, 0, 0.0f64);
    let mut flat = 0;
    let instances = 6000;
    for k in 0..instances {
        let (params, input) = random_problem(&mut rng);
        params.validate().unwrap();
        let tau = if params.tau_s.len() == 1 { vec![params.tau_s[0]; input.state.len()] } else { params.tau_s.clone() };
        let mut condensed = PlatoonQp::new(&params, Formulation::Condensed, &tau, input.dt_s, Problem::Hard);
        let mut sparse = PlatoonQp::new(&params, Formulation::Sparse, &tau, input.dt_s, Problem::Hard);
        // A bound no input can move is violated: both backends are spared the problem.
        if !condensed.fill(&params, &input) {
            assert!(!sparse.fill(&params, &input));
            continue;
        }
        assert!(sparse.fill(&params, &input));
        let settings = ActiveSetSettings { warm_start: false, ..SETTINGS };
        // Only q4 (sum of all increments)^2 with the terminal state constrained leaves the
        // last inputs of several vehicles without a definite cost, while x[N]'s
        // acceleration bounds involve them: there the backend must refuse.
        let singular = params.control_change_cost == ControlChangeCost::SquareOfSum && params.constrain_terminal_state && input.state.len() > 1;
        let mut active = match ActiveSetBackend::new(&condensed.qp, settings) {
            Err(NotApplicable::Singular(_)) if singular => {
                not_applicable += 1;
                continue;
            }
            other => other.unwrap_or_else(|e| panic!("instance {k}: {e}")),
        };
        assert!(!singular, "instance {k}: the backend took a semidefinite problem");
        let a = active.solve(&condensed.qp).unwrap();
        let a_commands = condensed.first_commands(a.x, &input.previous_input_mps);
        let mut clarabel = ClarabelBackend::new(&sparse.qp, &SolverParams::reference()).unwrap();
        let c = clarabel.solve(&sparse.qp).unwrap();
        let c_commands = sparse.first_commands(c.x, &input.previous_input_mps);
        match c.status {
            SolveStatus::Solved => {
                assert_eq!(a.status, SolveStatus::Solved, "instance {k}: Clarabel solved it");
                let d = a_commands.iter().zip(&c_commands).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                if d >= 1e-6 {
                    // Where the optimum is flat, Clarabel's tolerances allow commands further
                    // off: then the active-set point must be feasible and no worse.
                    let clarabel_inputs: Vec<f64> = sparse.input_values(c.x);
                    let (fa, va) = objective_and_violation(&condensed.qp, a.x);
                    let (fc, _) = objective_and_violation(&condensed.qp, &clarabel_inputs);
                    assert!(
                        va <= 1e-9 && fa <= fc + 1e-12 * fc.abs(),
                        "instance {k}: {a_commands:?} (cost {fa}, violation {va:e}) vs Clarabel {c_commands:?} (cost {fc})"
                    );
                    flat += 1;
                } else {
                    worst = worst.max(d);
                }
                feasible += 1;
            }
            SolveStatus::Infeasible => {
                assert_eq!(a.status, SolveStatus::Infeasible, "instance {k}: Clarabel found it infeasible");
                infeasible += 1;
            }
            _ => inconclusive += 1,
        }
    }
    println!("{feasible} feasible, {infeasible} infeasible, {inconclusive} where Clarabel ended otherwise, {not_applicable} not for this backend; largest difference {worst:e} m/s, {flat} flat optima");
    assert!(feasible >= 2000 && infeasible >= 400, "{feasible} feasible, {infeasible} infeasible");
    assert!(inconclusive <= feasible / 100 && flat <= feasible / 100, "{inconclusive} inconclusive, {flat} flat optima");
}

#[test]
fn a_warm_started_closed_loop_gives_the_cold_solutions() {
    // Consecutive problems of one shape that drift: the warm start changes the path, not the
    // solution.
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let (mut params, mut input) = random_problem(&mut rng);
    params.control_change_cost = ControlChangeCost::SumOfSquares;
    let tau = vec![params.tau_s[0]; input.state.len()];
    let mut qp = PlatoonQp::new(&params, Formulation::Condensed, &tau, input.dt_s, Problem::Hard);
    let mut warm = ActiveSetBackend::new(&qp.qp, SETTINGS).unwrap();
    let mut cold = ActiveSetBackend::new(&qp.qp, ActiveSetSettings { warm_start: false, ..SETTINGS }).unwrap();
    let (mut warm_iterations, mut cold_iterations) = (0, 0);
    for _ in 0..200 {
        for s in &mut input.state {
            s[0] += rng.gen_range(-0.5..0.5);
            s[1] += rng.gen_range(-0.3..0.3);
        }
        if !qp.fill(&params, &input) {
            continue;
        }
        let w = warm.solve(&qp.qp).unwrap();
        let (ws, wx, wi) = (w.status, w.x.to_vec(), w.iterations);
        let c = cold.solve(&qp.qp).unwrap();
        assert_eq!(ws, c.status);
        if ws == SolveStatus::Solved {
            assert_close(&wx, c.x, 1e-9);
        }
        (warm_iterations, cold_iterations) = (warm_iterations + wi, cold_iterations + c.iterations);
    }
    assert!(warm_iterations <= cold_iterations, "warm {warm_iterations}, cold {cold_iterations}");
}

#[test]
fn auto_takes_the_active_set_where_it_applies_and_clarabel_elsewhere_and_a_forced_one_is_refused() {
    use platoon_control::mpc::{Backend, MpcCore};
    let mut rng = ChaCha8Rng::seed_from_u64(18);
    let (mut params, mut input) = random_problem(&mut rng);
    // Two followers or more, and a reference long enough for the terminal state.
    while input.state.len() < 2 || !params.constrain_terminal_state {
        (params, input) = random_problem(&mut rng);
    }
    let core = |params: &MpcParams, backend| {
        let mut core = MpcCore::new(MpcParams { solver: SolverParams { backend, ..params.solver }, ..params.clone() }).unwrap();
        let result = core.solve(&input).map(|_| ());
        (core.backend(), result)
    };
    // The paper's control change with the terminal state constrained: the last inputs share
    // one cost, and x[N]'s acceleration bounds involve each of them.
    let semidefinite = MpcParams { control_change_cost: ControlChangeCost::SquareOfSum, constrain_terminal_state: true, ..params.clone() };
    let (backend, result) = core(&semidefinite, Backend::Auto);
    assert_eq!((backend, result), (Some((Backend::Clarabel, Formulation::Sparse)), Ok(())));
    let (_, result) = core(&semidefinite, Backend::ActiveSet);
    let error = result.unwrap_err();
    assert_eq!(error.key(), Some("solver.backend"), "{error}");
    assert!(error.to_string().contains("singular"), "{error}");
    let definite = MpcParams { control_change_cost: ControlChangeCost::SumOfSquares, ..semidefinite };
    assert_eq!(core(&definite, Backend::Auto), (Some((Backend::ActiveSet, Formulation::Condensed)), Ok(())));
    assert_eq!(core(&definite, Backend::Clarabel), (Some((Backend::Clarabel, Formulation::Sparse)), Ok(())));
}
