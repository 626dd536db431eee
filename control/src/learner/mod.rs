//! [`ResidualLearner`]: builds one training sample per vehicle per step, retrains every Cth
//! steps, and predicts the residual speed correction added to the physics command.
//!
//! Paper features (Table 3, input dim 3): the desired speed asked of the actuator (the
//! command q_k = u_k + r_k), the actual speed v_k, and the last residual r_{k-1}; the target
//! is the residual between commanded and achieved speed, `s_k - q_k`. The network is so a
//! model of what the actuator gets wrong, learned with exact inputs (the noise is only in
//! the target). The correction for step k is the `r` that cancels the predicted error of
//! the command `u_k + r`: `r = -e(u_k + r, v_k, r_{k-1})`, found by fixed-point iteration.
//!
//! The learned map is an [`estimator::Estimator`]: the network ([`net`]) as the paper has it,
//! and beside it any estimator that learns from the same samples.
//!
//! Retraining is a [`TrainJob`], a pure function of its inputs, so a node can run it on
//! another thread; the model it produces is used from a defined step on (`swap_delay_steps`
//! after the step that started it), which keeps lockstep runs deterministic.

use std::collections::VecDeque;
use std::time::Instant;

use param_schema::RangeError;
use platoon_msgs::{Header, LearnerStatus, PlatoonState};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

pub mod estimator;
pub mod net;

use self::estimator::{estimator_for, Estimator, Sample};
use self::net::NetParams;

/// What the network learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Output {
    /// PERL: the actuator's error on top of the physics model, inputs (command, actual
    /// speed, last residual), target `s - q`; the correction cancels the predicted error.
    Residual,
    /// The reference implementation's learner: inputs (physics command, actual speed),
    /// target the error that remains, `u - s`; the prediction is added to the command as
    /// it is.
    ReferenceCode,
    /// The NN baseline, no physics prior: the whole actuator command from the desired
    /// speed, inputs (desired speed, actual speed, last command), target the command that
    /// produced the achieved speed taken as the desired one. Until its first model the
    /// planned speed is the command.
    Command,
}

/// Iterations of the fixed point `r = -e(u + r)` at most.
const FIXED_POINT_ITERATIONS: usize = 20;
/// The fixed point stops when a step changes `r` by less than this [m/s].
const FIXED_POINT_TOLERANCE_MPS: f64 = 1e-6;
/// Intervals of the grid that brackets the root when the iteration does not settle.
const ROOT_GRID: usize = 40;
/// Bisections of the bracket: 2 bound / 40 / 2^30, far below the tolerance.
const BISECTIONS: usize = 30;

/// Which samples a retrain uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Window {
    /// Every sample so far.
    All,
    /// The last `window_samples` samples.
    Last,
    /// The samples since the previous retrain.
    SinceRetrain,
}

/// Parameters of the residual learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerParams {
    /// `residual` (PERL), `reference_code` (the published code's learner) or `command`
    /// (the NN baseline).
    pub output: Output,
    /// Cth: retrain every this many steps (5 on the robots).
    #[schemars(range(min = 1, max = 100000), extend("x-unit" = "steps"))]
    pub retrain_every_steps: u64,
    /// Which samples a retrain uses: all, the last `window_samples`, or those since the
    /// previous retrain.
    pub window: Window,
    /// Samples kept for `window: last` (one per vehicle per step).
    #[schemars(range(min = 1, max = 1000000), extend("x-unit" = "samples"))]
    pub window_samples: usize,
    /// Continue from the current weights instead of a fresh initialization.
    pub warm_start: bool,
    /// Steps between the start of a retrain and the first use of its model.
    #[schemars(range(min = 0, max = 1000), extend("x-unit" = "steps"))]
    pub swap_delay_steps: u64,
    /// Residuals are clamped to +-this.
    #[schemars(range(max = 100.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s"))]
    pub residual_bound_mps: f64,
    /// Fewer samples than this: no retrain, the correction stays as it is (zero at first).
    #[schemars(range(min = 2, max = 1000000), extend("x-unit" = "samples"))]
    pub min_samples: usize,
    /// Seed of initialization and shuffling; retrain n uses seed + n.
    pub seed: u64,
    /// Evaluate the learned map only inside the range each feature had in the samples it
    /// learned from, at the nearest value in range outside it: the correction is held at
    /// the edge of what was seen, not extrapolated (a network or a polynomial fitted at
    /// cruise says nothing about a hard brake). False: the map as it is everywhere (the
    /// paper).
    pub hold_outside_samples: bool,
    pub net: NetParams,
}

