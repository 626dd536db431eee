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
pub mod recursive;

use self::estimator::{estimator_for, Estimator, Sample};
use self::net::NetParams;
use self::recursive::{ObserverParams, OracleParams, RlsParams};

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

/// What learns the map from a sample's features to its target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum EstimatorKind {
    /// The paper's network (`net`), retrained on the window every `retrain_every_steps`.
    Net,
    /// Recursive least squares on a polynomial in the command (`rls`), every sample.
    Rls,
    /// A disturbance observer: a filtered bias (`observer`), every sample; `output: residual`.
    Observer,
    /// The simulator's true error map without its noise (`oracle`): a reference line, not a
    /// controller; `output: residual`.
    Oracle,
}

/// Secant steps towards the root of `r + e(u + r)` at most ([`cancel_error`]).
const FIXED_POINT_ITERATIONS: usize = 20;
/// The iteration stops when a step changes `r` by less than this [m/s].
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

impl Window {
    /// Which samples, in words (`the last 500 samples`), for logs.
    pub fn describe(self, window_samples: usize) -> String {
        match self {
            Self::All => "every sample so far".into(),
            Self::Last => format!("the last {window_samples} samples"),
            Self::SinceRetrain => "the samples since the previous retrain".into(),
        }
    }
}

/// Parameters of the residual learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerParams {
    /// `residual` (PERL), `reference_code` (the published code's learner) or `command`
    /// (the NN baseline).
    pub output: Output,
    /// What learns the map: `net` (the paper), `rls`, `observer` or `oracle`.
    pub estimator: EstimatorKind,
    /// Adds this times the map's error on the newest sample (target less the map's value
    /// there, per vehicle) to the map: 1 makes the correction cancel what the map missed a
    /// step ago, bias and noise alike, so the position error stops random-walking; 0 is the
    /// paper.
    #[schemars(range(min = 0.0, max = 2.0))]
    pub feedback_gain: f64,
    /// Cth: retrain every this many steps (5, the paper's Table 3; its code retrains every
    /// 20).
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
    /// learned from (widened by what the estimator trusts beyond them: nothing for the
    /// network, `rls.extrapolation_mps` for least squares), at the nearest value in range
    /// outside it: the correction is held at the edge of what was seen, not extrapolated (a
    /// network fitted at cruise says nothing about a hard brake). False: the map as it is
    /// everywhere (the paper).
    pub hold_outside_samples: bool,
    pub net: NetParams,
    pub rls: RlsParams,
    pub observer: ObserverParams,
    pub oracle: OracleParams,
}

