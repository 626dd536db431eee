//! The MPC against solutions computed independently of its sparse QP: the objective of
//! equation (19) written as a plain function of the absolute commands, its Hessian and
//! gradient taken from that function (exact for a quadratic), and the minimizer from a
//! dense pseudo-inverse. Plus active constraints, infeasibility (the relaxed problem and
//! the fallback) and invalid input.

use nalgebra::{DMatrix, DVector};
use platoon_control::mpc::ReferenceWindow;
use platoon_control::mpc::{ControlChangeCost, Formulation, MpcCore, MpcInput, MpcParams, PreviousInput};
use platoon_msgs::PlatoonCommand;

const DT: f64 = 0.1;

/// A platoon of `n` followers cruising near 20 m/s with a wavy reference, far from bounds.
fn input(n: usize, len: usize) -> MpcInput {
    let mut inp = MpcInput { step: 0, dt_s: DT, ..Default::default() };
    let lead_speed = |k: usize| 20.0 + 0.8 * (0.4 * k as f64).sin();
    let mut p = 30.0 * n as f64;
    inp.leader_position_m = (0..len)
        .map(|k| {
            let x = p;
            p += lead_speed(k) * DT;
            x
        })
        .collect();
    for i in 0..n {
        let offset = 30.0 * (n - 1 - i) as f64;
        let speed: Vec<f64> = (0..len).map(|k| 20.0 + 0.5 * (0.3 * k as f64 + i as f64).cos()).collect();
        let mut pos = Vec::new();
        let mut x = offset;
        for v in &speed {
            pos.push(x);
            x += v * DT;
        }
        let acc: Vec<f64> = (0..len).map(|k| if k + 1 < len { (speed[k + 1] - speed[k]) / DT } else { 0.0 }).collect();
        inp.state.push([offset + 0.7 - 0.3 * i as f64, 19.6 + 0.2 * i as f64, 0.1]);
        inp.previous_input_mps.push(19.8 + 0.1 * i as f64);
        inp.reference.push(ReferenceWindow { position_m: pos, speed_mps: speed, acceleration_mps2: acc });
    }
    inp
}

/// Equation (19) evaluated directly: predicted states from x[0] with x[n+1] = A x[n] + B u[n],
/// state cost on n = 1..N-1, control-change cost as configured. `u` is N x I, time-major.
fn objective(p: &MpcParams, inp: &MpcInput, u: &[f64]) -> f64 {
    let n_veh = inp.state.len();
    let h = p.horizon;
    let w = p.weights;
    let tau = p.tau_s[0];
    let mut cost = 0.0;
    let mut sum_du = 0.0;
    for i in 0..n_veh {
        let [mut pos, mut vel, mut acc] = inp.state[i];
        let r = &inp.reference[i];
        let mut prev = inp.previous_input_mps[i];
        for n in 0..h {
            let un = u[n * n_veh + i];
            let du = un - prev;
            prev = un;
            match p.control_change_cost {
                ControlChangeCost::SumOfSquares => cost += w.control_change * du * du,
                ControlChangeCost::SquareOfSum => sum_du += du,
            }
            // x[n+1]
            let (np, nv, na) = (pos + vel * DT + acc * DT * DT / 2.0, vel + acc * DT, DT / tau * (un - vel));
            pos = np;
            vel = nv;
            acc = na;
            let k = n + 1;
            if k < h {
                let (ep, ev, ea) = (pos - r.position_m[k], vel - r.speed_mps[k], acc - r.acceleration_mps2[k]);
                cost += w.position * ep * ep + w.speed * ev * ev + w.acceleration * ea * ea;
            }
        }
    }
    cost + w.control_change * sum_du * sum_du
}

