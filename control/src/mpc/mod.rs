//! The centralized platoon MPC of the PERL paper (equations 12-28, constraints 20-22) as a
//! pure library: [`MpcCore::solve`] takes the platoon state and reference and returns the
//! first speed command of the horizon. The QP itself is formulated in [`qp`], apart from
//! the solver; a [`QpBackend`] solves it ([`clarabel`], the reference backend). Why the
//! sparse formulation is the default: BENCHMARKS.md.

pub mod clarabel;
pub mod qp;

use std::time::Instant;

use param_schema::RangeError;
use platoon_msgs::{PlatoonCommand, PlatoonReference, PlatoonState};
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
        Self { max_iter: 100, tol_gap_abs: 1e-8, tol_gap_rel: 1e-8, tol_feas: 1e-8, iterative_refinement: false, max_step_fraction: 0.999 }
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
    pub(crate) fn predicted_states(&self) -> usize {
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
    match values.iter().find(|v| v.is_nan() || v.abs() > limit) {
        Some(v) if v.is_finite() => Err(format!("{v:e} (beyond ±{limit:e})")),
        Some(v) => Err(v.to_string()),
        None => Ok(()),
    }
}

impl MpcInput {
    /// Checks and converts a state and a reference message of the same step.
    pub fn from_msgs(params: &MpcParams, state: &PlatoonState, reference: &PlatoonReference) -> Result<Self, MpcError> {
        let step = state.step;
        let fail = |message: String| MpcError::Input { step, message };
        if reference.step != state.step {
            return Err(fail(format!("reference is for step {}, state for step {}", reference.step, state.step)));
        }
        if state.vehicles.is_empty() {
            return Err(fail("the state has no vehicles".into()));
        }
        if reference.followers.len() != state.vehicles.len() {
            return Err(fail(format!("state has {} vehicles, reference {} followers", state.vehicles.len(), reference.followers.len())));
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
        let mut out = MpcInput { step, dt_s: reference.dt_s, leader_position_m, ..Default::default() };
        for (i, (v, r)) in state.vehicles.iter().zip(&reference.followers).enumerate() {
            let id = i + 1;
            if v.id as usize != id || r.id as usize != id {
                return Err(fail(format!("vehicle {} has state id {} and reference id {} (ids must be 1..I in order)", id, v.id, r.id)));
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
    pub status: SolveStatus,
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
            status: SolveStatus::from_code(c.solver_status),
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
            solver_status: self.status.code(),
            iterations: self.iterations,
            solve_time_s: self.solve_time_s,
            fallback: self.fallback,
        }
    }
}

/// How a solve ended; `PlatoonCommand::STATUS_*` on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SolveStatus {
    Solved,
    /// Solved to reduced accuracy.
    AlmostSolved,
    /// The iteration or time limit ended the solve.
    MaxIterations,
    /// No command satisfies the constraints.
    Infeasible,
    NumericalError,
    /// The input did not fit the problem (a command never carries it from this core).
    InvalidInput,
    /// A code this version does not know, as a message carried it.
    Unknown(u8),
}

impl SolveStatus {
    /// Whether the command may be taken from the solution.
    pub fn usable(self) -> bool {
        matches!(self, SolveStatus::Solved | SolveStatus::AlmostSolved)
    }

    /// The `PlatoonCommand::STATUS_*` code.
    pub fn code(self) -> u8 {
        match self {
            SolveStatus::Solved => PlatoonCommand::STATUS_SOLVED,
            SolveStatus::AlmostSolved => PlatoonCommand::STATUS_ALMOST_SOLVED,
            SolveStatus::MaxIterations => PlatoonCommand::STATUS_MAX_ITERATIONS,
            SolveStatus::Infeasible => PlatoonCommand::STATUS_INFEASIBLE,
            SolveStatus::NumericalError => PlatoonCommand::STATUS_NUMERICAL_ERROR,
            SolveStatus::InvalidInput => PlatoonCommand::STATUS_INVALID_INPUT,
            SolveStatus::Unknown(code) => code,
        }
    }