impl Default for LearnerParams {
    fn default() -> Self {
        Self {
            output: Output::Residual,
            retrain_every_steps: 20,
            window: Window::Last,
            window_samples: 400,
            warm_start: false,
            swap_delay_steps: 1,
            residual_bound_mps: 5.0,
            min_samples: 20,
            seed: 1,
            hold_outside_samples: true,
            net: NetParams::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Parameter(#[from] RangeError),
}

impl LearnerError {
    pub fn key(&self) -> Option<&str> {
        match self {
            LearnerError::Parameter(e) => Some(&e.key),
        }
    }
}

impl LearnerParams {
    /// Every value within the range its schema gives.
    pub fn validate(&self) -> Result<(), LearnerError> {
        Ok(param_schema::check(self)?)
    }

    /// Whether a running learner with these parameters takes `next`: valid, and of the same
    /// `output` (the samples are of that kind).
    pub fn check_change(&self, next: &LearnerParams) -> Result<(), LearnerError> {
        next.validate()?;
        if next.output != self.output {
            return Err(RangeError {
                key: "output".into(),
                value: format!("{:?}", next.output),
                allowed: format!("{:?}, as at start (the samples are of that kind)", self.output),
            }
            .into());
        }
        Ok(())
    }
}

/// One retrain, detached from the learner: run it anywhere, then hand the outcome back.
#[derive(Debug, Clone)]
pub struct TrainJob {
    pub step: u64,
    samples: Vec<Sample>,
    /// The estimator in use: what is fitted from (a warm start) and compared with.
    current: Box<dyn Estimator>,
    output: Output,
    seed: u64,
}

/// The result of a [`TrainJob`].
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    step: u64,
    /// The accepted estimator and the range of the samples it learned from.
    estimator: Option<(Box<dyn Estimator>, FeatureRange)>,
    report: LearnerStatus,
}

/// Per feature, the smallest and largest value of the samples a map learned from (empty:
/// none yet, nothing is held).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FeatureRange(Vec<(f64, f64)>);

impl FeatureRange {
    pub fn of(samples: &[Sample]) -> Self {
        let mut range = Self::default();
        samples.iter().for_each(|(x, _)| range.extend(x));
        range
    }

    pub fn extend(&mut self, x: &[f64]) {
        if self.0.is_empty() {
            self.0 = x.iter().map(|&v| (v, v)).collect();
        }
        for ((lo, hi), &v) in self.0.iter_mut().zip(x) {
            (*lo, *hi) = (lo.min(v), hi.max(v));
        }
    }

    /// `x` with each feature moved to the nearest value in range.
    pub fn clamp(&self, x: &[f64]) -> Vec<f64> {
        x.iter().enumerate().map(|(i, &v)| self.0.get(i).map_or(v, |&(lo, hi)| v.clamp(lo, hi))).collect()
    }
}

impl TrainJob {
    /// Trains, then applies the guards: a model with a non-finite prediction, or whose
    /// validation loss is worse than the current model's on the same samples, is rejected.
    /// Without a current model the comparison is with the physics model alone (zero
    /// residual), so nothing is learned where there is nothing to learn.
    pub fn run(mut self) -> TrainOutcome {
        let started = Instant::now();
        let mut fit = self.current.fit(&self.samples, self.seed);
        let train_time_s = started.elapsed().as_secs_f64();
        let finite = self.samples.iter().all(|(x, _)| fit.estimator.predict(0, x).is_some_and(f64::is_finite));
        let has_current = self.current.is_trained();
        let current_loss = match self.output {
            _ if has_current => self.current.mse(&fit.validation),
            Output::Residual | Output::ReferenceCode => fit.validation.iter().map(|(_, y)| y * y).sum::<f64>() / fit.validation.len() as f64,
            // No physics prior to compare a first command model with.
            Output::Command => f64::NAN,
        };
        let reason = if !finite || !fit.train_loss.is_finite() {
            "non-finite predictions".to_owned()
        } else {
            // NaN (no validation samples) compares false: accepted.
            let whose = if has_current { "the current model's" } else { "the physics model's (zero residual)" };
            if fit.validation_loss > current_loss {
                format!("validation loss {:.4e} is worse than {whose} {current_loss:.4e}", fit.validation_loss)
            } else {
                String::new()
            }
        };
        let accepted = reason.is_empty();
        TrainOutcome {
            step: self.step,
            report: LearnerStatus {
                header: Header::default(),
                step: self.step,
                model_version: 0,
                samples: self.samples.len() as u32,
                train_loss: fit.train_loss,
                validation_loss: fit.validation_loss,
                epochs: fit.epochs,
                train_time_s,
                accepted,
                reason,
            },
            estimator: accepted.then(|| (fit.estimator, FeatureRange::of(&self.samples))),
        }
    }
}

/// The `r` with `r = -e(u + r, v, last)`: the correction that cancels the predicted actuator
/// error of the command `u + r`. The fixed-point iteration is a contraction while the
/// learned error changes slower than the command (|de/dq| < 1) and then reaches the
/// tolerance in a few steps. Where it does not settle (a steep learned error, e.g. around
/// commands the samples barely cover), the root of `g(r) = r + e(u + r)` is bracketed on a
/// grid over [-bound, bound] and bisected, the root nearest zero winning; with no root, the
/// grid point with the smallest |g|.
fn cancel_error(mut error: impl FnMut(&[f64]) -> f64, u: f64, speed: f64, last: f64, bound: f64) -> f64 {
    let mut e = |r: f64| error(&[u + r, speed, last]);
    let mut r = 0.0;
    for _ in 0..FIXED_POINT_ITERATIONS {
        let next = (-e(r)).clamp(-bound, bound);
        // A value held at the bound by the clamp is no fixed point of `r = -e(u + r)`.
        if !next.is_finite() || ((next - r).abs() < FIXED_POINT_TOLERANCE_MPS && next.abs() < bound) {
            return next;
        }
        r = next;
    }
    let mut g = |r: f64| r + e(r);
    let grid: Vec<(f64, f64)> = (0..=ROOT_GRID).map(|i| -bound + 2.0 * bound * i as f64 / ROOT_GRID as f64).map(|r| (r, g(r))).collect();
    let bracket = grid
        .windows(2)
        .filter(|w| w[0].1.is_finite() && w[1].1.is_finite() && w[0].1.signum() != w[1].1.signum())
        .min_by(|a, b| a[0].0.abs().min(a[1].0.abs()).total_cmp(&b[0].0.abs().min(b[1].0.abs())));
    match bracket {
        Some(w) => {
            let ((mut lo, mut g_lo), (mut hi, _)) = (w[0], w[1]);
            for _ in 0..BISECTIONS {
                let mid = 0.5 * (lo + hi);
                let g_mid = g(mid);
                if g_mid.signum() == g_lo.signum() {
                    (lo, g_lo) = (mid, g_mid);
                } else {
                    hi = mid;
                }
            }
            0.5 * (lo + hi)
        }
        None => grid.iter().filter(|p| p.1.is_finite()).min_by(|a, b| a.1.abs().total_cmp(&b.1.abs())).map_or(0.0, |p| p.0),
    }
}

/// Counters of what the learner did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LearnerCounters {
    pub retrains: u64,
    pub rejected: u64,
    /// Residuals limited to the bound.
    pub clamped: u64,
}

/// What the learner remembers of the previous step to build samples when the next state
/// (which carries the actuator's response) arrives.
#[derive(Debug, Clone)]
struct Previous {
    step: u64,
    speed_mps: Vec<f64>,
    /// The third input at that step: last residual (PERL) or last command (NN).
    last_mps: Vec<f64>,
}

/// The online residual learner.
#[derive(Debug, Clone)]
pub struct ResidualLearner {
    params: LearnerParams,
    samples: VecDeque<Sample>,
    since_retrain: usize,
    previous: Option<Previous>,
    estimator: Box<dyn Estimator>,
    /// The range of the samples the estimator learned from.
    range: FeatureRange,
    /// Accepted retrains so far: the version of the model in use.
    version: u64,
    /// A retrain's model and the step it applies from.
    pending: Option<(u64, TrainOutcome)>,
    /// A retrain handed out by `observe` and not yet installed: the step it applies from.
    in_flight: Option<u64>,
    retrains_started: u64,
    /// A retrain step skipped for too few samples, reported with the next residual.
    skipped: Option<LearnerStatus>,
    pub counters: LearnerCounters,
}

impl ResidualLearner {
    pub fn new(params: LearnerParams) -> Result<Self, LearnerError> {
        params.validate()?;
        Ok(Self {
            estimator: estimator_for(&params),
            range: FeatureRange::default(),
            params,
            samples: VecDeque::new(),
            since_retrain: 0,
            previous: None,
            version: 0,
            pending: None,
            in_flight: None,
            retrains_started: 0,
            skipped: None,
            counters: LearnerCounters::default(),
        })
    }