/// Minimizer of the unconstrained quadratic `objective` (minimum-norm where it is flat).
fn dense_minimizer(p: &MpcParams, inp: &MpcInput) -> Vec<f64> {
    let n = p.horizon * inp.state.len();
    let f = |u: &DVector<f64>| objective(p, inp, u.as_slice());
    let zero = DVector::zeros(n);
    let f0 = f(&zero);
    let unit = |i: usize| {
        let mut e = DVector::zeros(n);
        e[i] = 1.0;
        e
    };
    let fi: Vec<f64> = (0..n).map(|i| f(&unit(i))).collect();
    let mut hess = DMatrix::zeros(n, n);
    let mut grad = DVector::zeros(n);
    for i in 0..n {
        // f(e_i) - f(0) = g_i + H_ii / 2, f(-e_i) - f(0) = -g_i + H_ii / 2
        let fm = f(&(-unit(i)));
        grad[i] = (fi[i] - fm) / 2.0;
        for j in 0..n {
            let fij = f(&(unit(i) + unit(j)));
            hess[(i, j)] = fij - fi[i] - fi[j] + f0;
        }
    }
    let pinv = hess.pseudo_inverse(1e-9).unwrap();
    (-(pinv * grad)).as_slice().to_vec()
}

fn paper_params() -> MpcParams {
    MpcParams { horizon: 6, ..MpcParams::default() }
}

fn assert_first_commands_match(p: MpcParams, vehicles: usize) {
    let inp = input(vehicles, p.horizon + 1);
    let expected = dense_minimizer(&p, &inp);
    for formulation in [Formulation::Sparse, Formulation::Condensed] {
        let mut mpc = MpcCore::new(MpcParams { formulation, ..p.clone() }).unwrap();
        let sol = mpc.solve(&inp).unwrap();
        assert_eq!(sol.status.code(), PlatoonCommand::STATUS_SOLVED);
        assert!(!sol.fallback);
        for (i, (got, want)) in sol.speed_command_mps.iter().zip(&expected).enumerate() {
            assert!((got - want).abs() < 1e-6, "{formulation:?}, vehicle {}: {got} vs dense {want}", i + 1);
        }
    }
}

#[test]
fn paper_form_matches_the_dense_solution_of_equation_19() {
    assert_first_commands_match(paper_params(), 3);
}

#[test]
fn reference_code_form_matches_the_dense_solution() {
    let p = MpcParams {
        horizon: 5,
        control_change_cost: ControlChangeCost::SquareOfSum,
        previous_input: PreviousInput::ActuatorSpeed,
        constrain_terminal_state: false,
        ..MpcParams::default()
    };
    assert_first_commands_match(p, 4);
}

#[test]
fn heavier_control_change_weight_changes_the_command() {
    let inp = input(2, 7);
    let mut light = MpcCore::new(paper_params()).unwrap();
    let mut p = paper_params();
    p.weights.control_change = 50.0;
    let mut heavy = MpcCore::new(p).unwrap();
    let a = light.solve(&inp).unwrap().speed_command_mps;
    let b = heavy.solve(&inp).unwrap().speed_command_mps;
    // A heavy change penalty keeps the command nearer u_prev.
    for i in 0..2 {
        assert!((b[i] - inp.previous_input_mps[i]).abs() < (a[i] - inp.previous_input_mps[i]).abs());
    }
}

#[test]
fn an_active_speed_limit_holds_in_the_prediction() {
    // Horizon 3 and only a speed cost: u[0] alone decides v[2], which wants 25 m/s.
    let mut p = MpcParams { horizon: 3, ..MpcParams::default() };
    p.weights.position = 0.0;
    p.weights.acceleration = 0.0;
    p.weights.control_change = 1e-4;
    let mut inp = input(1, p.horizon + 1);
    // The reference asks for 25 m/s; the limit is 20.0 m/s (below what a_max allows, 20.11).
    inp.reference[0].speed_mps.iter_mut().for_each(|v| *v = 25.0);
    p.speed_max_mps = 20.0;
    let mut mpc = MpcCore::new(p.clone()).unwrap();
    let sol = mpc.solve(&inp).unwrap();
    assert!(!sol.fallback);
    let condensed = MpcCore::new(MpcParams { formulation: Formulation::Condensed, ..p.clone() }).unwrap().solve(&inp).unwrap();
    assert!((condensed.speed_command_mps[0] - sol.speed_command_mps[0]).abs() < 1e-6);
    let [_, v0, a0] = inp.state[0];
    let v1 = v0 + a0 * DT;
    let a1 = DT / p.tau_s[0] * (sol.speed_command_mps[0] - v0);
    let v2 = v1 + a1 * DT;
    assert!(v2 <= 20.0 + 1e-6, "v[2] = {v2}");
    assert!(v2 > 20.0 - 1e-4, "the limit should be active, v[2] = {v2}");
    // Without the limit the command is higher.
    p.speed_max_mps = 50.0;
    let free = MpcCore::new(p).unwrap().solve(&inp).unwrap();
    assert!(free.speed_command_mps[0] > sol.speed_command_mps[0] + 0.1);
}

