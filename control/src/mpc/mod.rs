//! The centralized platoon MPC of the PERL paper (equations 12-28, constraints 20-22) as a
//! pure library: [`MpcCore::solve`] takes the platoon state and reference and returns the
//! first speed command of the horizon. The QP itself is formulated in [`qp`], apart from
//! the solver; a [`QpBackend`] solves it ([`clarabel`], the reference backend). Why the
//! sparse formulation is the default: BENCHMARKS.md.

pub mod active_set;
pub mod clarabel;
pub mod qp;

use std::time::Instant;

use qp::Problem;

use crate::laws::{AccParams, Beacon, CaccParams, ConsensusParams, Law, LawCore, LawParams, Limits, PathCaccParams, Sensed};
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

/// How the QP is posed to Clarabel (results agree to solver tolerance; speed differs). The
/// active-set backend always solves the condensed form.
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

/// Which QP solver solves the hard problem (the relaxed one is always Clarabel's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// `active_set` wherever it applies (it is the faster at every size measured,
    /// BENCHMARKS.md), else `clarabel`.
    Auto,
    /// Clarabel's interior-point method on the `formulation` chosen: the reference.
    Clarabel,
    /// The dual active-set method on the condensed form ([`active_set`]), warm-started from
    /// the previous step. It needs the Hessian definite in every input a constraint
    /// involves (with `q4 = 0` it may not be).
    ActiveSet,
}

/// Solver settings exposed as parameters; the rest keep Clarabel's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SolverParams {
    /// QP solver of the hard problem: `auto` (active_set where it applies, else clarabel),
    /// `clarabel` (the reference) or `active_set` (BENCHMARKS.md).
    pub backend: Backend,
    /// Active-set backend: start from the previous step's active set.
    pub warm_start: bool,
    /// Active-set backend: changes of the active set per solve before it gives up.
    #[schemars(range(min = 1, max = 1000000))]
    pub active_set_max_iter: u32,
    /// Maximum interior-point iterations (Clarabel).
    #[schemars(range(min = 1, max = 1000))]
    pub max_iter: u32,
    /// Absolute duality-gap tolerance.
    #[schemars(range(min = 1e-12, max = 1e-2))]
    pub tol_gap_abs: f64,
    /// Relative duality-gap tolerance.
    #[schemars(range(min = 1e-12, max = 1e-2))]
    pub tol_gap_rel: f64,
    /// Feasibility tolerance (Clarabel's; the active-set backend counts a row violated
    /// beyond `tol_feas (1 + |bound|)` in the row's unit).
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
            backend: Backend::Auto,
            warm_start: true,
            active_set_max_iter: 10_000,
            max_iter: 100,
            tol_gap_abs: 1e-8,
            tol_gap_rel: 1e-8,
            tol_feas: 1e-8,
            iterative_refinement: false,
            max_step_fraction: 0.999,
        }
    }
}

impl SolverParams {
    /// Clarabel to tolerances of 1e-10, with its default step fraction and iterative
    /// refinement: the reference another backend is checked against (to 1e-6 m/s), its
    /// own error far below that.
    pub fn reference() -> Self {
        Self {
            backend: Backend::Clarabel,
            tol_gap_abs: 1e-10,
            tol_gap_rel: 1e-10,
            tol_feas: 1e-10,
            max_iter: 200,
            max_step_fraction: 0.99,
            iterative_refinement: true,
            ..Self::default()
        }
    }
}

/// The relaxed problem, solved when the hard one has no usable solution (infeasible, or
/// the solver failed): every speed bound (21) and gap bound (20) of every follower and
/// predicted step gets a slack, priced per unit of violation, and so does a_min (22) down
/// to the emergency deceleration where a_min could not keep the gap
/// ([`MpcInput::braking_floor_mps2`]); a_max and that floor stay hard (some command always
/// meets them). The prices rank what gives way first: the gap above d_max, then the speed
/// above v_min, then a_min, then the gap below d_min, and v_max last, so a follower slows
/// below v_min, down to a stop, and brakes beyond its comfort limit rather than close in
/// on the vehicle ahead, and never speeds to make room. Where the hard problem is feasible the default
/// prices change nothing (they exceed its multipliers).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RelaxationParams {
    /// Solve the relaxed problem before falling back (false: the fallback at once).
    pub enabled: bool,
    /// Price of a speed above v_max, per m/s and step.
    #[schemars(range(min = 0.0, max = 1e9), extend("x-unit" = "1/(m/s)"))]
    pub speed_max_penalty: f64,
    /// Price of the gap below d_min, per m and step.
    #[schemars(range(min = 0.0, max = 1e9), extend("x-unit" = "1/m"))]
    pub gap_min_penalty: f64,
    /// Price of a speed below v_min, per m/s and step.
    #[schemars(range(min = 0.0, max = 1e9), extend("x-unit" = "1/(m/s)"))]
    pub speed_min_penalty: f64,
    /// Price of braking beyond a_min, per m/s^2 and step, where the emergency deceleration
    /// is allowed (`accel_emergency_mps2`): above the speed's below v_min, below the gap's
    /// below d_min, so a follower brakes harder before it gives up any gap.
    #[schemars(range(min = 0.0, max = 1e9), extend("x-unit" = "1/(m/s^2)"))]
    pub accel_min_penalty: f64,
    /// Price of the gap above d_max, per m and step.
    #[schemars(range(min = 0.0, max = 1e9), extend("x-unit" = "1/m"))]
    pub gap_max_penalty: f64,
}

