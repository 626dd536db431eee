//! Sparse QP formulation of the platoon MPC, solved with Clarabel.
//!
//! Decision variables, per follower i (blocks in platoon order):
//! `e[n] = x[n] - x_ref[k+n]` for the predicted states n = 1..=M (position, speed,
//! acceleration) and `w[n] = u[n] - u_prev` for the inputs n = 0..N-1.
//! The dynamics of equation (2) are equality constraints, (20)-(22) are inequalities.
//! In these error coordinates the linear cost is zero and only the right-hand side `b`
//! changes from step to step, so one Clarabel solver is set up once and reused with
//! `update_b`. Why sparse rather than the condensed form of equation (23): see BENCHMARKS.md.
//!
//! Cost, as in equations (19) and (23): `sum_{n=1}^{N-1} sum_i q1 e_p^2 + q2 e_v^2 + q3 e_a^2`
//! (n = 0 is the measured state, a constant; Omega's last block is zero) plus the
//! control-change term chosen by [`ControlChangeCost`].

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus,
    SupportedConeT,
};
use platoon_msgs::{PlatoonCommand, PlatoonReference, PlatoonState};
use serde::{Deserialize, Serialize};

/// How the control change `du = u[n] - u[n-1]` is penalized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlChangeCost {
    /// `q4 * sum_n sum_i du^2`, equation (19).
    SumOfSquares,
    /// `q4 * (sum_n sum_i du)^2`, as the reference implementation codes it.
    SquareOfSum,
}

/// What `u_prev` (`U_{k-1}` of equation 12) is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PreviousInput {
    /// The speed command applied in the previous step (the paper).
    AppliedCommand,
    /// The speed the actuator actually produced (the reference implementation).
    ActuatorSpeed,
}

/// Cost weights q1..q4 of equation (19).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Weights {
    /// q1, on position error [1/m^2]. Range [0, 1e6].
    pub position: f64,
    /// q2, on speed error [1/(m/s)^2]. Range [0, 1e6].
    pub speed: f64,
    /// q3, on acceleration error [1/(m/s^2)^2]. Range [0, 1e6].
    pub acceleration: f64,
    /// q4, on control change [1/(m/s)^2]. Range [0, 1e6].
    pub control_change: f64,
}

impl Default for Weights {
    fn default() -> Self {
        Self { position: 0.1, speed: 1.0, acceleration: 0.1, control_change: 0.1 }
    }
}

/// Clarabel settings exposed as parameters; the rest keep Clarabel's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverParams {
    /// Maximum interior-point iterations [-]. Range [1, 1000].
    pub max_iter: u32,
    /// Absolute duality-gap tolerance [-]. Range [1e-12, 1e-2].
    pub tol_gap_abs: f64,
    /// Relative duality-gap tolerance [-]. Range [1e-12, 1e-2].
    pub tol_gap_rel: f64,
    /// Feasibility tolerance [-]. Range [1e-12, 1e-2].
    pub tol_feas: f64,
    /// Iterative refinement of the KKT solves. Off is 30-40% faster here with first
    /// inputs unchanged to 1e-9 m/s (BENCHMARKS.md).
    pub iterative_refinement: bool,
}

impl Default for SolverParams {
    fn default() -> Self {
        Self {
            max_iter: 100,
            tol_gap_abs: 1e-8,
            tol_gap_rel: 1e-8,
            tol_feas: 1e-8,
            iterative_refinement: false,
        }
    }
}