/// Follower 2 sits 1 m behind follower 1 and is 5.4 m/s faster: x[1] is fixed, its gap
/// below d_min, so no command satisfies the hard constraints.
fn unrecoverable_gap() -> MpcInput {
    let mut inp = input(2, paper_params().horizon + 1);
    inp.state[1][0] = inp.state[0][0] - 1.0;
    inp.state[1][1] = 25.0;
    inp
}

#[test]
fn an_unrecoverable_gap_is_solved_relaxed_braking_at_the_emergency_deceleration_or_a_min() {
    // The emergency deceleration off (a_min itself), as the paper's MPC, and on (the
    // default, -8 m/s^2): braking at a_min could not stop follower 2 d_min behind follower 1.
    for (emergency, hardest_mps2) in [(-5.0, -5.0), (-8.0, -8.0)] {
        let p = MpcParams { accel_emergency_mps2: emergency, ..paper_params() };
        let mut mpc = MpcCore::new(p.clone()).unwrap();
        let sol = mpc.solve(&unrecoverable_gap()).unwrap();
        assert!(!sol.fallback);
        assert_eq!(sol.status.code(), PlatoonCommand::STATUS_RELAXED);
        // The gap's price outweighs every other term, braking beyond a_min's included:
        // follower 2 brakes as hard as the floor lets the lag model brake, a = (dt/tau)(u - v).
        let hardest = 25.0 + hardest_mps2 * p.tau_s[0] / DT;
        assert!((sol.speed_command_mps[1] - hardest).abs() < 1e-4, "emergency {emergency}: {:?}", sol.speed_command_mps);
        // So the command flags it full braking, and only it: the plant applies no positive
        // learned residual there; and emergency braking where it goes beyond a_min.
        assert_eq!(sol.full_braking, [false, true]);
        assert_eq!(sol.emergency_braking, [false, emergency < p.accel_min_mps2]);
        // The solver recovers on the next feasible input.
        let ok = mpc.solve(&input(2, p.horizon + 1)).unwrap();
        assert_eq!(ok.status.code(), PlatoonCommand::STATUS_SOLVED);
        assert_eq!(ok.emergency_braking, [false, false]);
    }
}