    /// Takes new parameters, keeping the samples and the model: they apply from the next
    /// step observed. What the samples are (`output`) cannot change in a run.
    pub fn set_params(&mut self, params: LearnerParams) -> Result<(), LearnerError> {
        self.params.check_change(&params)?;
        self.estimator.configure(&params);
        self.params = params;
        Ok(())
    }

    pub fn params(&self) -> &LearnerParams {
        &self.params
    }

    /// Version of the model in use (0: none yet).
    pub fn model_version(&self) -> u64 {
        self.version
    }

    /// Takes in the state of step k: adds the samples of step k-1 (whose response the state
    /// reports) and returns a retrain to run when step k is a retrain step. Call
    /// [`ResidualLearner::install`] with its outcome before asking for the residual of the
    /// step it applies from.
    pub fn observe(&mut self, state: &PlatoonState) -> Option<TrainJob> {
        if let Some(prev) = self.previous.as_ref().filter(|p| p.step + 1 == state.step && p.speed_mps.len() == state.vehicles.len()) {
            for (i, v) in state.vehicles.iter().enumerate() {
                let values = [v.actuator_speed_mps, v.applied_command_mps, prev.speed_mps[i], prev.last_mps[i]];
                if v.stale || values.iter().any(|x| !x.is_finite()) {
                    continue;
                }
                let (q, s) = (v.applied_command_mps, v.actuator_speed_mps);
                let sample = match self.params.output {
                    Output::Residual => (vec![q, prev.speed_mps[i], prev.last_mps[i]], s - q),
                    Output::ReferenceCode => {
                        let u = q - v.residual_mps;
                        (vec![u, prev.speed_mps[i]], u - s)
                    }
                    Output::Command => (vec![s, prev.speed_mps[i], prev.last_mps[i]], q),
                };
                self.estimator.observe(i, &sample);
                if !self.estimator.retrains() {
                    self.range.extend(&sample.0);
                }
                self.samples.push_back(sample);
                self.since_retrain += 1;
            }
            let keep = match self.params.window {
                Window::Last => self.params.window_samples,
                // Only the newest samples can ever be used again.
                Window::SinceRetrain => self.since_retrain,
                Window::All => usize::MAX,
            };
            while self.samples.len() > keep {
                self.samples.pop_front();
            }
        }
        let k = state.step;
        let due = self.estimator.retrains() && k > 0 && k.is_multiple_of(self.params.retrain_every_steps) && self.pending.is_none() && self.in_flight.is_none();
        let window: Vec<Sample> = match self.params.window {
            Window::SinceRetrain => self.samples.iter().rev().take(self.since_retrain).rev().cloned().collect(),
            _ => self.samples.iter().cloned().collect(),
        };
        if !due {
            return None;
        }
        if window.len() < self.params.min_samples {
            self.skipped = Some(LearnerStatus {
                header: Header::default(),
                step: k,
                model_version: self.version,
                samples: window.len() as u32,
                train_loss: f64::NAN,
                validation_loss: f64::NAN,
                epochs: 0,
                train_time_s: 0.0,
                accepted: false,
                reason: format!("too few samples: {} < min_samples {}", window.len(), self.params.min_samples),
            });
            return None;
        }
        self.since_retrain = 0;
        self.retrains_started += 1;
        self.in_flight = Some(k + self.params.swap_delay_steps);
        Some(TrainJob {
            step: k,
            samples: window,
            current: self.estimator.clone(),
            output: self.params.output,
            seed: self.params.seed.wrapping_add(self.retrains_started),
        })
    }

