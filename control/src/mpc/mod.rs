//! Sparse QP formulation of the platoon MPC, solved with Clarabel.
//!
//! Decision variables, per follower i (blocks in platoon order):
//! `e[n] = x[n] - x_ref[k+n]` for the predicted states n = 1..=M (position, speed,
//! acceleration) and `w[n] = u[n] - u_prev` for the inputs n = 0..N-1.
//! The dynamics of equation (2) are equality constraints, (20)-(22) are inequalities.
//! In these error coordinates the linear cost is zero and only the right-hand side `b`
//! changes from step to step, so one Clarabel solver is set up once and reused with
//! `update_b`. The condensed form of equation (23) (inputs only) is kept as an option; it
//! updates q and b per step. Why sparse is the default: BENCHMARKS.md.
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
use param_schema::RangeError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// How the control change `du = u[n] - u[n-1]` is penalized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ControlChangeCost {
    /// `q4 * sum_n sum_i du^2`, equation (19).
    SumOfSquares,
    /// `q4 * (sum_n sum_i du)^2`, as the reference implementation codes it.
    SquareOfSum,
}

/// How the QP is posed to Clarabel (results agree to solver tolerance; speed differs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Formulation {
    /// States and inputs as variables, the dynamics as equality constraints (default).
    Sparse,
    /// Inputs only, states eliminated as in equation (23); the Hessian is block-diagonal
    /// across vehicles and built per vehicle.
    Condensed,
}

/// What `u_prev` (`U_{k-1}` of equation 12) is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PreviousInput {
    /// The physics command of the previous step, any learned residual excluded (the paper's
    /// `U_{k-1}`: the MPC's own previous input).
    PhysicsCommand,
    /// The speed the actuator actually produced (the reference implementation).
    ActuatorSpeed,
}

/// Cost weights q1..q4 of equation (19).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Weights {
    /// q1, on position error.
    #[schemars(range(min = 0.0, max = 1e6), extend("x-unit" = "1/m^2"))]
    pub position: f64,
    /// q2, on speed error.
    #[schemars(range(min = 0.0, max = 1e6), extend("x-unit" = "1/(m/s)^2"))]
    pub speed: f64,
    /// q3, on acceleration error.
    #[schemars(range(min = 0.0, max = 1e6), extend("x-unit" = "1/(m/s^2)^2"))]
    pub acceleration: f64,
    /// q4, on control change.
    #[schemars(range(min = 0.0, max = 1e6), extend("x-unit" = "1/(m/s)^2"))]
    pub control_change: f64,
}

impl Default for Weights {
    fn default() -> Self {
        Self { position: 0.1, speed: 1.0, acceleration: 0.1, control_change: 0.1 }
    }
}

/// Clarabel settings exposed as parameters; the rest keep Clarabel's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SolverParams {
    /// Maximum interior-point iterations.
    #[schemars(range(min = 1, max = 1000))]
    pub max_iter: u32,
    /// Absolute duality-gap tolerance.
    #[schemars(range(min = 1e-12, max = 1e-2))]
    pub tol_gap_abs: f64,
    /// Relative duality-gap tolerance.
    #[schemars(range(min = 1e-12, max = 1e-2))]
    pub tol_gap_rel: f64,
    /// Feasibility tolerance.
    #[schemars(range(min = 1e-12, max = 1e-2))]
    pub tol_feas: f64,
    /// Iterative refinement of the KKT solves. Off is 30-40% faster here with first
    /// inputs unchanged to 1e-9 m/s (BENCHMARKS.md).
    pub iterative_refinement: bool,
    /// Fraction of the step to the cone boundary taken per iteration. Clarabel's default
    /// is 0.99; 0.999 saves 15-18% of the iterations on these QPs with the same commands to
    /// 1e-8 m/s (BENCHMARKS.md).
    #[schemars(range(min = 0.9, max = 0.9999))]
    pub max_step_fraction: f64,
}