impl Default for LearnerParams {
    fn default() -> Self {
        Self {
            output: Output::Residual,
            estimator: EstimatorKind::Net,
            feedback_gain: 0.0,
            retrain_every_steps: 5,
            window: Window::Last,
            window_samples: 400,
            warm_start: false,
            swap_delay_steps: 1,
            residual_bound_mps: 5.0,
            min_samples: 20,
            seed: 1,
            hold_outside_samples: true,
            net: NetParams::default(),
            rls: RlsParams::default(),
            observer: ObserverParams::default(),
            oracle: OracleParams::default(),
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
    /// Every value within the range its schema gives; the observer and the oracle model
    /// the actuator's error, so they take `output: residual` only.
    pub fn validate(&self) -> Result<(), LearnerError> {
        param_schema::check(self)?;
        if matches!(self.estimator, EstimatorKind::Observer | EstimatorKind::Oracle) && self.output != Output::Residual {
            return Err(RangeError {
                key: "estimator".into(),
                value: param_schema::spelled(&self.estimator),
                allowed: format!(
                    "net or rls with output {} (observer and oracle model the actuator's error: output residual)",
                    param_schema::spelled(&self.output)
                ),
            }
            .into());
        }
        Ok(())
    }

    /// Whether a running learner with these parameters takes `next`: valid, and of the same
    /// `output` and `estimator` (the samples and the learned state are of that kind).
    pub fn check_change(&self, next: &LearnerParams) -> Result<(), LearnerError> {
        next.validate()?;
        let fixed = |key: &str, now: String, then: String| -> Result<(), LearnerError> {
            if now == then {
                return Ok(());
            }
            Err(RangeError { key: key.into(), value: now, allowed: format!("{then}, as at start (the samples and what is learned are of that kind)") }.into())
        };
        fixed("output", param_schema::spelled(&next.output), param_schema::spelled(&self.output))?;
        fixed("estimator", param_schema::spelled(&next.estimator), param_schema::spelled(&self.estimator))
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

    /// `x` with each feature moved to the nearest value in the range widened by `margin`,
    /// on the stack: predictions allocate nothing.
    pub fn clamp(&self, x: &[f64], margin: f64) -> Features {
        let mut out = Features::of(x);
        for (v, &(lo, hi)) in out.values.iter_mut().zip(&self.0) {
            *v = v.clamp(lo - margin, hi + margin);
        }
        out
    }
}

/// The most features a sample has (PERL's three).
const MAX_FEATURES: usize = 3;

/// A feature vector held in place ([`FeatureRange::clamp`]).
#[derive(Debug, Clone, Copy)]
pub struct Features {
    values: [f64; MAX_FEATURES],
    len: usize,
}

impl Features {
    pub fn of(x: &[f64]) -> Self {
        debug_assert!(x.len() <= MAX_FEATURES, "{} features", x.len());
        let mut values = [0.0; MAX_FEATURES];
        let len = x.len().min(MAX_FEATURES);
        values[..len].copy_from_slice(&x[..len]);
        Self { values, len }
    }
}

impl std::ops::Deref for Features {
    type Target = [f64];
    fn deref(&self) -> &[f64] {
        &self.values[..self.len]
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
/// error of the command `u + r`, the root of `g(r) = r + e(u + r)`. From the previous step's
/// residual (the new one differs little from it), one fixed-point step `r - g(r)`, then
/// secant steps: the network is piecewise linear in `r`, so a secant within one linear piece
/// lands on its root, and a few evaluations reach the tolerance where the plain fixed-point
/// iteration needs many (it contracts only by |de/dq| per step, and not at all past 1).
/// Where it does not settle (a steep learned error, e.g. around commands the samples barely
/// cover), the root is bracketed on a grid over [-bound, bound] and bisected, the root
/// nearest zero winning; with no root, the grid point with the smallest |g|.
fn cancel_error(mut error: impl FnMut(&[f64]) -> f64, u: f64, speed: f64, last: f64, bound: f64) -> f64 {
    let mut e = |r: f64| error(&[u + r, speed, last]);
    let mut r0 = last.clamp(-bound, bound);
    let mut g0 = r0 + e(r0);
    let mut r1 = (r0 - g0).clamp(-bound, bound);
    for _ in 0..FIXED_POINT_ITERATIONS {
        // A value held at the bound by the clamp is no root.
        if !r1.is_finite() || ((r1 - r0).abs() < FIXED_POINT_TOLERANCE_MPS && r1.abs() < bound) {
            return r1;
        }
        let g1 = r1 + e(r1);
        let slope = (g1 - g0) / (r1 - r0);
        let next = if slope.is_finite() && slope != 0.0 { r1 - g1 / slope } else { r1 - g1 };
        (r0, g0, r1) = (r1, g1, next.clamp(-bound, bound));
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
    /// The step's stamp, and when each vehicle's state was measured [ns].
    stamp_ns: i64,
    measured_ns: Vec<i64>,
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
    /// Each vehicle's newest sample, for `feedback_gain` (none when its last state was
    /// unusable, or without feedback).
    newest: Vec<Option<Sample>>,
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
            newest: Vec::new(),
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
            self.newest.resize(state.vehicles.len(), None);
            let step_ns = state.header.stamp.to_nanos() - prev.stamp_ns;
            for (i, v) in state.vehicles.iter().enumerate() {
                let values = [v.actuator_speed_mps, v.applied_command_mps, prev.speed_mps[i], prev.last_mps[i]];
                // A sample pairs a response with the speed a step before it: over a link
                // that delays states, of the measurements a step apart (1 µs of rounding).
                let paired = (v.measured_ns(&state.header.stamp) - prev.measured_ns[i] - step_ns).abs() <= 1_000;
                if v.stale || !paired || values.iter().any(|x| !x.is_finite()) {
                    self.newest[i] = None;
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
                // Kept only while fed back: no copy per step otherwise.
                self.newest[i] = (self.params.feedback_gain != 0.0).then(|| sample.clone());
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
        if !due {
            return None;
        }
        let window: Vec<Sample> = match self.params.window {
            Window::SinceRetrain => self.samples.iter().rev().take(self.since_retrain).rev().cloned().collect(),
            _ => self.samples.iter().cloned().collect(),
        };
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
            let (range, margin) = (self.params.hold_outside_samples.then_some(&self.range), self.estimator.extrapolation());
            let held = |x: &[f64]| range.map_or_else(|| Features::of(x), |r| r.clamp(x, margin));
            let estimator = &mut self.estimator;
            let counters = &mut self.counters;
            let (gain, newest) = (self.params.feedback_gain, &self.newest);
            physics_mps
                .iter()
                .zip(&state.vehicles)
                .zip(&last)
                .enumerate()
                .map(|(i, ((&u, v), &last))| {
                    // The map's error on the newest sample, fed back.
                    let feedback = match newest.get(i) {
                        Some(Some((x, y))) if gain != 0.0 => estimator.predict(i, &held(x)).map(|p| gain * (y - p)).filter(|f| f.is_finite()).unwrap_or(0.0),
                        _ => 0.0,
                    };
                    let mut map = |x: &[f64]| estimator.predict(i, &held(x)).unwrap_or(f64::NAN) + feedback;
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
        let stamp = &state.header.stamp;
        self.previous = Some(Previous {
            step: state.step,
            stamp_ns: stamp.to_nanos(),
            measured_ns: state.vehicles.iter().map(|v| v.measured_ns(stamp)).collect(),
            speed_mps: state.vehicles.iter().map(|v| v.speed_mps).collect(),
            last_mps: last,
        });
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
        let (learner, state, _) = drive_trace(params, steps, |_, q| actuator(q));
        (learner, state)
    }

    /// As [`drive_actuator`] with an actuator of step k and command q, also returning what
    /// was asked and produced at every step, (u_k, s_k).
    fn drive_trace(params: LearnerParams, steps: u64, mut actuator: impl FnMut(u64, f64) -> f64) -> (ResidualLearner, PlatoonState, Vec<(f64, f64)>) {
        let mut learner = ResidualLearner::new(params).unwrap();
        let mut state = PlatoonState { step: 0, vehicles: vec![VehicleState { id: 1, speed_mps: 20.0, ..Default::default() }], ..Default::default() };
        let mut trace = Vec::new();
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
            v.actuator_speed_mps = actuator(k, q);
            v.speed_mps = 0.8 * v.speed_mps + 0.2 * v.actuator_speed_mps;
            trace.push((u, v.actuator_speed_mps));
        }
        state.step = steps;
        (learner, state, trace)
    }

    fn recursive(estimator: EstimatorKind) -> LearnerParams {
        LearnerParams { estimator, ..LearnerParams::default() }
    }

    #[test]
    fn least_squares_learns_a_quadratic_actuator_and_the_correction_inverts_it() {
        let actuator = |q: f64| q + 0.01 * q * q - 3.0;
        let mut params = recursive(EstimatorKind::Rls);
        params.rls.forgetting = 1.0;
        params.rls.initial_covariance = 1e3;
        let (mut learner, state, trace) = drive_trace(params, 400, |_, q| actuator(q));
        // No retrains: it learns every sample as it comes.
        assert_eq!(learner.counters.retrains, 0);
        assert!(learner.model_version() == 0 && learner.estimator.is_trained());
        // Exact data in its feature space: the last 100 steps produce what was asked.
        for (u, s) in &trace[300..] {
            assert!((s - u).abs() < 5e-3, "asked {u}, produced {s}");
        }
        // Within the commands it saw (15..25 m/s less the correction), and 2 m/s beyond.
        for u in [14.0, 18.0, 21.5] {
            let q = u + learner.residual(&state, &[u]).0[0];
            assert!((actuator(q) - u).abs() < 5e-3, "u {u}: q {q}");
        }
    }

    #[test]
    fn the_observer_filters_the_bias_with_its_gain() {
        // The bias is -3 m/s up to step 50, then -1.
        let mut params = recursive(EstimatorKind::Observer);
        params.observer.gain = 0.25;
        let bias = |k: u64| if k < 50 { -3.0 } else { -1.0 };
        let (_, _, trace) = drive_trace(params, 60, |k, q| q + bias(k));
        // Step 0 has nothing learned; from step 1 the first error is the estimate, exact.
        assert!((trace[0].1 - trace[0].0 + 3.0).abs() < 1e-12);
        assert!(trace[1..50].iter().all(|(u, s)| (s - u).abs() < 1e-9));
        // After the jump the estimate closes (1 - gain)^n of the step n samples later: the
        // sample of step 50 enters at step 51.
        for (n, (u, s)) in trace[51..].iter().enumerate() {
            let estimate = -1.0 - 2.0 * 0.75f64.powi(n as i32 + 1);
            assert!(((s - u) - (-1.0 - estimate)).abs() < 1e-9, "step {}: {}", 51 + n, s - u);
        }
    }

    #[test]
    fn an_exact_map_with_unit_feedback_leaves_only_the_change_of_the_noise() {
        // The oracle's map of 1.1 q - 3 plus noise n_k: with the map's newest error fed back,
        // the speed produced is the one asked plus n_k - n_(k-1), whose sum telescopes (to
        // the fixed point's tolerance).
        let noise = |k: u64| 0.8 * (1.7 * k as f64).sin();
        let mut params = recursive(EstimatorKind::Oracle);
        params.oracle = OracleParams { gain: 1.1, quadratic: 0.0, offset_mps: -3.0, ..Default::default() };
        params.feedback_gain = 1.0;
        let (_, _, trace) = drive_trace(params.clone(), 100, |k, q| 1.1 * q - 3.0 + noise(k));
        for (k, (u, s)) in trace.iter().enumerate().skip(1) {
            let k = k as u64;
            assert!((s - u - (noise(k) - noise(k - 1))).abs() < 1e-5, "step {k}: {}", s - u);
        }
        // Without feedback the noise itself remains.
        params.feedback_gain = 0.0;
        let (_, _, trace) = drive_trace(params, 100, |k, q| 1.1 * q - 3.0 + noise(k));
        assert!(trace.iter().enumerate().skip(1).all(|(k, (u, s))| (s - u - noise(k as u64)).abs() < 1e-5));
    }

    #[test]
    fn the_observer_and_the_oracle_take_the_residual_output_only() {
        for estimator in [EstimatorKind::Observer, EstimatorKind::Oracle] {
            let e = LearnerParams { estimator, output: Output::Command, ..LearnerParams::default() }.validate().unwrap_err().to_string();
            assert!(e.contains("estimator") && e.contains("output residual"), "{e}");
        }
        assert!(LearnerParams { estimator: EstimatorKind::Rls, output: Output::ReferenceCode, ..LearnerParams::default() }.validate().is_ok());
        let running = LearnerParams::default();
        let e = running.check_change(&recursive(EstimatorKind::Rls)).unwrap_err().to_string();
        assert!(e.contains("estimator") && e.contains("net, as at start"), "{e}");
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