    pub fn from_code(code: u8) -> Self {
        [
            SolveStatus::Solved,
            SolveStatus::AlmostSolved,
            SolveStatus::MaxIterations,
            SolveStatus::Infeasible,
            SolveStatus::NumericalError,
            SolveStatus::InvalidInput,
        ]
        .into_iter()
        .find(|s| s.code() == code)
        .unwrap_or(SolveStatus::Unknown(code))
    }

    /// As reports name it: `solved`, `max_iterations`, ..., `unknown_7`.
    pub fn name(self) -> String {
        match self {
            SolveStatus::Solved => "solved".into(),
            SolveStatus::AlmostSolved => "almost_solved".into(),
            SolveStatus::MaxIterations => "max_iterations".into(),
            SolveStatus::Infeasible => "infeasible".into(),
            SolveStatus::NumericalError => "numerical_error".into(),
            SolveStatus::InvalidInput => "invalid_input".into(),
            SolveStatus::Unknown(code) => format!("unknown_{code}"),
        }
    }
}

/// What a backend returns for one solve.
#[derive(Debug)]
pub struct BackendSolution<'a> {
    pub status: SolveStatus,
    /// The primal solution (meaningful when the status is usable).
    pub x: &'a [f64],
    pub iterations: u32,
}

/// A QP solver set up for one [`qp::PlatoonQp`] structure; each solve brings the QP with
/// new data (`q`, `b`).
pub trait QpBackend: Send {
    fn solve(&mut self, qp: &qp::PlatoonQp) -> Result<BackendSolution<'_>, MpcError>;
}

/// The QP of one problem shape with its backend, reused while the shape holds.
struct Prepared {
    qp: qp::PlatoonQp,
    backend: Box<dyn QpBackend>,
}

/// The MPC: parameters plus the QP and solver it keeps between steps.
pub struct MpcCore {
    params: MpcParams,
    prepared: Option<Prepared>,
}

impl std::fmt::Debug for MpcCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MpcCore").field("params", &self.params).finish_non_exhaustive()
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

    fn prepare(&self, vehicles: usize, dt_s: f64) -> Result<Prepared, MpcError> {
        let qp = qp::PlatoonQp::new(&self.params, &self.tau_for(vehicles)?, dt_s);
        let backend = Box::new(clarabel::ClarabelBackend::new(&qp, &self.params.solver)?);
        Ok(Prepared { qp, backend })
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
            && input.reference.iter().all(|r| r.position_m.len() >= need && r.speed_mps.len() >= need && r.acceleration_mps2.len() >= need);
        if !shape_ok {
            return Err(MpcError::Input { step: input.step, message: format!("input shape does not fit {vehicles} vehicles and {need} reference entries") });
        }
        let reuse = matches!(&self.prepared, Some(p) if p.qp.vehicles() == vehicles && p.qp.dt_s == input.dt_s);
        if !reuse {
            self.prepared = Some(self.prepare(vehicles, input.dt_s)?);
        }
        let prep = self.prepared.as_mut().expect("prepared above");
        let start = Instant::now();
        let (status, command, iterations) = if prep.qp.fill(&self.params, input) {
            let sol = prep.backend.solve(&prep.qp)?;
            (sol.status, prep.qp.first_commands(sol.x, &input.previous_input_mps), sol.iterations)
        } else {
            (SolveStatus::Infeasible, Vec::new(), 0)
        };
        let solve_time_s = start.elapsed().as_secs_f64();
        let usable = status.usable() && command.iter().all(|c| c.is_finite());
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

#[cfg(test)]
mod tests {
    use super::*;
    use platoon_msgs::RosMessage;

    #[test]
    fn every_status_has_its_message_code_and_back() {
        let constants = platoon_msgs::constants(PlatoonCommand::TYPE_NAME);
        assert_eq!(constants.len(), 6);
        for (name, code) in constants {
            let status = SolveStatus::from_code(code);
            assert_eq!(status.code(), code);
            assert_eq!(format!("STATUS_{}", status.name().to_uppercase()), name);
        }
        assert_eq!(SolveStatus::from_code(9), SolveStatus::Unknown(9));
        assert!(SolveStatus::Solved.usable() && SolveStatus::AlmostSolved.usable());
        assert!(!SolveStatus::MaxIterations.usable() && !SolveStatus::Infeasible.usable() && !SolveStatus::Unknown(9).usable());
    }
}