    /// Hands back a finished retrain; its model (if accepted) is used from step
    /// `job.step + swap_delay_steps` on.
    pub fn install(&mut self, outcome: TrainOutcome) {
        let from = outcome.step + self.params.swap_delay_steps;
        self.in_flight = None;
        self.pending = Some((from, outcome));
    }

    /// Whether a retrain handed out by `observe` must be installed before step `step` is
    /// observed: its model applies from that step on.
    pub fn must_install_before(&self, step: u64) -> bool {
        self.in_flight.is_some_and(|from| from <= step)
    }

    /// The residual for step k of `state` given the physics commands of that step, and the
    /// status of a retrain whose outcome took effect at this step (or that was skipped),
    /// stamped by the caller.
    pub fn residual(&mut self, state: &PlatoonState, physics_mps: &[f64]) -> (Vec<f64>, Option<LearnerStatus>) {
        let mut report = self.skipped.take();
        if let Some((from, _)) = &self.pending {
            if *from <= state.step {
                let (_, outcome) = self.pending.take().expect("checked");
                self.counters.retrains += 1;
                if let Some((estimator, range)) = outcome.estimator {
                    self.estimator = estimator;
                    self.range = range;
                    self.version += 1;
                } else {
                    self.counters.rejected += 1;
                }
                report = Some(LearnerStatus { model_version: self.version, ..outcome.report });
            }
        }
        let bound = self.params.residual_bound_mps;
        let output = self.params.output;
        let last: Vec<f64> = state
            .vehicles
            .iter()
            .map(|v| match output {
                Output::Residual | Output::ReferenceCode => v.residual_mps,
                Output::Command => v.applied_command_mps,
            })
            .map(|x| if x.is_finite() { x } else { 0.0 })
            .collect();
        let residual: Vec<f64> = if !self.estimator.is_trained() {
            vec![0.0; physics_mps.len()]
        } else {
            let estimator = &mut self.estimator;
            let counters = &mut self.counters;
            let range = self.params.hold_outside_samples.then_some(&self.range);
            let held = |x: &[f64]| range.map_or_else(|| x.to_vec(), |r| r.clamp(x));
            physics_mps
                .iter()
                .zip(&state.vehicles)
                .zip(&last)
                .enumerate()
                .map(|(i, ((&u, v), &last))| {
                    let mut map = |x: &[f64]| estimator.predict(i, &held(x)).unwrap_or(f64::NAN);
                    let r = match output {
                        Output::Residual => cancel_error(&mut map, u, v.speed_mps, last, bound),
                        Output::ReferenceCode => map(&[u, v.speed_mps]),
                        // The command less the desired speed it was evaluated at: held, the
                        // correction of the nearest desired speed seen.
                        Output::Command => map(&[u, v.speed_mps, last]) - held(&[u])[0],
                    };
                    if !r.is_finite() {
                        return 0.0;
                    }
                    if r.abs() >= bound {
                        counters.clamped += 1;
                    }
                    r.clamp(-bound, bound)
                })
                .collect()
        };
        self.previous = Some(Previous { step: state.step, speed_mps: state.vehicles.iter().map(|v| v.speed_mps).collect(), last_mps: last });
        (residual, report)
    }
}

#[cfg(test)]
mod tests {
    use super::estimator::NetEstimator;
    use super::net;
    use super::*;
    use platoon_msgs::VehicleState;