/// Parameters of the MPC. Defaults follow the paper's equations; `params/reference_code.yaml`
/// selects the reference implementation's variants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MpcParams {
    /// Prediction horizon N [steps]. Range [2, 200].
    pub horizon: usize,
    /// Time constant tau of the model per follower [s]; one value applies to all.
    /// Range (0, 100].
    pub tau_s: Vec<f64>,
    pub weights: Weights,
    pub control_change_cost: ControlChangeCost,
    pub previous_input: PreviousInput,
    /// Also constrain the state x[N] that only the last input moves (the paper's (24) does;
    /// the reference code predicts only x[1..N-1]).
    pub constrain_terminal_state: bool,
    /// d_min of (20) [m]. Range [0, 1000], < gap_max_m.
    pub gap_min_m: f64,
    /// d_max of (20) [m]. Range (0, 10000].
    pub gap_max_m: f64,
    /// v_min of (21) [m/s]. Range [-100, 100], < speed_max_mps.
    pub speed_min_mps: f64,
    /// v_max of (21) [m/s]. Range [-100, 200].
    pub speed_max_mps: f64,
    /// a_min of (22) [m/s^2]. Range [-100, 0].
    pub accel_min_mps2: f64,
    /// a_max of (22) [m/s^2]. Range [0, 100].
    pub accel_max_mps2: f64,
    pub solver: SolverParams,
}