impl Default for RelaxationParams {
    fn default() -> Self {
        Self { enabled: true, speed_max_penalty: 1e5, gap_min_penalty: 1e4, speed_min_penalty: 1e2, accel_min_penalty: 1e3, gap_max_penalty: 1.0 }
    }
}

/// How the MPC answers links that delay states and commands (`sim.channel`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct DelayCompensation {
    /// Take each follower's state as of when it was measured (`VehicleState.measured`, older
    /// than the message over a delaying state link) and predict it to now with the lag model
    /// and the inputs planned for the steps since; and plan ahead over `command_latency_s`. Off: every state taken as of
    /// now and every plan for the step it answers, to measure what the compensation gives.
    pub enabled: bool,
    /// Latency of the command link: the plan starts ceil(latency / dt) steps after the
    /// state's step, the inputs before it those planned already (they are on their way).
    /// `platoon run` copies `sim.channel.command.latency_s` here unless it is given.
    #[schemars(range(min = 0.0, max = 1.0), extend("x-unit" = "s"))]
    pub command_latency_s: f64,
}

impl Default for DelayCompensation {
    fn default() -> Self {
        Self { enabled: true, command_latency_s: 0.0 }
    }
}

/// Parameters of the MPC. Defaults follow the paper's equations; `params/reference_code.yaml`
/// selects the reference implementation's variants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MpcParams {
    /// What computes the commands: `mpc` (the paper's centralized MPC; every key below but
    /// `acc`, `cacc`, `path_cacc` and `consensus` is its), or a classic law per follower,
    /// `acc`, `cacc`, `path_cacc` or `consensus` (`platoon_control::laws`).
    pub law: Law,
    pub acc: AccParams,
    /// Ploeg's CACC; its `v2v*` keys are the V2V links of every cooperative law.
    pub cacc: CaccParams,
    pub path_cacc: PathCaccParams,
    pub consensus: ConsensusParams,
    /// The time constant through which the per-vehicle laws turn a desired acceleration `a`
    /// into the speed command `u = v + a tau / dt`; 0: `tau_s`, the MPC's model (a plant
    /// that answers faster than the model, as a robot does, takes a shorter one).
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "s"))]
    pub law_tau_s: f64,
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
    /// Emergency deceleration, at most a_min: the per-vehicle laws, and the MPC's relaxed
    /// problem and fallback, brake up to it where braking at a_min (a comfort limit) could
    /// not keep the gap (the laws' standstill gap, the MPC's d_min) behind a vehicle ahead
    /// braking at a_min (or harder, where it does), and never otherwise; the MPC's commands
    /// too, behind a leader whose reference brakes harder than a_min within the horizon and
    /// behind a follower so braked (N steps show too little of such a stop). a_min itself
    /// turns that off (the laws as published, the MPC as the paper has it).
    #[schemars(range(min = -100.0, max = 0.0), extend("x-unit" = "m/s^2"))]
    pub accel_emergency_mps2: f64,
    /// How Clarabel poses the QP: `sparse` or `condensed` (BENCHMARKS.md: why sparse is
    /// the default). The active-set backend always solves the condensed form.
    pub formulation: Formulation,
    pub solver: SolverParams,
    pub relaxation: RelaxationParams,
    pub delay_compensation: DelayCompensation,
}