    /// One vehicle whose actuator produces `1.1 q - 3` exactly; the physics command sweeps
    /// 15..25 m/s. Returns the learner after `steps` steps and the last state.
    fn drive(params: LearnerParams, steps: u64) -> (ResidualLearner, PlatoonState) {
        drive_actuator(params, steps, |q| 1.1 * q - 3.0)
    }

    fn drive_actuator(params: LearnerParams, steps: u64, actuator: impl Fn(f64) -> f64) -> (ResidualLearner, PlatoonState) {
        let mut learner = ResidualLearner::new(params).unwrap();
        let mut state = PlatoonState { step: 0, vehicles: vec![VehicleState { id: 1, speed_mps: 20.0, ..Default::default() }], ..Default::default() };
        for k in 0..steps {
            state.step = k;
            if let Some(job) = learner.observe(&state) {
                learner.install(job.run());
            }
            let u = 20.0 + 5.0 * (0.05 * k as f64).sin();
            let (r, _) = learner.residual(&state, &[u]);
            let q = u + r[0];
            let v = &mut state.vehicles[0];
            v.applied_command_mps = q;
            v.residual_mps = r[0];
            v.actuator_speed_mps = actuator(q);
            v.speed_mps = 0.8 * v.speed_mps + 0.2 * v.actuator_speed_mps;
        }
        state.step = steps;
        (learner, state)
    }