impl Default for SolverParams {
    fn default() -> Self {
        Self {
            max_iter: 100,
            tol_gap_abs: 1e-8,
            tol_gap_rel: 1e-8,
            tol_feas: 1e-8,
            iterative_refinement: false,
            max_step_fraction: 0.999,
        }
    }
}

/// Parameters of the MPC. Defaults follow the paper's equations; `params/reference_code.yaml`
/// selects the reference implementation's variants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MpcParams {
    /// Prediction horizon N.
    #[schemars(range(min = 2, max = 200), extend("x-unit" = "steps"))]
    pub horizon: usize,
    /// Time constant tau of the model per follower; one value applies to all.
    #[schemars(length(min = 1), extend("items" = {"type": "number", "exclusiveMinimum": 0.0, "maximum": 100.0, "x-unit": "s"}))]
    pub tau_s: Vec<f64>,
    pub weights: Weights,
    /// How the control change is penalized: `sum_of_squares` (equation 19) or
    /// `square_of_sum` (the reference code).
    pub control_change_cost: ControlChangeCost,
    /// What U_{k-1} is: `physics_command` (the paper) or `actuator_speed` (the reference
    /// code).
    pub previous_input: PreviousInput,
    /// Also constrain the state x[N] that only the last input moves (the paper's (24) does;
    /// the reference code predicts only x[1..N-1]).
    pub constrain_terminal_state: bool,
    /// d_min of (20); less than gap_max_m.
    #[schemars(range(min = 0.0, max = 1000.0), extend("x-unit" = "m"))]
    pub gap_min_m: f64,
    /// d_max of (20).
    #[schemars(range(max = 10000.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m"))]
    pub gap_max_m: f64,
    /// v_min of (21); less than speed_max_mps.
    #[schemars(range(min = -100.0, max = 100.0), extend("x-unit" = "m/s"))]
    pub speed_min_mps: f64,
    /// v_max of (21).
    #[schemars(range(min = -100.0, max = 200.0), extend("x-unit" = "m/s"))]
    pub speed_max_mps: f64,
    /// a_min of (22).
    #[schemars(range(min = -100.0, max = 0.0), extend("x-unit" = "m/s^2"))]
    pub accel_min_mps2: f64,
    /// a_max of (22).
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "m/s^2"))]
    pub accel_max_mps2: f64,
    /// QP formulation: `sparse` or `condensed` (BENCHMARKS.md: why sparse is the default).
    pub formulation: Formulation,
    pub solver: SolverParams,
}