impl Default for MpcParams {
    fn default() -> Self {
        Self {
            horizon: 5,
            tau_s: vec![0.15],
            weights: Weights::default(),
            control_change_cost: ControlChangeCost::SumOfSquares,
            previous_input: PreviousInput::AppliedCommand,
            constrain_terminal_state: true,
            gap_min_m: 5.0,
            gap_max_m: 80.0,
            speed_min_mps: 5.0,
            speed_max_mps: 50.0,
            accel_min_mps2: -5.0,
            accel_max_mps2: 5.0,
            solver: SolverParams::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MpcError {
    #[error("parameter {key} = {value} is out of range: {allowed}")]
    Parameter { key: &'static str, value: String, allowed: String },
    #[error("invalid input at step {step}: {message}")]
    Input { step: u64, message: String },
    #[error("the solver refused the problem: {0}")]
    Setup(String),
}

impl MpcError {
    /// The parameter the error is about, if it is about one.
    pub fn key(&self) -> Option<&str> {
        match self {
            MpcError::Parameter { key, .. } => Some(key),
            _ => None,
        }
    }
}

impl MpcParams {
    /// Predicted states carried as variables: x[1..=M].
    fn predicted_states(&self) -> usize {
        if self.constrain_terminal_state {
            self.horizon
        } else {
            self.horizon - 1
        }
    }

    /// Reference entries (steps k..k+M) an input must carry.
    pub fn reference_len(&self) -> usize {
        self.predicted_states() + 1
    }

    pub fn validate(&self) -> Result<(), MpcError> {
        fn err(key: &'static str, value: impl std::fmt::Debug, allowed: &str) -> MpcError {
            MpcError::Parameter { key, value: format!("{value:?}"), allowed: allowed.into() }
        }
        let within = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        if !(2..=200).contains(&self.horizon) {
            return Err(err("horizon", self.horizon, "[2, 200] steps"));
        }
        if self.tau_s.is_empty() || self.tau_s.iter().any(|t| !(*t > 0.0 && *t <= 100.0)) {
            return Err(err("tau_s", &self.tau_s, "non-empty, each in (0, 100] s"));
        }
        let w = &self.weights;
        for (key, v) in [
            ("weights.position", w.position),
            ("weights.speed", w.speed),
            ("weights.acceleration", w.acceleration),
            ("weights.control_change", w.control_change),
        ] {
            if !within(v, 0.0, 1e6) {
                return Err(err(key, v, "[0, 1e6]"));
            }
        }
        if !within(self.gap_max_m, f64::MIN_POSITIVE, 10_000.0) {
            return Err(err("gap_max_m", self.gap_max_m, "(0, 10000] m"));
        }
        if !within(self.gap_min_m, 0.0, 1000.0) || self.gap_min_m >= self.gap_max_m {
            return Err(err("gap_min_m", self.gap_min_m, "[0, 1000] m and < gap_max_m"));
        }
        if !within(self.speed_max_mps, -100.0, 200.0) {
            return Err(err("speed_max_mps", self.speed_max_mps, "[-100, 200] m/s"));
        }
        if !within(self.speed_min_mps, -100.0, 100.0) || self.speed_min_mps >= self.speed_max_mps {
            return Err(err("speed_min_mps", self.speed_min_mps, "[-100, 100] m/s and < speed_max_mps"));
        }
        if !within(self.accel_min_mps2, -100.0, 0.0) {
            return Err(err("accel_min_mps2", self.accel_min_mps2, "[-100, 0] m/s^2"));
        }
        if !within(self.accel_max_mps2, 0.0, 100.0) {
            return Err(err("accel_max_mps2", self.accel_max_mps2, "[0, 100] m/s^2"));
        }
        let s = &self.solver;
        if !(1..=1000).contains(&s.max_iter) {
            return Err(err("solver.max_iter", s.max_iter, "[1, 1000]"));
        }
        for (key, v) in [
            ("solver.tol_gap_abs", s.tol_gap_abs),
            ("solver.tol_gap_rel", s.tol_gap_rel),
            ("solver.tol_feas", s.tol_feas),
        ] {
            if !within(v, 1e-12, 1e-2) {
                return Err(err(key, v, "[1e-12, 1e-2]"));
            }
        }
        Ok(())
    }

    fn settings(&self) -> DefaultSettings<f64> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(self.solver.max_iter)
            .tol_gap_abs(self.solver.tol_gap_abs)
            .tol_gap_rel(self.solver.tol_gap_rel)
            .tol_feas(self.solver.tol_feas)
            .iterative_refinement_enable(self.solver.iterative_refinement)
            // Data updates (update_b) are refused once presolve has reshaped the problem.
            .presolve_enable(false)
            .build()
            .expect("validated settings")
    }
}

/// Reference of one vehicle from step k on: position [m], speed [m/s], acceleration [m/s^2].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReferenceWindow {
    pub position_m: Vec<f64>,
    pub speed_mps: Vec<f64>,
    pub acceleration_mps2: Vec<f64>,
}

/// One MPC problem in plain numbers. Build it with [`MpcInput::from_msgs`] or directly.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MpcInput {
    pub step: u64,
    /// Control period [s].
    pub dt_s: f64,
    /// Measured [position m, speed m/s, acceleration m/s^2] per follower.
    pub state: Vec<[f64; 3]>,
    /// u_prev per follower [m/s].
    pub previous_input_mps: Vec<f64>,
    /// Reference position of the leader from step k on [m].
    pub leader_position_m: Vec<f64>,
    /// Reference per follower from step k on.
    pub reference: Vec<ReferenceWindow>,
}

impl MpcInput {
    /// Checks and converts a state and a reference message of the same step.
    pub fn from_msgs(
        params: &MpcParams,
        state: &PlatoonState,
        reference: &PlatoonReference,
    ) -> Result<Self, MpcError> {
        let step = state.step;
        let fail = |message: String| MpcError::Input { step, message };
        if reference.step != state.step {
            return Err(fail(format!("reference is for step {}, state for step {}", reference.step, state.step)));
        }
        if state.vehicles.is_empty() {
            return Err(fail("the state has no vehicles".into()));
        }
        if reference.followers.len() != state.vehicles.len() {
            return Err(fail(format!(
                "state has {} vehicles, reference {} followers",
                state.vehicles.len(),
                reference.followers.len()
            )));
        }
        if !(reference.dt_s.is_finite() && reference.dt_s > 0.0 && reference.dt_s <= 10.0) {
            return Err(fail(format!("reference dt_s = {} is not in (0, 10] s", reference.dt_s)));
        }
        let need = params.reference_len();
        let check_window = |name: String, values: &[f64]| -> Result<Vec<f64>, MpcError> {
            if values.len() < need {
                return Err(fail(format!("{name} has {} entries, the horizon needs {need}", values.len())));
            }
            if let Some(v) = values[..need].iter().find(|v| !v.is_finite()) {
                return Err(fail(format!("{name} contains {v}")));
            }
            Ok(values[..need].to_vec())
        };
        let leader_position_m = check_window("leader reference position".into(), &reference.leader.position_m)?;
        let mut out = MpcInput {
            step,
            dt_s: reference.dt_s,
            leader_position_m,
            ..Default::default()
        };
        for (i, (v, r)) in state.vehicles.iter().zip(&reference.followers).enumerate() {
            let id = i + 1;
            if v.id as usize != id || r.id as usize != id {
                return Err(fail(format!(
                    "vehicle {} has state id {} and reference id {} (ids must be 1..I in order)",
                    id, v.id, r.id
                )));
            }
            let prev = match params.previous_input {
                PreviousInput::AppliedCommand => v.applied_command_mps,
                PreviousInput::ActuatorSpeed => v.actuator_speed_mps,
            };
            let values = [v.position_m, v.speed_mps, v.acceleration_mps2, prev];
            if let Some(x) = values.iter().find(|x| !x.is_finite()) {
                return Err(fail(format!("state of vehicle {id} contains {x}")));
            }
            out.state.push([v.position_m, v.speed_mps, v.acceleration_mps2]);
            out.previous_input_mps.push(prev);
            out.reference.push(ReferenceWindow {
                position_m: check_window(format!("reference position of vehicle {id}"), &r.position_m)?,
                speed_mps: check_window(format!("reference speed of vehicle {id}"), &r.speed_mps)?,
                acceleration_mps2: check_window(format!("reference acceleration of vehicle {id}"), &r.acceleration_mps2)?,
            });
        }
        Ok(out)
    }
}

/// Result of one MPC step.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcSolution {
    pub step: u64,
    /// First speed command of the horizon per follower [m/s].
    pub speed_command_mps: Vec<f64>,
    /// One of `PlatoonCommand::STATUS_*`.
    pub status: u8,
    pub iterations: u32,
    /// Wall time of the solve [s].
    pub solve_time_s: f64,
    /// The command is the fallback of [`MpcCore::fallback`].
    pub fallback: bool,
}