    #[test]
    fn the_residual_is_zero_before_a_model_and_inverts_the_actuator_after() {
        let params = LearnerParams { min_samples: 20, ..LearnerParams::default() };
        let (mut fresh, state) = drive(params.clone(), 10);
        assert_eq!(fresh.model_version(), 0);
        assert_eq!(fresh.residual(&state, &[20.0]).0, vec![0.0]);

        let (mut trained, state) = drive(params, 400);
        assert!(trained.model_version() >= 5, "version {}", trained.model_version());
        for u in [16.0, 17.0, 18.0, 20.0, 22.0, 23.0, 24.0] {
            let r = trained.residual(&state, &[u]).0[0];
            // The actuator then produces 1.1 (u + r) - 3: close to the requested u.
            let produced = 1.1 * (u + r) - 3.0;
            let uncorrected = (1.1 * u - 3.0 - u).abs();
            assert!((produced - u).abs() < 0.3 * uncorrected, "u {u}: r {r} gives {produced}, uncorrected error {uncorrected}");
        }
    }

    #[test]
    fn an_over_responsive_actuator_is_inverted_where_the_iteration_would_diverge() {
        // s = 2.6 q - 32: the error's slope is 1.6, so r = -e(u + r) alternates with growing
        // steps; the bracketed root still gives the command that produces u.
        let actuator = |q: f64| 2.6 * q - 32.0;
        let (mut trained, state) = drive_actuator(LearnerParams { min_samples: 20, ..LearnerParams::default() }, 400, actuator);
        assert!(trained.model_version() >= 1);
        for u in [18.0, 19.0, 21.0, 22.0] {
            let r = trained.residual(&state, &[u]).0[0];
            let produced = actuator(u + r);
            let uncorrected = (actuator(u) - u).abs();
            assert!((produced - u).abs() < 0.3 * uncorrected, "u {u}: r {r} gives {produced}, uncorrected error {uncorrected}");
        }
    }