#[test]
fn behind_a_leader_braking_harder_than_a_min_the_followers_brake_as_hard_as_stopping_takes() {
    // Two followers 20 m apart at 27.8 m/s behind a leader whose reference brakes at 8 m/s^2
    // from step 2 on: braking at a_min (5) keeps d_min over the 5 steps, not to a stop.
    let (v, decel, len) = (27.8, 8.0, paper_params().horizon + 1);
    let mut inp = input(2, len);
    let speed = |k: usize| if k < 2 { v } else { v - decel * DT * (k - 2) as f64 };
    let positions = |start: f64| (0..len).scan(start, |x, k| Some(std::mem::replace(x, *x + speed(k) * DT))).collect::<Vec<f64>>();
    let acceleration = || (0..len).map(|k| (speed(k + 1) - speed(k)) / DT).collect::<Vec<f64>>();
    inp.leader_position_m = positions(40.0);
    (inp.leader_speed_mps, inp.leader_acceleration_mps2) = ((0..len).map(speed).collect(), acceleration());
    for (i, start) in [20.0, 0.0].into_iter().enumerate() {
        let position_m = positions(start);
        let acceleration_mps2 = acceleration();
        inp.reference[i] = ReferenceWindow { position_m, speed_mps: (0..len).map(speed).collect(), acceleration_mps2 };
        inp.state[i] = [start, v, 0.0];
        inp.previous_input_mps[i] = v;
    }
    // The first follower must stop 5 m behind where the leader stops, 20 m ahead of it and
    // braking at 8: from the next step, v^2 / (2 (20 - 5 - v dt + v^2 / 16)).
    let needed = v * v / (2.0 * (20.0 - 5.0 - v * DT + v * v / (2.0 * decel)));
    assert!(needed > 5.0 && needed < 8.0, "{needed}");
    let tau = paper_params().tau_s[0];
    let on = MpcCore::new(paper_params()).unwrap().solve(&inp).unwrap();
    assert!((on.speed_command_mps[0] - (v - needed * tau / DT)).abs() < 1e-9, "{:?}", on.speed_command_mps);
    // The second follows the first braking so, and is braked too; both flagged.
    assert_eq!(on.emergency_braking, [true, true]);
    // With the emergency deceleration off, the MPC as the paper has it: at most a_min.
    let off = MpcCore::new(MpcParams { accel_emergency_mps2: -5.0, ..paper_params() }).unwrap().solve(&inp).unwrap();
    assert_eq!(off.emergency_braking, [false, false]);
    assert!(off.speed_command_mps[0] > on.speed_command_mps[0] + 1.0, "{:?} {:?}", off.speed_command_mps, on.speed_command_mps);
}

#[test]
fn where_the_hard_problem_is_feasible_the_relaxed_ones_give_its_solution() {
    use platoon_control::mpc::{clarabel::ClarabelBackend, qp::PlatoonQp, qp::Problem, QpBackend, SolverParams, RELAXED_MAX_STEP_FRACTION};
    for formulation in [Formulation::Sparse, Formulation::Condensed] {
        let p = MpcParams { formulation, ..paper_params() };
        let inp = input(3, p.horizon + 1);
        let hard = MpcCore::new(p.clone()).unwrap().solve(&inp).unwrap();
        assert_eq!(hard.status.code(), PlatoonCommand::STATUS_SOLVED);
        assert_eq!(hard.full_braking, [false; 3]);
        for problem in [Problem::Relaxed, Problem::Emergency] {
            let mut qp = PlatoonQp::new(&p, formulation, &[p.tau_s[0]; 3], DT, problem);
            assert!(qp.fill(&p, &inp));
            let solver = SolverParams { max_step_fraction: RELAXED_MAX_STEP_FRACTION, ..p.solver };
            let mut backend = ClarabelBackend::new(&qp.qp, &solver).unwrap();
            let sol = backend.solve(&qp.qp).unwrap();
            assert!(sol.status.usable(), "{formulation:?} {problem:?}: {:?} after {} iterations", sol.status, sol.iterations);
            let relaxed = qp.first_commands(sol.x, &inp.previous_input_mps);
            for (a, b) in relaxed.iter().zip(&hard.speed_command_mps) {
                assert!((a - b).abs() < 1e-6, "{formulation:?} {problem:?}: {relaxed:?} vs {:?}", hard.speed_command_mps);
            }
        }
    }
}