impl MpcSolution {
    pub fn from_msg(c: &PlatoonCommand) -> Self {
        Self {
            step: c.step,
            speed_command_mps: c.speed_command_mps.clone(),
            status: c.solver_status,
            iterations: c.iterations,
            solve_time_s: c.solve_time_s,
            fallback: c.fallback,
        }
    }

    pub fn to_msg(&self, header: platoon_msgs::Header) -> PlatoonCommand {
        PlatoonCommand {
            header,
            step: self.step,
            speed_command_mps: self.speed_command_mps.clone(),
            solver_status: self.status,
            iterations: self.iterations,
            solve_time_s: self.solve_time_s,
            fallback: self.fallback,
        }
    }
}

/// Variable and row layout of the sparse QP for I vehicles.
#[derive(Debug, Clone, Copy)]
struct Layout {
    vehicles: usize,
    horizon: usize,
    /// Predicted states M per vehicle.
    states: usize,
}

impl Layout {
    fn block(&self) -> usize {
        3 * self.states + self.horizon
    }
    fn n_vars(&self) -> usize {
        self.vehicles * self.block()
    }
    /// Error of state component c (0 p, 1 v, 2 a) of vehicle i at predicted step n >= 1.
    fn e(&self, i: usize, n: usize, c: usize) -> usize {
        i * self.block() + (n - 1) * 3 + c
    }
    /// Input deviation w[n] of vehicle i, n = 0..N-1.
    fn w(&self, i: usize, n: usize) -> usize {
        i * self.block() + 3 * self.states + n
    }
    fn n_eq(&self) -> usize {
        self.vehicles * self.states * 3
    }
    /// Inequality rows: per step, 2 per vehicle for speed and acceleration and 2 per gap.
    fn n_ineq(&self) -> usize {
        self.states * self.vehicles * 6
    }
}