impl Default for MpcParams {
    fn default() -> Self {
        Self {
            horizon: 5,
            tau_s: vec![0.15],
            weights: Weights::default(),
            control_change_cost: ControlChangeCost::SumOfSquares,
            previous_input: PreviousInput::PhysicsCommand,
            constrain_terminal_state: true,
            gap_min_m: 5.0,
            gap_max_m: 80.0,
            speed_min_mps: 5.0,
            speed_max_mps: 50.0,
            accel_min_mps2: -5.0,
            accel_max_mps2: 5.0,
            formulation: Formulation::Sparse,
            solver: SolverParams::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MpcError {
    #[error(transparent)]
    Parameter(#[from] RangeError),
    #[error("invalid input at step {step}: {message}")]
    Input { step: u64, message: String },
    #[error("the solver refused the problem: {0}")]
    Setup(String),
}

impl MpcError {
    /// The parameter the error is about, if it is about one.
    pub fn key(&self) -> Option<&str> {
        match self {
            MpcError::Parameter(e) => Some(&e.key),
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

    /// Every value within its schema's range, and the lower bounds below the upper ones.
    pub fn validate(&self) -> Result<(), MpcError> {
        param_schema::check(self)?;
        let below = |key: &str, value: f64, upper: &str| RangeError { key: key.into(), value: format!("{value:?}"), allowed: format!("less than {upper}") };
        if self.gap_min_m >= self.gap_max_m {
            return Err(below("gap_min_m", self.gap_min_m, "gap_max_m").into());
        }
        if self.speed_min_mps >= self.speed_max_mps {
            return Err(below("speed_min_mps", self.speed_min_mps, "speed_max_mps").into());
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
            .max_step_fraction(self.solver.max_step_fraction)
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

/// Largest magnitudes taken as measurements or references: beyond them a value is refused
/// as implausible (a corrupt message) rather than handed to the solver. Positions [m].
pub const MAX_ABS_POSITION_M: f64 = 1e7;
/// Speeds [m/s] and accelerations [m/s^2].
pub const MAX_ABS_RATE: f64 = 1e3;

/// `Err` with the first value of `values` that is not finite or beyond `limit`.
fn plausible(values: &[f64], limit: f64) -> Result<(), String> {
    match values.iter().find(|v| !(v.abs() <= limit)) {
        Some(v) if v.is_finite() => Err(format!("{v:e} (beyond ±{limit:e})")),
        Some(v) => Err(v.to_string()),
        None => Ok(()),
    }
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
        let check_window = |name: String, values: &[f64], limit: f64| -> Result<Vec<f64>, MpcError> {
            if values.len() < need {
                return Err(fail(format!("{name} has {} entries, the horizon needs {need}", values.len())));
            }
            plausible(&values[..need], limit).map_err(|v| fail(format!("{name} contains {v}")))?;
            Ok(values[..need].to_vec())
        };
        let leader_position_m = check_window("leader reference position".into(), &reference.leader.position_m, MAX_ABS_POSITION_M)?;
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
                PreviousInput::PhysicsCommand => v.applied_command_mps - v.residual_mps,
                PreviousInput::ActuatorSpeed => v.actuator_speed_mps,
            };
            plausible(&[v.position_m], MAX_ABS_POSITION_M)
                .and_then(|()| plausible(&[v.speed_mps, v.acceleration_mps2, prev], MAX_ABS_RATE))
                .map_err(|x| fail(format!("state of vehicle {id} contains {x}")))?;
            out.state.push([v.position_m, v.speed_mps, v.acceleration_mps2]);
            out.previous_input_mps.push(prev);
            out.reference.push(ReferenceWindow {
                position_m: check_window(format!("reference position of vehicle {id}"), &r.position_m, MAX_ABS_POSITION_M)?,
                speed_mps: check_window(format!("reference speed of vehicle {id}"), &r.speed_mps, MAX_ABS_RATE)?,
                acceleration_mps2: check_window(format!("reference acceleration of vehicle {id}"), &r.acceleration_mps2, MAX_ABS_RATE)?,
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

/// Problem shape: I vehicles, M predicted states, N inputs.
#[derive(Debug, Clone, Copy)]
struct Shape {
    formulation: Formulation,
    vehicles: usize,
    horizon: usize,
    states: usize,
}

impl Shape {
    /// State variables per vehicle: the sparse form's position and speed errors of
    /// x[2..=M] (x[1]'s are constants).
    fn state_vars(&self) -> usize {
        match self.formulation {
            Formulation::Sparse => 2 * self.states.saturating_sub(1),
            Formulation::Condensed => 0,
        }
    }
    /// Variables of one vehicle, kept together: its inputs, then its states.
    fn block(&self) -> usize {
        self.horizon + self.state_vars()
    }
    fn n_vars(&self) -> usize {
        self.vehicles * self.block()
    }
    /// Input deviation w[n] of vehicle i.
    fn w(&self, i: usize, n: usize) -> usize {
        i * self.block() + n
    }
}

/// A state-error component: vehicle, predicted step n (0 = measured), component (p, v, a).
#[derive(Debug, Clone, Copy)]
struct StateRef {
    vehicle: usize,
    step: usize,
    component: usize,
}

/// An affine expression `sum coef * x[var] + c` in the QP variables. The terms depend only
/// on the problem shape; the constant carries the step's data.
#[derive(Debug, Clone, Default)]
struct Expr {
    terms: Vec<(usize, f64)>,
    c: f64,
}

impl Expr {
    fn constant(c: f64) -> Self {
        Self { terms: Vec::new(), c }
    }
    fn var(index: usize) -> Self {
        Self { terms: vec![(index, 1.0)], c: 0.0 }
    }
    /// `sum scale_k * parts_k + c`, with equal variables merged so condensed expressions stay
    /// at one term per input.
    fn combine(parts: &[(f64, &Expr)], c: f64) -> Self {
        let mut terms: Vec<(usize, f64)> = Vec::new();
        let mut out_c = c;
        for &(s, e) in parts {
            if s == 0.0 {
                continue;
            }
            out_c += s * e.c;
            terms.extend(e.terms.iter().map(|&(v, k)| (v, s * k)));
        }
        terms.sort_by_key(|t| t.0);
        terms.dedup_by(|b, a| {
            if a.0 == b.0 {
                a.1 += b.1;
                true
            } else {
                false
            }
        });
        terms.retain(|t| t.1 != 0.0);
        Self { terms, c: out_c }
    }
}

/// The data one step brings: measured state, u_prev and reference of one vehicle.
struct VehicleData<'a> {
    x0: [f64; 3],
    u_prev: f64,
    reference: Option<&'a ReferenceWindow>,
}

impl VehicleData<'_> {
    fn r(&self, n: usize) -> [f64; 3] {
        self.reference.map_or([0.0; 3], |r| [r.position_m[n], r.speed_mps[n], r.acceleration_mps2[n]])
    }
}

/// State errors of all vehicles and steps as expressions, plus the state variables the
/// sparse form introduces with their defining dynamics (`x[var] = definition`).
struct Expressions {
    /// `e[i][n][c]` for n = 0..=M.
    e: Vec<Vec<[Expr; 3]>>,
    definitions: Vec<(usize, Expr)>,
}

impl Expressions {
    fn at(&self, s: StateRef) -> &Expr {
        &self.e[s.vehicle][s.step][s.component]
    }
}

/// Rolls equation (2) forward in error coordinates,
/// `e[n+1] = A e[n] + B w[n] + (A r[n] + B u_prev - r[n+1])`, with `e[0]` measured.
/// Sparse form: position and speed errors that depend on inputs become variables defined by
/// that equation; the acceleration, `a[n+1] = (dt/tau)(u[n] - v[n])`, is no state of its
/// own and stays an expression, and x[1]'s position and speed are constants. Condensed
/// form: everything stays an expression in the inputs.
fn expressions(shape: &Shape, models: &[Model], data: &[VehicleData]) -> Expressions {
    let mut definitions = Vec::new();
    let e = (0..shape.vehicles)
        .map(|i| {
            let mut next_var = shape.w(i, 0) + shape.horizon;
            let (m, d) = (&models[i], &data[i]);
            let r0 = d.r(0);
            let mut e: Vec<[Expr; 3]> = vec![[0, 1, 2].map(|c| Expr::constant(d.x0[c] - r0[c]))];
            for n in 0..shape.states {
                let (r, r_next) = (d.r(n), d.r(n + 1));
                let ar = mat_vec(&m.a, &r);
                let w = Expr::var(shape.w(i, n));
                let prev = &e[n];
                let next: [Expr; 3] = [0, 1, 2].map(|c| {
                    Expr::combine(
                        &[(m.a[c][0], &prev[0]), (m.a[c][1], &prev[1]), (m.a[c][2], &prev[2]), (m.b[c], &w)],
                        ar[c] + m.b[c] * d.u_prev - r_next[c],
                    )
                });
                let next = match shape.formulation {
                    Formulation::Condensed => next,
                    Formulation::Sparse => {
                        let [p, v, a] = next;
                        let mut keep = |x: Expr| {
                            if x.terms.is_empty() {
                                x
                            } else {
                                let z = next_var;
                                next_var += 1;
                                definitions.push((z, x));
                                Expr::var(z)
                            }
                        };
                        let p = keep(p);
                        let v = keep(v);
                        [p, v, a]
                    }
                };
                e.push(next);
            }
            e
        })
        .collect();
    Expressions { e, definitions }
}

/// Discrete model of equation (3) with alpha = 1, beta = 0 (the command is a speed).
#[derive(Debug, Clone, Copy)]
struct Model {
    a: [[f64; 3]; 3],
    b: [f64; 3],
}

impl Model {
    fn new(dt: f64, tau: f64) -> Self {
        Self { a: [[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, -dt / tau, 0.0]], b: [0.0, 0.0, dt / tau] }
    }
}

fn mat_vec(m: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
}

/// The inequality rows `sum coef * e <= bound` in state-error terms, in the order
/// [`MpcCore::fill_bounds`] writes their bounds.
fn ineq_rows(shape: &Shape) -> Vec<Vec<(StateRef, f64)>> {
    let mut rows = Vec::with_capacity(shape.states * shape.vehicles * 6);
    for step in 1..=shape.states {
        for i in 0..shape.vehicles {
            let at = |vehicle, component| StateRef { vehicle, step, component };
            for c in [1, 2] {
                rows.push(vec![(at(i, c), 1.0)]);
                rows.push(vec![(at(i, c), -1.0)]);
            }
            // Gap g = c + e_ahead - e_i to the vehicle ahead (e_ahead = 0 for the leader).
            let (mut lower, mut upper) = (vec![(at(i, 0), 1.0)], vec![(at(i, 0), -1.0)]);
            if i > 0 {
                lower.push((at(i - 1, 0), -1.0));
                upper.push((at(i - 1, 0), 1.0));
            }
            rows.push(lower); // g >= d_min
            rows.push(upper); // g <= d_max
        }
    }
    rows
}

/// A solver set up for one problem shape (vehicles, dt), reused while the shape holds.
struct Prepared {
    shape: Shape,
    dt_s: f64,
    models: Vec<Model>,
    /// Inequality rows; those in `constant_rows` involve no variable and are checked
    /// directly instead of being passed to the solver.
    rows: Vec<Vec<(StateRef, f64)>>,
    constant_rows: Vec<bool>,
    n_eq: usize,
    solver: DefaultSolver<f64>,
    bounds: Vec<f64>,
    q: Vec<f64>,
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

/// Triplets of a sparse matrix; `upper` keeps only the upper triangle (for P).
#[derive(Default)]
struct Triplets {
    rows: Vec<usize>,
    cols: Vec<usize>,
    vals: Vec<f64>,
    upper: bool,
}

impl Triplets {
    fn push(&mut self, r: usize, c: usize, v: f64) {
        if v != 0.0 {
            let (r, c) = if self.upper && r > c { (c, r) } else { (r, c) };
            self.rows.push(r);
            self.cols.push(c);
            self.vals.push(v);
        }
    }
    fn build(self, m: usize, n: usize) -> CscMatrix<f64> {
        CscMatrix::new_from_triplets(m, n, self.rows, self.cols, self.vals)
    }
}

impl MpcCore {
    pub fn new(params: MpcParams) -> Result<Self, MpcError> {
        params.validate()?;
        Ok(Self { params, prepared: None })
    }

    pub fn params(&self) -> &MpcParams {
        &self.params
    }

    fn tau_for(&self, vehicles: usize) -> Result<Vec<f64>, MpcError> {
        match self.params.tau_s.len() {
            1 => Ok(vec![self.params.tau_s[0]; vehicles]),
            n if n == vehicles => Ok(self.params.tau_s.clone()),
            n => Err(RangeError {
                key: "tau_s".into(),
                value: format!("{:?}", self.params.tau_s),
                allowed: format!("one value or one per follower ({vehicles}), got {n}"),
            }
            .into()),
        }
    }

    /// Steps whose state errors carry cost: 1..N-1 (x[N], if present, has Omega's zero block).
    fn cost_steps(&self, shape: &Shape) -> std::ops::RangeInclusive<usize> {
        1..=shape.states.min(self.params.horizon - 1)
    }

    fn prepare(&self, vehicles: usize, dt_s: f64) -> Result<Prepared, MpcError> {
        let p = &self.params;
        let shape = Shape { formulation: p.formulation, vehicles, horizon: p.horizon, states: p.predicted_states() };
        let models: Vec<Model> = self.tau_for(vehicles)?.iter().map(|&tau| Model::new(dt_s, tau)).collect();
        // Structure only: the constants of these expressions are filled per step.
        let blank: Vec<VehicleData> =
            (0..vehicles).map(|_| VehicleData { x0: [0.0; 3], u_prev: 0.0, reference: None }).collect();
        let ex = expressions(&shape, &models, &blank);
        let n = shape.n_vars();
        debug_assert_eq!(ex.definitions.len(), vehicles * shape.state_vars());

        let mut pm = Triplets { upper: true, ..Default::default() };
        let w = &p.weights;
        let weight = [w.position, w.speed, w.acceleration];
        for i in 0..vehicles {
            for step in self.cost_steps(&shape) {
                for (component, &qc) in weight.iter().enumerate() {
                    let e = ex.at(StateRef { vehicle: i, step, component });
                    for &(a, ka) in &e.terms {
                        for &(b, kb) in &e.terms {
                            // Hessian of qc (sum k x)^2 is 2 qc k k'; P keeps its upper triangle.
                            if a <= b {
                                pm.push(a, b, 2.0 * qc * ka * kb);
                            }
                        }
                    }
                }
            }
        }
        let q4 = w.control_change;
        match p.control_change_cost {
            ControlChangeCost::SumOfSquares => {
                for i in 0..vehicles {
                    for step in 0..p.horizon {
                        let k = shape.w(i, step);
                        let last = step + 1 == p.horizon;
                        pm.push(k, k, if last { 2.0 * q4 } else { 4.0 * q4 });
                        if !last {
                            pm.push(k, shape.w(i, step + 1), -2.0 * q4);
                        }
                    }
                }
            }
            ControlChangeCost::SquareOfSum => {
                for i in 0..vehicles {
                    for j in i..vehicles {
                        pm.push(shape.w(i, p.horizon - 1), shape.w(j, p.horizon - 1), 2.0 * q4);
                    }
                }
            }
        }
        // Keep every diagonal entry present so the KKT pattern does not depend on weights.
        for k in 0..n {
            pm.rows.push(k);
            pm.cols.push(k);
            pm.vals.push(0.0);
        }
        let pmat = pm.build(n, n);

        let rows = ineq_rows(&shape);
        let constant_rows: Vec<bool> =
            rows.iter().map(|terms| terms.iter().all(|&(s, _)| ex.at(s).terms.is_empty())).collect();
        let n_eq = ex.definitions.len();
        let n_ineq = constant_rows.iter().filter(|c| !**c).count();
        let mut am = Triplets::default();
        for (row, (z, def)) in ex.definitions.iter().enumerate() {
            am.push(row, *z, 1.0);
            for &(v, k) in &def.terms {
                am.push(row, v, -k);
            }
        }
        let solver_rows = rows.iter().zip(&constant_rows).filter(|(_, c)| !**c).map(|(t, _)| t);
        for (row, terms) in (n_eq..).zip(solver_rows) {
            for &(s, coef) in terms {
                for &(v, k) in &ex.at(s).terms {
                    am.push(row, v, coef * k);
                }
            }
        }
        let m = n_eq + n_ineq;
        let amat = am.build(m, n);
        let cones = [SupportedConeT::ZeroConeT(n_eq), SupportedConeT::NonnegativeConeT(n_ineq)];
        let q = vec![0.0; n];
        // Placeholders: the real q and b are written before every solve.
        let b = vec![1.0; m];
        let solver = DefaultSolver::new(&pmat, &q, &amat, &b, &cones, p.settings())
            .map_err(|e| MpcError::Setup(e.to_string()))?;
        let bounds = vec![0.0; rows.len()];
        Ok(Prepared { shape, dt_s, models, rows, constant_rows, n_eq, solver, bounds, q, b })
    }

    /// Bounds of the inequality rows in state-error terms, in [`ineq_rows`] order.
    fn fill_bounds(params: &MpcParams, shape: &Shape, input: &MpcInput, out: &mut [f64]) {
        let p = params;
        let mut row = 0;
        for step in 1..=shape.states {
            for i in 0..shape.vehicles {
                let r = &input.reference[i];
                let ahead = if i == 0 { input.leader_position_m[step] } else { input.reference[i - 1].position_m[step] };
                let gap = ahead - r.position_m[step];
                out[row..row + 6].copy_from_slice(&[
                    p.speed_max_mps - r.speed_mps[step],
                    r.speed_mps[step] - p.speed_min_mps,
                    p.accel_max_mps2 - r.acceleration_mps2[step],
                    r.acceleration_mps2[step] - p.accel_min_mps2,
                    gap - p.gap_min_m,
                    p.gap_max_m - gap,
                ]);
                row += 6;
            }
        }
    }

    /// Writes q and b for one input. Returns false when a row without variables (a bound on
    /// x[1]'s position or speed, which no input can move) is violated: then no command
    /// can satisfy the constraints.
    fn fill(&self, prep: &mut Prepared, input: &MpcInput) -> bool {
        let shape = prep.shape;
        let data: Vec<VehicleData> = (0..shape.vehicles)
            .map(|i| VehicleData { x0: input.state[i], u_prev: input.previous_input_mps[i], reference: Some(&input.reference[i]) })
            .collect();
        let ex = expressions(&shape, &prep.models, &data);
        for (row, (_, def)) in ex.definitions.iter().enumerate() {
            prep.b[row] = def.c;
        }
        Self::fill_bounds(&self.params, &shape, input, &mut prep.bounds);
        let mut feasible = true;
        let mut row = prep.n_eq;
        for ((terms, &bound), &constant) in prep.rows.iter().zip(&prep.bounds).zip(&prep.constant_rows) {
            let slack = bound - terms.iter().map(|&(s, coef)| coef * ex.at(s).c).sum::<f64>();
            if constant {
                feasible &= slack >= -1e-9;
            } else {
                prep.b[row] = slack;
                row += 1;
            }
        }
        // q = 2 q_c * c * d(e)/dx for every cost term.
        prep.q.iter_mut().for_each(|x| *x = 0.0);
        let w = &self.params.weights;
        let weight = [w.position, w.speed, w.acceleration];
        for i in 0..shape.vehicles {
            for step in self.cost_steps(&shape) {
                for (component, &qc) in weight.iter().enumerate() {
                    let e = ex.at(StateRef { vehicle: i, step, component });
                    for &(v, k) in &e.terms {
                        prep.q[v] += 2.0 * qc * e.c * k;
                    }
                }
            }
        }
        feasible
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
        let reuse = matches!(&self.prepared, Some(p) if p.shape.vehicles == vehicles && p.dt_s == input.dt_s);
        if !reuse {
            self.prepared = Some(self.prepare(vehicles, input.dt_s)?);
        }
        let mut prep = self.prepared.take().expect("prepared above");
        let start = Instant::now();
        let feasible = self.fill(&mut prep, input);
        let result = if feasible {
            prep.solver.update_q(&prep.q).map_err(|e| MpcError::Setup(e.to_string()))?;
            prep.solver.update_b(&prep.b).map_err(|e| MpcError::Setup(e.to_string()))?;
            prep.solver.solve();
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
            let command: Vec<f64> =
                (0..vehicles).map(|i| sol.x[prep.shape.w(i, 0)] + input.previous_input_mps[i]).collect();
            (status, command, sol.iterations)
        } else {
            (PlatoonCommand::STATUS_INFEASIBLE, Vec::new(), 0)
        };
        let solve_time_s = start.elapsed().as_secs_f64();
        self.prepared = Some(prep);
        let (status, command, iterations) = result;
        let usable = status <= PlatoonCommand::STATUS_ALMOST_SOLVED && command.iter().all(|c| c.is_finite());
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