    #[test]
    fn too_few_samples_are_reported_and_leave_the_correction_at_zero() {
        let params = LearnerParams { min_samples: 1000, retrain_every_steps: 10, ..LearnerParams::default() };
        let mut learner = ResidualLearner::new(params).unwrap();
        let mut state = PlatoonState { vehicles: vec![VehicleState { id: 1, speed_mps: 20.0, ..Default::default() }], ..Default::default() };
        let mut reports = Vec::new();
        for k in 0..=10 {
            state.step = k;
            assert!(learner.observe(&state).is_none());
            let (r, report) = learner.residual(&state, &[20.0]);
            assert_eq!(r, vec![0.0]);
            reports.extend(report);
        }
        assert_eq!(reports.len(), 1);
        assert!(!reports[0].accepted);
        assert_eq!(reports[0].reason, "too few samples: 10 < min_samples 1000");
    }

    #[test]
    fn the_reference_code_variant_learns_the_remaining_error() {
        // Its first model sees uncorrected data: target u - s = 3 - 0.1 u, about 1 m/s at
        // 20 m/s, a first-order correction. (Later models learn the error left after the
        // correction, which shrinks it again: the code's variant does not settle.)
        let (mut learner, state) = drive(LearnerParams { output: Output::ReferenceCode, ..LearnerParams::default() }, 25);
        assert_eq!(learner.model_version(), 1);
        let r = learner.residual(&state, &[20.0]).0[0];
        assert!(r > 0.6 && r < 1.3, "r = {r}");
    }

    #[test]
    fn residuals_are_clamped_and_counted() {
        let params = LearnerParams { residual_bound_mps: 0.1, ..LearnerParams::default() };
        let (mut learner, state) = drive(params, 100);
        let r = learner.residual(&state, &[16.0]).0[0];
        assert!(r.abs() <= 0.1);
        assert!(learner.counters.clamped > 0);
    }

    #[test]
    fn a_model_worse_than_the_current_one_is_rejected() {
        let samples: Vec<(Vec<f64>, f64)> = (0..200)
            .map(|i| {
                let q = 15.0 + i as f64 * 0.05;
                (vec![q, q, 0.0], 0.1 * q - 3.0)
            })
            .collect();
        let good = net::train(&samples, &NetParams::default(), None, 1).model;
        let current = Box::new(NetEstimator::new(NetParams { epochs: 1, ..NetParams::default() }, false, Some(good)));
        let job = TrainJob { step: 40, samples, current, output: Output::Residual, seed: 2 };
        let outcome = job.run();
        assert!(!outcome.report.accepted);
        assert!(outcome.report.reason.contains("worse than the current model"), "{}", outcome.report.reason);
        assert!(outcome.estimator.is_none());
    }

    #[test]
    fn the_same_seed_gives_the_same_residuals() {
        let run = |seed| {
            let (mut l, s) = drive(LearnerParams { seed, ..LearnerParams::default() }, 120);
            l.residual(&s, &[21.0]).0[0].to_bits()
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
    }

    #[test]
    fn bad_parameters_are_refused_with_key_and_range() {
        let e = ResidualLearner::new(LearnerParams { retrain_every_steps: 0, ..LearnerParams::default() }).unwrap_err();
        assert_eq!(e.to_string(), "parameter retrain_every_steps = 0 is out of range: [1, 100000] steps");
        let mut p = LearnerParams::default();
        p.net.validation_split = 0.95;
        assert!(ResidualLearner::new(p).unwrap_err().to_string().contains("net.validation_split"));
    }
}