/// A solver set up for one problem shape (vehicles, dt), reused while the shape holds.
struct Prepared {
    layout: Layout,
    dt_s: f64,
    tau_s: Vec<f64>,
    solver: DefaultSolver<f64>,
    b: Vec<f64>,
}

/// The MPC: parameters plus the Clarabel solver it keeps between steps.
pub struct MpcCore {
    params: MpcParams,
    prepared: Option<Prepared>,
}

impl std::fmt::Debug for MpcCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MpcCore").field("params", &self.params).finish_non_exhaustive()
    }
}

/// Discrete model of equation (3) with alpha = 1, beta = 0 (the command is a speed).
fn model(dt: f64, tau: f64) -> ([[f64; 3]; 3], [f64; 3]) {
    (
        [[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, -dt / tau, 0.0]],
        [0.0, 0.0, dt / tau],
    )
}

impl MpcCore {
    pub fn new(params: MpcParams) -> Result<Self, MpcError> {
        params.validate()?;
        Ok(Self { params, prepared: None })
    }

    pub fn params(&self) -> &MpcParams {
        &self.params
    }

    /// Replaces the parameters; the solver is set up again at the next step.
    pub fn set_params(&mut self, params: MpcParams) -> Result<(), MpcError> {
        params.validate()?;
        self.params = params;
        self.prepared = None;
        Ok(())
    }

    fn tau_for(&self, vehicles: usize) -> Result<Vec<f64>, MpcError> {
        match self.params.tau_s.len() {
            1 => Ok(vec![self.params.tau_s[0]; vehicles]),
            n if n == vehicles => Ok(self.params.tau_s.clone()),
            n => Err(MpcError::Parameter {
                key: "tau_s",
                value: format!("{:?}", self.params.tau_s),
                allowed: format!("one value or one per follower ({vehicles}), got {n}"),
            }),
        }
    }