impl Default for MpcParams {
    fn default() -> Self {
        Self {
            law: Law::Mpc,
            acc: AccParams::default(),
            cacc: CaccParams::default(),
            path_cacc: PathCaccParams::default(),
            consensus: ConsensusParams::default(),
            law_tau_s: 0.0,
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
            accel_emergency_mps2: -8.0,
            accel_max_mps2: 5.0,
            formulation: Formulation::Sparse,
            solver: SolverParams::default(),
            relaxation: RelaxationParams::default(),
            delay_compensation: DelayCompensation::default(),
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
    /// The time constant [s] the laws command through (`law_tau_s`, or the model's first).
    pub fn tau_of_laws(&self) -> f64 {
        if self.law_tau_s > 0.0 {
            self.law_tau_s
        } else {
            self.tau_s[0]
        }
    }

    /// The per-vehicle laws' parameters.
    pub fn laws(&self) -> LawParams {
        LawParams { law: self.law, acc: self.acc, cacc: self.cacc.clone(), path_cacc: self.path_cacc, consensus: self.consensus }
    }

    /// The acceleration limits as the laws and the emergency braking take them.
    pub fn limits(&self) -> Limits {
        Limits { comfort_min_mps2: self.accel_min_mps2, max_mps2: self.accel_max_mps2, emergency_min_mps2: self.accel_emergency_mps2 }
    }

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

    /// Steps the plan starts after the state's step, for steps of `dt_s` [s]: the command
    /// latency's, rounded up, when compensating it.
    pub fn plan_delay_steps(&self, dt_s: f64) -> usize {
        let c = &self.delay_compensation;
        if c.enabled {
            platoon_plant::channel::steps_late(c.command_latency_s, dt_s) as usize
        } else {
            0
        }
    }

    /// Reference entries a state of steps of `dt_s` needs: the horizon's, after the plan's
    /// delay.
    pub fn reference_len_for(&self, dt_s: f64) -> usize {
        self.reference_len() + self.plan_delay_steps(dt_s)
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
        self.cacc.v2v_outages.check().map_err(|e| RangeError { key: format!("cacc.v2v_outages.{}", e.key), ..e })?;
        if self.accel_emergency_mps2 > self.accel_min_mps2 {
            return Err(RangeError {
                key: "accel_emergency_mps2".into(),
                value: format!("{:?}", self.accel_emergency_mps2),
                allowed: format!("at most accel_min_mps2 = {}", self.accel_min_mps2),
            }
            .into());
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
    /// The leader's reference speed [m/s] and acceleration [m/s^2] from step k on, where
    /// the reference carries them (the per-vehicle laws need them; the MPC does not).
    pub leader_speed_mps: Vec<f64>,
    pub leader_acceleration_mps2: Vec<f64>,
    /// Reference per follower from step k on.
    pub reference: Vec<ReferenceWindow>,
    /// The step each follower's state was measured at, where it is older than step k (a
    /// stale state from a delaying link); empty: all of step k.
    pub measured_step: Vec<u64>,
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
    /// The largest speed [m/s] from which follower `i`, braking at a_min after a reaction
    /// time of two control periods (the lag model's speed answers a command two periods
    /// later), stops d_min behind the vehicle ahead were that vehicle to brake at a_min from
    /// now on: `2 dt v + v^2/(2A) = gap - d_min + v_ahead^2/(2A)`, A = -a_min.
    /// Where it is below v_min, the lower speed bound of the hard problem becomes 0 (v_min
    /// if that is lower): the follower may slow down to a stop to keep its distance.
    /// Infinite when a_min = 0 (no braking to plan with).
    pub fn stoppable_speed_mps(&self, params: &MpcParams, i: usize) -> f64 {
        let decel = -params.accel_min_mps2;
        if decel <= 0.0 {
            return f64::INFINITY;
        }
        let (ahead_m, ahead_mps) = self.ahead(i);
        let room = 2.0 * decel * (ahead_m - self.state[i][0] - params.gap_min_m) + ahead_mps.max(0.0).powi(2);
        let reaction = 2.0 * decel * self.dt_s;
        (reaction.mul_add(reaction, room).max(0.0).sqrt() - reaction).max(0.0)
    }

    /// The position [m] and speed [m/s] of the vehicle ahead of follower `i` now (the
    /// leader's from its reference positions).
    fn ahead(&self, i: usize) -> (f64, f64) {
        match i {
            0 => (self.leader_position_m[0], (self.leader_position_m[1] - self.leader_position_m[0]) / self.dt_s),
            _ => (self.state[i - 1][0], self.state[i - 1][1]),
        }
    }

    /// The constant deceleration [m/s^2, positive] that stops follower `i` d_min behind the
    /// vehicle ahead braking at `ahead_decel_mps2`, or at a_min where that is harder
    /// ([`Limits::needed_deceleration_behind`]).
    fn needed_deceleration_mps2(&self, params: &MpcParams, i: usize, ahead_decel_mps2: f64) -> f64 {
        let (ahead_m, ahead_mps) = self.ahead(i);
        let [position_m, speed_mps, acceleration_mps2] = self.state[i];
        let sensed = Sensed { gap_m: ahead_m - position_m, ahead_speed_mps: ahead_mps, position_m, speed_mps, acceleration_mps2 };
        params.limits().needed_deceleration_behind(&sensed, params.gap_min_m, self.dt_s, ahead_decel_mps2.max(-params.accel_min_mps2))
    }

    /// How hard the leader's reference brakes at most over the window the MPC has of it
    /// [m/s^2, positive; 0 where it does not].
    fn leader_decel_mps2(&self) -> f64 {
        (-self.leader_acceleration_mps2.iter().copied().fold(0.0, f64::min)).max(0.0)
    }

    /// How hard the vehicle ahead of follower `i` brakes [m/s^2, positive; 0 where it does
    /// not]: the leader as [`MpcInput::leader_decel_mps2`], a follower its deceleration now.
    fn ahead_decel_mps2(&self, i: usize) -> f64 {
        match i {
            0 => self.leader_decel_mps2(),
            _ => (-self.state[i - 1][2]).max(0.0),
        }
    }

    /// The hardest the relaxed problem and the fallback may brake follower `i` [m/s^2]:
    /// `accel_emergency_mps2` where braking at a_min could no longer stop it d_min behind
    /// the vehicle ahead ([`MpcInput::needed_deceleration_mps2`]), a_min everywhere else.
    pub fn braking_floor_mps2(&self, params: &MpcParams, i: usize) -> f64 {
        if self.needed_deceleration_mps2(params, i, self.ahead_decel_mps2(i)) > -params.accel_min_mps2 {
            params.accel_emergency_mps2
        } else {
            params.accel_min_mps2
        }
    }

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
        let need = params.reference_len_for(reference.dt_s);
        let check_window = |name: String, values: &[f64], limit: f64| -> Result<Vec<f64>, MpcError> {
            if values.len() < need {
                return Err(fail(format!("{name} has {} entries, the horizon needs {need}", values.len())));
            }
            plausible(&values[..need], limit).map_err(|v| fail(format!("{name} contains {v}")))?;
            Ok(values[..need].to_vec())
        };
        let leader_position_m = check_window("leader reference position".into(), &reference.leader.position_m, MAX_ABS_POSITION_M)?;
        let mut out = MpcInput { step, dt_s: reference.dt_s, leader_position_m, ..Default::default() };
        let leader = &reference.leader;
        if leader.speed_mps.len() >= need && leader.acceleration_mps2.len() >= need {
            out.leader_speed_mps = check_window("leader reference speed".into(), &leader.speed_mps, MAX_ABS_RATE)?;
            out.leader_acceleration_mps2 = check_window("leader reference acceleration".into(), &leader.acceleration_mps2, MAX_ABS_RATE)?;
        }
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
            let age_s = (state.header.stamp.to_nanos() - v.measured_ns(&state.header.stamp)) as f64 * 1e-9;
            out.measured_step.push(step - ((age_s / reference.dt_s).round().max(0.0) as u64).min(step));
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
    /// The command is the fallback (neither the hard nor the relaxed problem solved).
    pub fallback: bool,
    /// Per follower: the command brakes at a_min through the lag model, `(dt/tau)(u - v)`
    /// within [`FULL_BRAKING_TOLERANCE`] of it, whether solved, relaxed or the fallback. The
    /// plant then applies only a learned residual that lowers the command.
    pub full_braking: Vec<bool>,
    /// Per follower: the command brakes harder than a_min (beyond [`FULL_BRAKING_TOLERANCE`]
    /// of it), which the MPC and the laws do only where a_min could not keep the gap, down
    /// to `accel_emergency_mps2`.
    pub emergency_braking: Vec<bool>,
    /// The whole planned input sequence [m/s], follower by follower (the horizon's N
    /// entries each), the first for step `plan_step`; empty where the command is the
    /// fallback or a law's.
    pub plan_mps: Vec<f64>,
    /// The step of the plan's first entry, and of `speed_command_mps`: the step solved,
    /// plus the command latency's steps where the MPC plans ahead over it.
    pub plan_step: u64,
}

/// How close to a_min (as a fraction of |a_min|) the first planned acceleration counts as
/// braking at the limit: the interior-point solution lies just inside the bound.
pub const FULL_BRAKING_TOLERANCE: f64 = 1e-3;

impl MpcSolution {
    pub fn from_msg(c: &PlatoonCommand) -> Self {
        Self {
            step: c.step,
            speed_command_mps: c.speed_command_mps.clone(),
            status: SolveStatus::from_code(c.solver_status),
            iterations: c.iterations,
            solve_time_s: c.solve_time_s,
            fallback: c.fallback,
            full_braking: c.full_braking.clone(),
            emergency_braking: c.emergency_braking.clone(),
            plan_mps: c.plan_mps.clone(),
            plan_step: c.plan_step,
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
            full_braking: self.full_braking.clone(),
            emergency_braking: self.emergency_braking.clone(),
            plan_mps: self.plan_mps.clone(),
            plan_step: self.plan_step,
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
    /// The hard problem was infeasible; the relaxed one ([`RelaxationParams`]) solved.
    Relaxed,
    /// A code this version does not know, as a message carried it.
    Unknown(u8),
}

impl SolveStatus {
    /// Whether the command may be taken from the solution.
    pub fn usable(self) -> bool {
        matches!(self, SolveStatus::Solved | SolveStatus::AlmostSolved | SolveStatus::Relaxed)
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
            SolveStatus::Relaxed => PlatoonCommand::STATUS_RELAXED,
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
            SolveStatus::Relaxed,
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
            SolveStatus::Relaxed => "relaxed".into(),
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

/// A QP solver set up for one [`qp::Qp`] structure (P, A and the row kinds); each solve
/// brings the QP with new data (`q`, `b`).
pub trait QpBackend: Send {
    fn solve(&mut self, qp: &qp::Qp) -> Result<BackendSolution<'_>, MpcError>;
}

/// The largest step fraction the relaxed problem is solved with (Clarabel's default).
pub const RELAXED_MAX_STEP_FRACTION: f64 = 0.99;

/// A QP with its backend, reused while the problem shape holds.
struct Stage {
    qp: qp::PlatoonQp,
    backend: Box<dyn QpBackend>,
    /// The backend that solves it: `clarabel` or `active_set`.
    name: Backend,
}

impl Stage {
    /// The hard problem, solved by the backend `solver.backend` selects.
    fn hard(params: &MpcParams, tau_s: &[f64], dt_s: f64) -> Result<Self, MpcError> {
        let solver = &params.solver;
        if solver.backend != Backend::Clarabel {
            let qp = qp::PlatoonQp::new(params, Formulation::Condensed, tau_s, dt_s, Problem::Hard);
            let settings = active_set::ActiveSetSettings { max_iter: solver.active_set_max_iter, tol_feas: solver.tol_feas, warm_start: solver.warm_start };
            match active_set::ActiveSetBackend::new(&qp.qp, settings) {
                Ok(backend) => return Ok(Self { qp, backend: Box::new(backend), name: Backend::ActiveSet }),
                Err(e) if solver.backend == Backend::ActiveSet => {
                    return Err(RangeError { key: "solver.backend".into(), value: "active_set".into(), allowed: format!("auto or clarabel here: {e}") }.into())
                }
                Err(_) => {}
            }
        }
        Self::clarabel(params, tau_s, dt_s, Problem::Hard)
    }

    fn clarabel(params: &MpcParams, tau_s: &[f64], dt_s: f64, problem: Problem) -> Result<Self, MpcError> {
        let qp = qp::PlatoonQp::new(params, params.formulation, tau_s, dt_s, problem);
        let mut solver = params.solver;
        if problem != Problem::Hard {
            // Steps closer to the boundary than Clarabel's default stall on the slacks'
            // linear prices (measured: 100 iterations without convergence at 0.999).
            solver.max_step_fraction = solver.max_step_fraction.min(RELAXED_MAX_STEP_FRACTION);
        }
        let backend = Box::new(clarabel::ClarabelBackend::new(&qp.qp, &solver)?);
        Ok(Self { qp, backend, name: Backend::Clarabel })
    }

    /// The status and, when usable, the commands, with the iterations used.
    fn solve(&mut self, params: &MpcParams, input: &MpcInput) -> Result<(SolveStatus, Option<Planned>, u32), MpcError> {
        if !self.qp.fill(params, input) {
            return Ok((SolveStatus::Infeasible, None, 0));
        }
        let sol = self.backend.solve(&self.qp.qp)?;
        let plan = self.qp.planned_commands(sol.x, &input.previous_input_mps);
        let usable = sol.status.usable() && plan.iter().all(|c| c.is_finite());
        let first = self.qp.first_commands(sol.x, &input.previous_input_mps);
        Ok((sol.status, usable.then_some(Planned { first, plan }), sol.iterations))
    }
}

/// A usable solution's commands: each follower's first, and the whole plan follower by
/// follower [m/s].
struct Planned {
    first: Vec<f64>,
    plan: Vec<f64>,
}

/// Steps of planned inputs kept for predicting stale states (a second of steps of 4 ms).
const PLANNED_STEPS_KEPT: usize = 256;

/// The hard problem of one shape and, once they were needed, the relaxed ones.
struct Prepared {
    tau_s: Vec<f64>,
    hard: Stage,
    relaxed: Option<Stage>,
    emergency: Option<Stage>,
}

/// The MPC: parameters plus the QPs and solvers it keeps between steps.
pub struct MpcCore {
    params: MpcParams,
    prepared: Option<Prepared>,
    /// The per-vehicle law, where `law` is not `mpc`.
    laws: LawCore,
    /// The input planned for each recent step (the first of the plan starting there), per
    /// follower [m/s], oldest first.
    planned: std::collections::VecDeque<(u64, Vec<f64>)>,
}

impl std::fmt::Debug for MpcCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MpcCore").field("params", &self.params).finish_non_exhaustive()
    }
}

impl MpcCore {
    pub fn new(params: MpcParams) -> Result<Self, MpcError> {
        params.validate()?;
        let laws = LawCore::new(params.laws());
        Ok(Self { params, prepared: None, laws, planned: Default::default() })
    }

    pub fn params(&self) -> &MpcParams {
        &self.params
    }

    /// The backend solving the hard problem (`clarabel` or `active_set`) and the form it
    /// solves, once a first input has set the problem up.
    pub fn backend(&self) -> Option<(Backend, Formulation)> {
        self.prepared.as_ref().map(|p| (p.hard.name, p.hard.qp.formulation()))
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

    /// The documented fallback, used when neither the hard nor the relaxed problem has a
    /// usable solution. Each follower is commanded its reference speed of the next step
    /// within [v_min, v_max], but never more than [`MpcInput::stoppable_speed_mps`], and
    /// changed from its measured speed no faster than [a_min, a_max] allow through the lag
    /// model (`a = (dt/tau)(u - v)`), braking down to the emergency deceleration where a_min
    /// could not keep the gap ([`MpcInput::braking_floor_mps2`]).
    fn fallback(p: &MpcParams, input: &MpcInput, tau_s: &[f64]) -> Vec<f64> {
        (0..input.state.len())
            .map(|i| {
                let target = input.reference[i].speed_mps[1].clamp(p.speed_min_mps, p.speed_max_mps).min(input.stoppable_speed_mps(p, i));
                let speed = input.state[i][1];
                let lag = tau_s[i] / input.dt_s;
                target.clamp(speed + input.braking_floor_mps2(p, i) * lag, speed + p.accel_max_mps2 * lag)
            })
            .collect()
    }

    /// Sets the problem up for `vehicles` followers and steps of `dt_s` [s], as the first
    /// solve of that shape does; an error where the parameters cannot solve it (`tau_s` of
    /// another length, a forced backend that does not apply). A run checks it before it
    /// starts, and a live change before it is accepted.
    pub fn prepare(&mut self, vehicles: usize, dt_s: f64) -> Result<(), MpcError> {
        let cacc_gap_s = self.params.cacc.time_gap_s;
        if self.params.law == Law::Cacc && cacc_gap_s <= dt_s / 2.0 {
            return Err(RangeError {
                key: "cacc.time_gap_s".into(),
                value: format!("{cacc_gap_s:?}"),
                allowed: format!("above dt/2 = {} s for steps of {dt_s} s: the law's filter diverges from there down", dt_s / 2.0),
            }
            .into());
        }
        let reuse = matches!(&self.prepared, Some(p) if p.hard.qp.vehicles() == vehicles && p.hard.qp.dt_s == dt_s);
        if !reuse {
            let tau_s = self.tau_for(vehicles)?;
            if let Some(tau) = tau_s.iter().find(|&&tau| dt_s * dt_s / tau >= 1.0) {
                return Err(RangeError {
                    key: "tau_s".into(),
                    value: format!("{tau:?}"),
                    allowed: format!("above dt^2 = {:.3} s for steps of {dt_s} s: the lag model diverges from dt^2/tau = 1 on", dt_s * dt_s),
                }
                .into());
            }
            let hard = Stage::hard(&self.params, &tau_s, dt_s)?;
            self.prepared = Some(Prepared { tau_s, hard, relaxed: None, emergency: None });
        }
        Ok(())
    }

    /// Solves one step: the hard problem, then the relaxed one if the hard one has no
    /// usable solution, then the fallback (or the law, where `law` is one), for the states
    /// predicted to the plan's first step where they are stale or the plan starts later
    /// ([`DelayCompensation`]). Errors only for an input whose shape does not fit the
    /// parameters.
    pub fn solve(&mut self, input: &MpcInput) -> Result<MpcSolution, MpcError> {
        if input.step == 0 {
            self.planned.clear();
            self.laws.reset();
        }
        let delay = self.params.plan_delay_steps(input.dt_s);
        let compensated = self.compensated(input, delay)?;
        let at = compensated.as_ref().unwrap_or(input);
        let mut solution = if self.params.law == Law::Mpc { self.solve_mpc(at)? } else { self.solve_law(at)? };
        solution.step = input.step;
        solution.plan_step = input.step + delay as u64;
        while self.planned.back().is_some_and(|&(step, _)| step >= solution.plan_step) {
            self.planned.pop_back();
        }
        if self.planned.len() == PLANNED_STEPS_KEPT {
            self.planned.pop_front();
        }
        self.planned.push_back((solution.plan_step, solution.speed_command_mps.clone()));
        Ok(solution)
    }

    /// The input planned for follower `i` at `step`, if it is remembered.
    fn planned_at(&self, step: u64, i: usize) -> Option<f64> {
        let first = self.planned.front()?.0;
        let (at, u) = self.planned.get(step.checked_sub(first)? as usize)?;
        (*at == step).then(|| u.get(i).copied()).flatten()
    }

    /// `input` as of `delay` steps on, where the compensation is on and that or a stale
    /// state changes it (none otherwise): each follower's state predicted from its
    /// measurement by the lag model on the inputs planned for the steps since (the previous
    /// input where none is remembered), the previous input the one planned for the step
    /// before, the reference windows from that step.
    fn compensated(&self, input: &MpcInput, delay: usize) -> Result<Option<MpcInput>, MpcError> {
        let k = input.step;
        let current = input.measured_step.iter().all(|&m| m == k);
        if !self.params.delay_compensation.enabled || (delay == 0 && current) {
            return Ok(None);
        }
        let n = input.state.len();
        let need = self.params.reference_len() + delay;
        let windows_ok = input.leader_position_m.len() >= need && input.reference.iter().all(|r| r.position_m.len() >= need);
        if input.previous_input_mps.len() != n || input.reference.len() != n || !windows_ok {
            return Err(MpcError::Input { step: k, message: format!("input shape does not fit {n} vehicles and {need} reference entries") });
        }
        let tau_s = self.tau_for(n)?;
        let to = k + delay as u64;
        let mut out = input.clone();
        for (i, &tau) in tau_s.iter().enumerate() {
            let model = qp::Model::new(input.dt_s, tau);
            let measured = input.measured_step.get(i).copied().unwrap_or(k);
            let held = input.previous_input_mps[i];
            out.state[i] = (measured..to).fold(input.state[i], |x, j| model.step(x, self.planned_at(j, i).unwrap_or(held)));
            out.previous_input_mps[i] = to.checked_sub(1).and_then(|j| self.planned_at(j, i)).unwrap_or(held);
            let r = &mut out.reference[i];
            for w in [&mut r.position_m, &mut r.speed_mps, &mut r.acceleration_mps2] {
                w.drain(..delay.min(w.len()));
            }
        }
        for w in [&mut out.leader_position_m, &mut out.leader_speed_mps, &mut out.leader_acceleration_mps2] {
            w.drain(..delay.min(w.len()));
        }
        out.measured_step.clear();
        Ok(Some(out))
    }

    /// [`MpcCore::solve`] of the centralized MPC.
    fn solve_mpc(&mut self, input: &MpcInput) -> Result<MpcSolution, MpcError> {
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
        self.prepare(vehicles, input.dt_s)?;
        let prep = self.prepared.as_mut().expect("prepared above");
        let start = Instant::now();
        let (mut status, mut command, mut iterations) = prep.hard.solve(&self.params, input)?;
        if command.is_none() && self.params.relaxation.enabled {
            // The relaxed problem as the paper's bounds have it, and its emergency form only
            // where that has no solution, or one that brakes at a_min a follower needing
            // harder braking or backs one up; of the two, the emergency form's where it
            // brakes beyond a_min or the other backs up (elsewhere they agree but for the
            // last bits, and runs that never need the emergency form stay the same runs).
            let p = &self.params;
            let (comfort, more) = Self::solve_relaxed(&mut prep.relaxed, Problem::Relaxed, p, &prep.tau_s, input)?;
            iterations += more;
            let relaxed = match comfort {
                Some(u) if !Self::brakes_at_a_min_too_close(p, input, &prep.tau_s, &u.first) && !Self::backs_up(input, &prep.tau_s, &u.first) => Some(u),
                comfort => {
                    let (emergency, more) = Self::solve_relaxed(&mut prep.emergency, Problem::Emergency, p, &prep.tau_s, input)?;
                    iterations += more;
                    match (comfort, emergency) {
                        (Some(u), Some(e))
                            if !Self::backs_up(input, &prep.tau_s, &u.first) && !Self::braking(p, input, &prep.tau_s, &e.first).1.contains(&true) =>
                        {
                            Some(u)
                        }
                        (comfort, emergency) => emergency.or(comfort),
                    }
                }
            };
            if relaxed.is_some() {
                (status, command) = (SolveStatus::Relaxed, relaxed);
            }
        }
        let solve_time_s = start.elapsed().as_secs_f64();
        let fallback = command.is_none();
        let (mut speed_command_mps, mut plan_mps) = match command {
            Some(c) => (c.first, c.plan),
            None => (Self::fallback(&self.params, input, &prep.tau_s), Vec::new()),
        };
        // N steps show too little of the road behind a vehicle braking harder than a_min:
        // braking at a_min keeps d_min over them and not to a stop. Behind the leader's
        // reference braking so, and behind a follower made to brake so here, where a_min can
        // no longer stop a follower d_min behind, it brakes as hard as that takes, up to the
        // emergency deceleration, as the laws do.
        let p = &self.params;
        let (per_follower, comfort) = (plan_mps.len() / vehicles, -p.accel_min_mps2);
        let mut ahead_decel = input.leader_decel_mps2();
        for (i, command) in speed_command_mps.iter_mut().enumerate() {
            let needed = input.needed_deceleration_mps2(p, i, ahead_decel);
            let hard = p.accel_emergency_mps2 < p.accel_min_mps2 && ahead_decel > comfort && needed > comfort;
            ahead_decel = 0.0;
            if hard {
                let decel = needed.min(-p.accel_emergency_mps2);
                let braking = input.state[i][1] - decel * prep.tau_s[i] / input.dt_s;
                if braking < *command {
                    *command = braking;
                    if let Some(first) = plan_mps.get_mut(i * per_follower) {
                        *first = braking;
                    }
                    ahead_decel = decel;
                }
            }
        }
        let (full_braking, emergency_braking) = Self::braking(&self.params, input, &prep.tau_s, &speed_command_mps);
        Ok(MpcSolution {
            step: input.step,
            speed_command_mps,
            status,
            iterations,
            solve_time_s,
            fallback,
            full_braking,
            emergency_braking,
            plan_mps,
            plan_step: input.step,
        })
    }

    /// The commands of the relaxed `problem`, set up in `stage` once needed, with the
    /// iterations used.
    fn solve_relaxed(
        stage: &mut Option<Stage>,
        problem: Problem,
        params: &MpcParams,
        tau_s: &[f64],
        input: &MpcInput,
    ) -> Result<(Option<Planned>, u32), MpcError> {
        if stage.is_none() {
            *stage = Some(Stage::clarabel(params, tau_s, input.dt_s, problem)?);
        }
        let (_, commands, iterations) = stage.as_mut().expect("set up above").solve(params, input)?;
        Ok((commands, iterations))
    }

    /// Whether `commands` brake a follower at a_min where braking at a_min cannot keep its
    /// gap ([`MpcInput::braking_floor_mps2`]).
    fn brakes_at_a_min_too_close(params: &MpcParams, input: &MpcInput, tau_s: &[f64], commands: &[f64]) -> bool {
        let (full, _) = Self::braking(params, input, tau_s, commands);
        (0..commands.len()).any(|i| full[i] && input.braking_floor_mps2(params, i) < params.accel_min_mps2)
    }

    /// Whether `commands` take a follower's speed below 0 two steps on (the first step its
    /// command moves, through the lag model).
    fn backs_up(input: &MpcInput, tau_s: &[f64], commands: &[f64]) -> bool {
        commands
            .iter()
            .zip(&input.state)
            .zip(tau_s)
            .any(|((u, &[_, speed_mps, acceleration_mps2]), tau)| speed_mps + (acceleration_mps2 + input.dt_s / tau * (u - speed_mps)) * input.dt_s < 0.0)
    }

    /// Per follower: whether `commands` brake at a_min (or harder) through the lag model,
    /// and whether harder.
    fn braking(params: &MpcParams, input: &MpcInput, tau_s: &[f64], commands: &[f64]) -> (Vec<bool>, Vec<bool>) {
        let accel: Vec<f64> = commands.iter().zip(&input.state).zip(tau_s).map(|((u, x), tau)| input.dt_s / tau * (u - x[1])).collect();
        let a_min = params.accel_min_mps2;
        let full = accel.iter().map(|&a| a <= a_min * (1.0 - FULL_BRAKING_TOLERANCE)).collect();
        (full, accel.iter().map(|&a| a < a_min * (1.0 + FULL_BRAKING_TOLERANCE)).collect())
    }

    /// One step of the per-vehicle law: each follower's desired acceleration from its gap
    /// to the vehicle ahead (the leader's reference for the first), the speeds, its own
    /// acceleration and the desired acceleration ahead, as the speed command that gives it
    /// through the lag model.
    fn solve_law(&mut self, input: &MpcInput) -> Result<MpcSolution, MpcError> {
        let vehicles = input.state.len();
        if vehicles == 0 || input.leader_position_m.is_empty() || input.leader_speed_mps.len() < 2 || input.leader_acceleration_mps2.len() < 2 {
            return Err(MpcError::Input {
                step: input.step,
                message: format!(
                    "law {} needs the leader's reference position, speed and acceleration of this step and the next",
                    param_schema::spelled(&self.params.law)
                ),
            });
        }
        self.prepare(vehicles, input.dt_s)?;
        let tau_s = if self.params.law_tau_s > 0.0 { vec![self.params.law_tau_s; vehicles] } else { self.tau_for(vehicles)? };
        let start = Instant::now();
        let (dt, x) = (input.dt_s, &input.state);
        let p = &self.params;
        // The leader's desired acceleration is the acceleration it will have.
        let leader = Beacon { position_m: input.leader_position_m[0], speed_mps: input.leader_speed_mps[0], desired_mps2: input.leader_acceleration_mps2[1] };
        let desired = self.laws.desired(dt, &tau_s, input.step as f64 * dt, leader, p.limits(), |i| {
            let (position_m, speed_mps) = match i {
                0 => (leader.position_m, leader.speed_mps),
                _ => (x[i - 1][0], x[i - 1][1]),
            };
            Sensed { gap_m: position_m - x[i][0], ahead_speed_mps: speed_mps, position_m: x[i][0], speed_mps: x[i][1], acceleration_mps2: x[i][2] }
        });
        let speed_command_mps: Vec<f64> = desired.iter().zip(x).zip(&tau_s).map(|((a, x), tau)| x[1] + a * tau / dt).collect();
        let solve_time_s = start.elapsed().as_secs_f64();
        let (full_braking, emergency_braking) = Self::braking(&self.params, input, &tau_s, &speed_command_mps);
        Ok(MpcSolution {
            step: input.step,
            speed_command_mps,
            status: SolveStatus::Solved,
            iterations: 0,
            solve_time_s,
            fallback: false,
            full_braking,
            emergency_braking,
            plan_mps: Vec::new(),
            plan_step: input.step,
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
        assert_eq!(constants.len(), 7);
        for (name, code) in constants {
            let status = SolveStatus::from_code(code);
            assert_eq!(status.code(), code);
            assert_eq!(format!("STATUS_{}", status.name().to_uppercase()), name);
        }
        assert_eq!(SolveStatus::from_code(9), SolveStatus::Unknown(9));
        assert!(SolveStatus::Solved.usable() && SolveStatus::AlmostSolved.usable() && SolveStatus::Relaxed.usable());
        assert!(!SolveStatus::MaxIterations.usable() && !SolveStatus::Infeasible.usable() && !SolveStatus::Unknown(9).usable());
    }
}