#[test]
fn without_relaxation_the_fallback_keeps_a_stoppable_speed_within_the_acceleration_limits() {
    let mut p = paper_params();
    p.relaxation.enabled = false;
    let inp = unrecoverable_gap();
    let sol = MpcCore::new(p.clone()).unwrap().solve(&inp).unwrap();
    assert!(sol.fallback);
    assert_eq!(sol.status.code(), PlatoonCommand::STATUS_INFEASIBLE);
    // Follower 2: the speed v from which, reacting 2 dt late and braking at a_min, it stops
    // d_min behind follower 1 braking at a_min from its speed.
    let decel = -p.accel_min_mps2;
    let (gap, ahead) = (inp.state[0][0] - inp.state[1][0], inp.state[0][1]);
    let v = sol.speed_command_mps[1];
    assert!(v < inp.state[1][1] && v > 0.0, "{v}");
    let residual = 2.0 * DT * v + v * v / (2.0 * decel) - (gap - p.gap_min_m + ahead * ahead / (2.0 * decel));
    assert!(residual.abs() < 1e-9, "{residual}");
    // Follower 1, far behind the leader: its reference speed of the next step.
    assert_eq!(sol.speed_command_mps[0], inp.reference[0].speed_mps[1]);
    assert_eq!(sol.full_braking, [false, false]);

    // 10 m/s faster still, follower 2 cannot slow to that speed within a_min: the fallback
    // brakes at the emergency deceleration (at a_min where that is off), and says so.
    let mut faster = inp.clone();
    faster.state[1][1] += 10.0;
    for emergency in [p.accel_min_mps2, p.accel_emergency_mps2] {
        let p = MpcParams { accel_emergency_mps2: emergency, ..p.clone() };
        let sol = MpcCore::new(p.clone()).unwrap().solve(&faster).unwrap();
        let hardest = faster.state[1][1] + emergency * p.tau_s[0] / DT;
        assert!(sol.fallback && (sol.speed_command_mps[1] - hardest).abs() < 1e-9, "{:?}", sol.speed_command_mps);
        assert_eq!(sol.full_braking, [false, true]);
        assert_eq!(sol.emergency_braking, [false, emergency < p.accel_min_mps2]);
    }
}

#[test]
fn a_follower_closing_on_a_standing_vehicle_slows_below_v_min_without_relaxation() {
    // The leader stands 7.5 m ahead; the follower does 5 m/s = v_min and its reference stops.
    let mut p = paper_params();
    p.relaxation.enabled = false;
    let len = p.horizon + 1;
    let inp = MpcInput {
        step: 0,
        dt_s: DT,
        state: vec![[0.0, 5.0, 0.0]],
        previous_input_mps: vec![5.0],
        leader_position_m: vec![7.5; len],
        reference: vec![ReferenceWindow { position_m: vec![-20.0; len], speed_mps: vec![0.0; len], acceleration_mps2: vec![0.0; len] }],
        ..Default::default()
    };
    // At 5 m/s it could not stop (2 dt v + v^2/(2A) = 3.5 m > 2.5 m of room): the lower
    // speed bound gives way, the hard problem stays feasible and the follower brakes.
    let sol = MpcCore::new(p.clone()).unwrap().solve(&inp).unwrap();
    assert_eq!(sol.status.code(), PlatoonCommand::STATUS_SOLVED, "{sol:?}");
    assert!(sol.speed_command_mps[0] < 1.0, "{:?}", sol.speed_command_mps);
    // With room to stop from v_min, v_min holds as the paper has it.
    let far = MpcInput { leader_position_m: vec![30.0; len], ..inp };
    let sol = MpcCore::new(p).unwrap().solve(&far).unwrap();
    assert_eq!(sol.status.code(), PlatoonCommand::STATUS_SOLVED);
    assert!(sol.speed_command_mps[0] >= 5.0 - 1e-6, "{:?}", sol.speed_command_mps);
}