    fn prepare(&self, vehicles: usize, dt_s: f64) -> Result<Prepared, MpcError> {
        let p = &self.params;
        let layout = Layout { vehicles, horizon: p.horizon, states: p.predicted_states() };
        let tau_s = self.tau_for(vehicles)?;
        let n = layout.n_vars();
        let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
        let mut push_p = |r: usize, c: usize, v: f64| {
            if v != 0.0 {
                let (r, c) = if r <= c { (r, c) } else { (c, r) };
                pi.push(r);
                pj.push(c);
                pv.push(v);
            }
        };
        let w = &p.weights;
        let weight = [w.position, w.speed, w.acceleration];
        for i in 0..vehicles {
            // States 1..N-1 carry cost; x[N] (if present) has a zero block as in Omega.
            for step in 1..=layout.states.min(p.horizon - 1) {
                for (c, &q) in weight.iter().enumerate() {
                    let k = layout.e(i, step, c);
                    push_p(k, k, 2.0 * q);
                }
            }
            if p.control_change_cost == ControlChangeCost::SumOfSquares {
                let q4 = w.control_change;
                for step in 0..p.horizon {
                    let k = layout.w(i, step);
                    let diag = if step + 1 < p.horizon { 4.0 * q4 } else { 2.0 * q4 };
                    push_p(k, k, diag);
                    if step + 1 < p.horizon {
                        push_p(k, layout.w(i, step + 1), -2.0 * q4);
                    }
                }
            }
        }
        if p.control_change_cost == ControlChangeCost::SquareOfSum {
            let q4 = w.control_change;
            for i in 0..vehicles {
                for j in i..vehicles {
                    push_p(layout.w(i, p.horizon - 1), layout.w(j, p.horizon - 1), 2.0 * q4);
                }
            }
        }
        // Clarabel wants a square upper-triangular P; keep every diagonal entry present so
        // the KKT pattern is the same whatever the weights.
        for k in 0..n {
            pi.push(k);
            pj.push(k);
            pv.push(0.0);
        }
        let pmat = CscMatrix::new_from_triplets(n, n, pi, pj, pv);

        let m = layout.n_eq() + layout.n_ineq();
        let (mut ai, mut aj, mut av) = (Vec::new(), Vec::new(), Vec::new());
        let mut push_a = |r: usize, c: usize, v: f64| {
            if v != 0.0 {
                ai.push(r);
                aj.push(c);
                av.push(v);
            }
        };
        // Dynamics: e[n+1] - A e[n] - B w[n] = d[n].
        let mut row = 0;
        for (i, &tau) in tau_s.iter().enumerate() {
            let (a, bvec) = model(dt_s, tau);
            for step in 0..layout.states {
                for c in 0..3 {
                    push_a(row, layout.e(i, step + 1, c), 1.0);
                    if step >= 1 {
                        for (j, &acj) in a[c].iter().enumerate() {
                            push_a(row, layout.e(i, step, j), -acj);
                        }
                    }
                    push_a(row, layout.w(i, step), -bvec[c]);
                    row += 1;
                }
            }
        }
        // Inequalities A x <= b, in the order `ineq_bounds` fills b.
        for step in 1..=layout.states {
            for i in 0..vehicles {
                for c in [1, 2] {
                    push_a(row, layout.e(i, step, c), 1.0);
                    push_a(row + 1, layout.e(i, step, c), -1.0);
                    row += 2;
                }
                // Gap to the vehicle ahead: g = p_ahead - p_i.
                push_a(row, layout.e(i, step, 0), 1.0); // g >= d_min
                push_a(row + 1, layout.e(i, step, 0), -1.0); // g <= d_max
                if i > 0 {
                    push_a(row, layout.e(i - 1, step, 0), -1.0);
                    push_a(row + 1, layout.e(i - 1, step, 0), 1.0);
                }
                row += 2;
            }
        }
        debug_assert_eq!(row, m);
        let amat = CscMatrix::new_from_triplets(m, n, ai, aj, av);
        let cones = [
            SupportedConeT::ZeroConeT(layout.n_eq()),
            SupportedConeT::NonnegativeConeT(layout.n_ineq()),
        ];
        let q = vec![0.0; n];
        // A placeholder b: the real one is written by `update_b` before every solve.
        let b = vec![1.0; m];
        let solver = DefaultSolver::new(&pmat, &q, &amat, &b, &cones, p.settings())
            .map_err(|e| MpcError::Setup(e.to_string()))?;
        Ok(Prepared { layout, dt_s, tau_s, solver, b })
    }

    /// Fills the right-hand side for one input.
    fn fill_b(params: &MpcParams, prep: &mut Prepared, input: &MpcInput) {
        let layout = prep.layout;
        let b = &mut prep.b;
        let mut row = 0;
        for (i, &tau) in prep.tau_s.iter().enumerate() {
            let (a, bvec) = model(prep.dt_s, tau);
            let r = &input.reference[i];
            let rx = |n: usize| [r.position_m[n], r.speed_mps[n], r.acceleration_mps2[n]];
            let u_prev = input.previous_input_mps[i];
            for step in 0..layout.states {
                // d[n] = A r[n] + B u_prev - r[n+1]; for n = 0 the known e[0] adds A e[0],
                // so A x[0] is used directly.
                let base = if step == 0 { input.state[i] } else { rx(step) };
                let next = rx(step + 1);
                for c in 0..3 {
                    let ax: f64 = (0..3).map(|j| a[c][j] * base[j]).sum();
                    b[row] = ax + bvec[c] * u_prev - next[c];
                    row += 1;
                }
            }
        }
        let p = params;
        for step in 1..=layout.states {
            for i in 0..input.state.len() {
                let r = &input.reference[i];
                b[row] = p.speed_max_mps - r.speed_mps[step];
                b[row + 1] = r.speed_mps[step] - p.speed_min_mps;
                b[row + 2] = p.accel_max_mps2 - r.acceleration_mps2[step];
                b[row + 3] = r.acceleration_mps2[step] - p.accel_min_mps2;
                let ahead = if i == 0 {
                    input.leader_position_m[step]
                } else {
                    input.reference[i - 1].position_m[step]
                };
                // Reference gap c: g = c + e_ahead - e_i (e_ahead = 0 for the leader).
                let c = ahead - r.position_m[step];
                b[row + 4] = c - p.gap_min_m;
                b[row + 5] = p.gap_max_m - c;
                row += 6;
            }
        }
    }

    /// The documented fallback, used when the QP has no usable solution: each follower is
    /// commanded its reference speed of the next step, clamped to [v_min, v_max], or v_min
    /// when its measured gap to the vehicle ahead is already below d_min.
    pub fn fallback(&self, input: &MpcInput) -> Vec<f64> {
        let p = &self.params;
        (0..input.state.len())
            .map(|i| {
                let ahead = if i == 0 { input.leader_position_m[0] } else { input.state[i - 1][0] };
                if ahead - input.state[i][0] < p.gap_min_m {
                    p.speed_min_mps
                } else {
                    input.reference[i].speed_mps[1].clamp(p.speed_min_mps, p.speed_max_mps)
                }
            })
            .collect()
    }

    /// Solves one step. Errors only for an input whose shape does not fit the parameters;
    /// a failed solve returns the fallback with its status.
    pub fn solve(&mut self, input: &MpcInput) -> Result<MpcSolution, MpcError> {
        let vehicles = input.state.len();
        let need = self.params.reference_len();
        let shape_ok = vehicles > 0
            && input.previous_input_mps.len() == vehicles
            && input.reference.len() == vehicles
            && input.leader_position_m.len() >= need
            && input.reference.iter().all(|r| {
                r.position_m.len() >= need && r.speed_mps.len() >= need && r.acceleration_mps2.len() >= need
            });
        if !shape_ok {
            return Err(MpcError::Input {
                step: input.step,
                message: format!("input shape does not fit {vehicles} vehicles and {need} reference entries"),
            });
        }
        let reuse = matches!(&self.prepared, Some(p) if p.layout.vehicles == vehicles && p.dt_s == input.dt_s);
        if !reuse {
            self.prepared = Some(self.prepare(vehicles, input.dt_s)?);
        }
        let prep = self.prepared.as_mut().expect("prepared above");
        Self::fill_b(&self.params, prep, input);
        let start = Instant::now();
        prep.solver.update_b(&prep.b).map_err(|e| MpcError::Setup(e.to_string()))?;
        prep.solver.solve();
        let solve_time_s = start.elapsed().as_secs_f64();
        let sol = &prep.solver.solution;
        let status = match sol.status {
            SolverStatus::Solved => PlatoonCommand::STATUS_SOLVED,
            SolverStatus::AlmostSolved => PlatoonCommand::STATUS_ALMOST_SOLVED,
            SolverStatus::MaxIterations | SolverStatus::MaxTime => PlatoonCommand::STATUS_MAX_ITERATIONS,
            SolverStatus::PrimalInfeasible
            | SolverStatus::DualInfeasible
            | SolverStatus::AlmostPrimalInfeasible
            | SolverStatus::AlmostDualInfeasible => PlatoonCommand::STATUS_INFEASIBLE,
            _ => PlatoonCommand::STATUS_NUMERICAL_ERROR,
        };
        let layout = prep.layout;
        let command: Vec<f64> =
            (0..vehicles).map(|i| sol.x[layout.w(i, 0)] + input.previous_input_mps[i]).collect();
        let usable = status <= PlatoonCommand::STATUS_ALMOST_SOLVED && command.iter().all(|c| c.is_finite());
        let iterations = sol.iterations;
        Ok(MpcSolution {
            step: input.step,
            speed_command_mps: if usable { command } else { self.fallback(input) },
            status,
            iterations,
            solve_time_s,
            fallback: !usable,
        })
    }
}