#[test]
fn a_stopped_follower_too_close_to_the_vehicle_ahead_stands_instead_of_backing_up() {
    use platoon_control::mpc::{clarabel::ClarabelBackend, qp::PlatoonQp, qp::Problem, QpBackend, SolverParams, RELAXED_MAX_STEP_FRACTION};
    // It stands 1 m behind a standing leader (d_min = 2 m: the hard problem is infeasible),
    // its reference 20 m behind the leader.
    let p = paper_params();
    let len = p.horizon + 1;
    let inp = MpcInput {
        step: 0,
        dt_s: DT,
        state: vec![[0.0, 0.0, 0.0]],
        previous_input_mps: vec![0.0],
        leader_position_m: vec![1.0; len],
        reference: vec![ReferenceWindow { position_m: vec![-19.0; len], speed_mps: vec![0.0; len], acceleration_mps2: vec![0.0; len] }],
        ..Default::default()
    };
    let sol = MpcCore::new(p.clone()).unwrap().solve(&inp).unwrap();
    assert_eq!(sol.status.code(), PlatoonCommand::STATUS_RELAXED, "{sol:?}");
    // Its speed two steps on is (dt/tau) dt u: u < 0 would back it up, towards its reference.
    assert!(sol.speed_command_mps[0].abs() < 1e-6, "{:?}", sol.speed_command_mps);
    // The relaxed problem without the standstill row does back it up: the speed's slack is
    // cheaper than the position error.
    let mut qp = PlatoonQp::new(&p, p.formulation, &p.tau_s, DT, Problem::Relaxed);
    assert!(qp.fill(&p, &inp));
    let solver = SolverParams { max_step_fraction: RELAXED_MAX_STEP_FRACTION, ..p.solver };
    let mut backend = ClarabelBackend::new(&qp.qp, &solver).unwrap();
    let backing = qp.first_commands(backend.solve(&qp.qp).unwrap().x, &inp.previous_input_mps);
    assert!(backing[0] < -1.0, "{backing:?}");
}

#[test]
fn invalid_messages_are_refused_before_the_solver() {
    let p = MpcParams::default();
    let mut state = platoon_msgs::PlatoonState { step: 3, ..Default::default() };
    let mut reference = platoon_msgs::PlatoonReference { step: 3, dt_s: 0.1, ..Default::default() };
    reference.leader.position_m = vec![100.0; 6];
    for id in 1..=2u32 {
        state.vehicles.push(platoon_msgs::VehicleState { id, position_m: 50.0 - 20.0 * id as f64, speed_mps: 20.0, ..Default::default() });
        reference.followers.push(platoon_msgs::VehicleReference { id, position_m: vec![0.0; 6], speed_mps: vec![20.0; 6], acceleration_mps2: vec![0.0; 6] });
    }
    assert!(MpcInput::from_msgs(&p, &state, &reference).is_ok());
    let mut bad = state.clone();
    bad.vehicles[1].speed_mps = f64::NAN;
    let e = MpcInput::from_msgs(&p, &bad, &reference).unwrap_err().to_string();
    assert!(e.contains("state of vehicle 2 contains NaN"), "{e}");
    // Finite but implausible: a corrupt message, not a measurement.
    let mut bad = state.clone();
    bad.vehicles[0].acceleration_mps2 = 1e300;
    let e = MpcInput::from_msgs(&p, &bad, &reference).unwrap_err().to_string();
    assert!(e.contains("state of vehicle 1 contains 1e300 (beyond ±1e3)"), "{e}");
    let mut bad = reference.clone();
    bad.leader.position_m[2] = -f64::INFINITY;
    let e = MpcInput::from_msgs(&p, &state, &bad).unwrap_err().to_string();
    assert!(e.contains("leader reference position contains -inf"), "{e}");
    let mut bad = state.clone();
    bad.vehicles.pop();
    assert!(MpcInput::from_msgs(&p, &bad, &reference).unwrap_err().to_string().contains("state has 1 vehicles"));
    let mut short = reference.clone();
    short.followers[0].speed_mps.truncate(3);
    assert!(MpcInput::from_msgs(&p, &state, &short).unwrap_err().to_string().contains("has 3 entries, the horizon needs 6"));
    let mut other = reference.clone();
    other.step = 4;
    assert!(MpcInput::from_msgs(&p, &state, &other).is_err());
}

#[test]
fn out_of_range_parameters_are_refused_with_key_and_range() {
    let p = MpcParams { horizon: 1, ..MpcParams::default() };
    assert_eq!(MpcCore::new(p).unwrap_err().to_string(), "parameter horizon = 1 is out of range: [2, 200] steps");
    let p = MpcParams { gap_min_m: 90.0, ..MpcParams::default() };
    assert!(MpcCore::new(p).unwrap_err().to_string().contains("gap_min_m = 90.0"));
}
