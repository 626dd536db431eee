//! The step arbiter: what a plant applies at each step, decided apart from any I/O.
//!
//! Both plants (the simulator and the robot bridge) and the in-process pipeline run the same
//! policy. Each step the plant publishes its state, calls [`StepArbiter::begin`], offers the
//! commands and residuals it receives ([`StepArbiter::offer_command`],
//! [`StepArbiter::offer_residual`]) and asks [`StepArbiter::poll`] what to do at the current
//! time: wait (until a deadline or the next offer), publish the state again, apply a
//! command, or give up. Time is plain seconds on any monotonic clock the caller keeps, so
//! the policy runs in virtual time as well as in real time.
//!
//! - Lockstep ([`TimingMode::Lockstep`], the simulator): the step waits for its physics
//!   command, then up to `residual.timeout_s` for its residual; the state is published again
//!   every `timing.resend_period_s` while something is missing; without a command within
//!   `timing.command_timeout_s` the run gives up. A learner that missed its timeout is not
//!   waited for again until one of its residuals comes.
//! - Real time ([`TimingMode::RealTime`]): the step is applied as soon as its command (and
//!   residual, or the residual's timeout) is there, at the latest at the step's deadline.
//!   Without a command the last one is held for `timing.command_hold_s`, then every
//!   follower's held command ramps down at `timing.stop_decel_mps2` to a stop.

use param_schema::RangeError;
use platoon_msgs::PlatoonCommand;

use crate::channel::Plan;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Largest speed command or residual taken [m/s]; beyond it a message is refused as corrupt.
pub const MAX_ABS_COMMAND_MPS: f64 = 1e3;

/// A command or residual that does not fit the platoon.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpeedsError {
    #[error("{got} speeds for {expected} followers")]
    Length { got: usize, expected: usize },
    #[error("the speed of vehicle {vehicle} is {value:e}, not a number within ±{MAX_ABS_COMMAND_MPS:e} m/s")]
    Value { vehicle: usize, value: f64 },
    #[error("full_braking has {got} entries for {expected} followers (none, or one each)")]
    FullBraking { got: usize, expected: usize },
    #[error("plan_mps has {len} entries for {followers} followers (none, or the same number for each)")]
    Plan { len: usize, followers: usize },
}

/// Whether `speeds_mps` fits `followers` vehicles: one value each, finite and within
/// ±[`MAX_ABS_COMMAND_MPS`]; anything else is a corrupt message.
pub fn check_speeds(speeds_mps: &[f64], followers: usize) -> Result<(), SpeedsError> {
    if speeds_mps.len() != followers {
        return Err(SpeedsError::Length { got: speeds_mps.len(), expected: followers });
    }
    match speeds_mps.iter().copied().enumerate().find(|(_, v)| v.is_nan() || v.abs() > MAX_ABS_COMMAND_MPS) {
        Some((i, value)) => Err(SpeedsError::Value { vehicle: i + 1, value }),
        None => Ok(()),
    }
}

/// How the plant advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum TimingMode {
    /// Publish state k, wait for the command of step k, then step: deterministic.
    Lockstep,
    /// Step at a fixed rate with the latest command; late commands are counted.
    RealTime,
}

/// How a plant paces the run and what it does when commands stop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct TimingParams {
    /// `lockstep` (deterministic; the simulator only) or `real_time`.
    pub mode: TimingMode,
    /// Lockstep: give up when no command for the current step comes within this. The
    /// default outlasts DDS's participant lease (50 s): a controller held back by a subscriber
    /// killed without leaving answers once DDS drops that subscriber.
    #[schemars(range(max = 3600.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub command_timeout_s: f64,
    /// Lockstep: publish the state of the current step again after this long without a
    /// command, for a controller that joined late.
    #[schemars(range(max = 60.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub resend_period_s: f64,
    /// Subscribers of the state topic to wait for before the first step.
    #[schemars(range(min = 0, max = 100))]
    pub wait_for_subscribers: u32,
    /// Longest wait at start for those subscribers (and the robots).
    #[schemars(range(max = 3600.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub startup_timeout_s: f64,
    /// Real time: without a command, the last one is held this long; then the followers
    /// slow down at `stop_decel_mps2` until commands come again.
    #[schemars(range(max = 60.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub command_hold_s: f64,
    /// Real time: after `command_hold_s` without a command, each follower's held command
    /// ramps down at this rate to 0; all by the same amount, so their differences (and the
    /// trends of the gaps) are kept while the platoon slows.
    #[schemars(range(max = 10.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s^2"))]
    pub stop_decel_mps2: f64,
    /// After the last step, keep running this long so that the last messages (the final
    /// report on `/diagnostics`) are delivered, resent where the network lost them.
    #[schemars(range(min = 0.0, max = 60.0), extend("x-unit" = "s"))]
    pub linger_s: f64,
}

impl Default for TimingParams {
    fn default() -> Self {
        Self {
            mode: TimingMode::Lockstep,
            command_timeout_s: 60.0,
            resend_period_s: 1.0,
            wait_for_subscribers: 1,
            startup_timeout_s: 60.0,
            command_hold_s: 0.5,
            stop_decel_mps2: 2.0,
            linger_s: 0.2,
        }
    }
}

/// The learned residual added to the physics command (PERL, NN).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ResidualParams {
    /// Subscribe to `platoon/residual` and apply `physics + residual`.
    pub enabled: bool,
    /// After the physics command of a step, wait this long for its residual, then apply
    /// the physics command alone and count it (in real time, at the latest at the step's
    /// deadline).
    #[schemars(range(max = 3600.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub timeout_s: f64,
}

impl Default for ResidualParams {
    fn default() -> Self {
        Self { enabled: false, timeout_s: 5.0 }
    }
}

/// What to command `missing_s` after the last command, when none comes: the last command
/// (or, before any, the current speeds) for `hold_s`, then that command ramped down at
/// `decel_mps2` for the time since, not below 0. The ramp starts from the command, not from
/// the measured speed, so it slows the vehicles whatever the actuator's error.
pub fn command_without_controller(t: &TimingParams, missing_s: f64, last: Option<&[f64]>, speeds_mps: &[f64]) -> Vec<f64> {
    let held = last.unwrap_or(speeds_mps);
    let slowing_s = (missing_s - t.command_hold_s).max(0.0);
    held.iter().map(|&c| ramped_down(c, t.stop_decel_mps2, slowing_s)).collect()
}

/// `command_mps` [m/s] ramped down at `decel_mps2` [m/s^2] for `for_s` [s], not below 0: what
/// a vehicle without a current command is told, here and where its plan ran out
/// ([`crate::channel::Order`]).
pub fn ramped_down(command_mps: f64, decel_mps2: f64, for_s: f64) -> f64 {
    (command_mps - decel_mps2 * for_s).max(0.0)
}

/// What is connected when a plant starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Peers {
    pub state_subscribers: usize,
    pub command_publishers: usize,
    pub residual_publishers: usize,
}

/// Whether a plant may take its first step: `timing.wait_for_subscribers` subscribers of
/// the state and, when it waits for any, a command publisher and (with the residual) a
/// residual publisher.
pub fn peers_ready(timing: &TimingParams, residual: &ResidualParams, p: &Peers) -> bool {
    let wanted = timing.wait_for_subscribers as usize;
    p.state_subscribers >= wanted && (wanted == 0 || (p.command_publishers >= 1 && (!residual.enabled || p.residual_publishers >= 1)))
}

/// Why the plant did not start within `timing.startup_timeout_s`.
pub fn startup_failure(timing: &TimingParams, residual: &ResidualParams, p: &Peers) -> String {
    let residual = if residual.enabled { format!(", {} residual publishers", p.residual_publishers) } else { String::new() };
    format!(
        "{} of {} state subscribers, {} command publishers{residual} after {} s (timing.startup_timeout_s)",
        p.state_subscribers, timing.wait_for_subscribers, p.command_publishers, timing.startup_timeout_s
    )
}

/// A refused offer: its message does not fit the platoon.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("rejected {what} for step {step}: {source}")]
pub struct Refused {
    pub what: &'static str,
    pub step: u64,
    pub source: SpeedsError,
}

/// What the plant does now.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// Nothing until `until_s`, or until the next offer.
    Wait { until_s: f64 },
    /// Publish the state of this step again.
    Resend,
    /// Apply this command; then begin the next step.
    Apply(Applied),
    /// No command within `timing.command_timeout_s` (lockstep): the run cannot go on.
    GiveUp(String),
}

/// Where the speeds a step applies come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The physics command of the step (plus its residual when one came).
    Controller,
    /// Real time, no command: the last one held (`timing.command_hold_s`).
    Hold,
    /// Real time, no command for longer: the held command ramped down (`timing.stop_decel_mps2`).
    RampDown,
}

/// The speeds a step applies: `physics + residual`, or, without a command in real time, a
/// held or ramped-down command (no residual).
#[derive(Debug, Clone, PartialEq)]
pub struct Applied {
    pub step: u64,
    pub physics_mps: Vec<f64>,
    pub residual_mps: Option<Vec<f64>>,
    /// The controller's plan, where its command carried one.
    pub plan: Option<Plan>,
    pub source: Source,
}

/// A change worth telling the user, with the severity of a log line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Notice {
    pub warning: bool,
    pub step: u64,
    pub text: String,
}

/// What the arbiter counted over the run (reported on `/diagnostics`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepCounters {
    pub commands_received: u64,
    pub commands_rejected: u64,
    pub commands_other_step: u64,
    pub commands_late: u64,
    pub commands_missing: u64,
    pub commands_applied: u64,
    pub state_resends: u64,
    pub fallback_commands: u64,
    pub residuals_received: u64,
    pub residuals_rejected: u64,
    pub residuals_missing: u64,
    /// Follower-steps whose positive residual was not applied: the MPC braked at its limit.
    pub residuals_capped: u64,
    /// Commands and residuals refused as another publisher's than the node's own
    /// (`node_runtime::writers`).
    pub foreign_messages: u64,
    pub slowing_steps: u64,
    /// Time of each step from its beginning to its command being applied [s].
    pub step_times_s: Vec<f64>,
}

impl StepCounters {
    /// The counters as `/diagnostics` key-value pairs.
    pub fn values(&self) -> Vec<(&'static str, String)> {
        [
            ("commands_received", self.commands_received),
            ("commands_rejected", self.commands_rejected),
            ("commands_other_step", self.commands_other_step),
            ("commands_late", self.commands_late),
            ("commands_missing", self.commands_missing),
            ("commands_applied", self.commands_applied),
            ("state_resends", self.state_resends),
            ("fallback_commands", self.fallback_commands),
            ("residuals_received", self.residuals_received),
            ("residuals_rejected", self.residuals_rejected),
            ("residuals_missing", self.residuals_missing),
            ("residuals_capped", self.residuals_capped),
            ("foreign_messages", self.foreign_messages),
            ("slowing_steps", self.slowing_steps),
        ]
        .into_iter()
        .map(|(k, v)| (k, v.to_string()))
        .collect()
    }

    /// Median, 99th percentile and maximum of the step times [ms], for the final report.
    pub fn step_time_values(&self) -> Vec<(&'static str, String)> {
        if self.step_times_s.is_empty() {
            return Vec::new();
        }
        let mut t = self.step_times_s.clone();
        t.sort_by(f64::total_cmp);
        let at = |q: f64| crate::metrics::percentile(&t, q) * 1e3;
        vec![("step_time_p50_ms", format!("{:.3}", at(0.5))), ("step_time_p99_ms", format!("{:.3}", at(0.99))), ("step_time_max_ms", format!("{:.3}", at(1.0)))]
    }
}

/// The inputs of the current step as they arrive.
#[derive(Debug, Default)]
struct StepInputs {
    physics_mps: Option<Vec<f64>>,
    fallback: bool,
    /// The command's `full_braking` (empty: none).
    full_braking: Vec<bool>,
    command_at_s: f64,
    residual_mps: Option<Vec<f64>>,
    plan: Option<Plan>,
}

/// The step policy of one plant (see the module documentation).
#[derive(Debug)]
pub struct StepArbiter {
    timing: TimingParams,
    residual: ResidualParams,
    followers: usize,
    /// Control period [s]: real time counts the time without a command in periods.
    period_s: f64,
    step: u64,
    started_s: f64,
    last_send_s: f64,
    deadline_s: f64,
    inputs: StepInputs,
    /// Lockstep: whether the learner answers; after a residual misses its timeout, steps go
    /// on with physics alone and without waiting, until a residual shows it is back.
    learner_answers: bool,
    /// A residual message (of any step) came since this was last cleared.
    residual_seen: bool,
    /// Real time: the last command applied, held when none comes.
    latest_mps: Option<Vec<f64>>,
    /// Real time: steps in a row without a command.
    missing: u64,
    notices: Vec<Notice>,
    pub counters: StepCounters,
}

impl StepArbiter {
    /// The policy for `followers` vehicles stepped every `period_s` seconds.
    pub fn new(timing: TimingParams, residual: ResidualParams, followers: usize, period_s: f64) -> Result<Self, RangeError> {
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err(RangeError { key: "dt_s".into(), value: format!("{period_s:?}"), allowed: "a positive number of seconds".into() });
        }
        let learner_answers = residual.enabled;
        Ok(Self {
            timing,
            residual,
            followers,
            period_s,
            step: 0,
            started_s: 0.0,
            last_send_s: 0.0,
            deadline_s: f64::INFINITY,
            inputs: StepInputs::default(),
            learner_answers,
            residual_seen: false,
            latest_mps: None,
            missing: 0,
            notices: Vec::new(),
            counters: StepCounters::default(),
        })
    }

    pub fn timing(&self) -> &TimingParams {
        &self.timing
    }

    /// Step `step` begins: its state was published at `now_s`. In real time it is applied
    /// at `deadline_s` at the latest.
    pub fn begin(&mut self, step: u64, now_s: f64, deadline_s: f64) {
        self.step = step;
        self.started_s = now_s;
        self.last_send_s = now_s;
        self.deadline_s = deadline_s;
        self.inputs = StepInputs::default();
        if self.timing.mode == TimingMode::Lockstep && self.residual.enabled && !self.learner_answers && std::mem::take(&mut self.residual_seen) {
            self.learner_answers = true;
            self.notice(false, "residuals are back: physics plus residual again".into());
        }
    }

    /// The notices since the last call, oldest first.
    pub fn take_notices(&mut self) -> Vec<Notice> {
        std::mem::take(&mut self.notices)
    }

    fn notice(&mut self, warning: bool, text: String) {
        self.notices.push(Notice { warning, step: self.step, text });
    }

    /// A physics command, taken if it is the first sound one of the current step.
    pub fn offer_command(&mut self, command: PlatoonCommand, now_s: f64) -> Result<(), Refused> {
        let plan = Plan::from_msg(&command);
        let PlatoonCommand { step, speed_command_mps: speeds_mps, fallback, full_braking, .. } = command;
        self.counters.commands_received += 1;
        if step < self.step {
            self.counters.commands_late += 1;
        }
        if step != self.step {
            self.counters.commands_other_step += 1;
            return Ok(());
        }
        if self.inputs.physics_mps.is_some() {
            return Ok(());
        }
        let flags = match full_braking.len() {
            0 => Ok(()),
            n if n == self.followers => Ok(()),
            got => Err(SpeedsError::FullBraking { got, expected: self.followers }),
        };
        let plan_ok = plan.as_ref().map_or(Ok(()), |p| p.check(self.followers));
        if let Err(source) = check_speeds(&speeds_mps, self.followers).and(flags).and(plan_ok) {
            self.counters.commands_rejected += 1;
            return Err(Refused { what: "command", step, source });
        }
        self.inputs.physics_mps = Some(speeds_mps);
        self.inputs.plan = plan;
        self.inputs.fallback = fallback;
        self.inputs.full_braking = full_braking;
        self.inputs.command_at_s = now_s;
        Ok(())
    }

    /// A residual for `step`, taken if it is the first sound one of the current step.
    pub fn offer_residual(&mut self, step: u64, speeds_mps: Vec<f64>) -> Result<(), Refused> {
        if !self.residual.enabled {
            return Ok(());
        }
        self.counters.residuals_received += 1;
        self.residual_seen = true;
        if step != self.step || self.inputs.residual_mps.is_some() {
            return Ok(());
        }
        if let Err(source) = check_speeds(&speeds_mps, self.followers) {
            self.counters.residuals_rejected += 1;
            return Err(Refused { what: "residual", step, source });
        }
        self.inputs.residual_mps = Some(speeds_mps);
        Ok(())
    }

    /// A command message that could not be decoded.
    pub fn undecodable_command(&mut self) {
        self.counters.commands_rejected += 1;
    }

    /// A residual message that could not be decoded.
    pub fn undecodable_residual(&mut self) {
        self.counters.residuals_rejected += 1;
    }

    /// What to do at `now_s`; `speeds_mps` are the followers' measured speeds (the command
    /// held before any came, in real time).
    pub fn poll(&mut self, now_s: f64, speeds_mps: &[f64]) -> Decision {
        match self.timing.mode {
            TimingMode::Lockstep => self.poll_lockstep(now_s),
            TimingMode::RealTime => self.poll_real_time(now_s, speeds_mps),
        }
    }

    fn poll_lockstep(&mut self, now_s: f64) -> Decision {
        let resend_at = self.last_send_s + self.timing.resend_period_s;
        if self.inputs.physics_mps.is_some() {
            let residual_due = self.inputs.command_at_s + self.residual.timeout_s;
            let waited = !self.learner_answers || self.inputs.residual_mps.is_some() || now_s >= residual_due;
            if waited {
                if self.learner_answers && self.inputs.residual_mps.is_none() {
                    self.learner_answers = false;
                    self.residual_seen = false;
                    let text = format!(
                        "no residual within {:.2} s (residual.timeout_s): physics commands alone until the learner answers again",
                        self.residual.timeout_s
                    );
                    self.notice(true, text);
                }
                return Decision::Apply(self.apply(now_s, Source::Controller));
            }
            if now_s >= resend_at {
                return self.resend(now_s);
            }
            return Decision::Wait { until_s: residual_due.min(resend_at) };
        }
        if now_s - self.started_s >= self.timing.command_timeout_s {
            return Decision::GiveUp(format!(
                "no valid command for step {} within {:.1} s (timing.command_timeout_s)",
                self.step, self.timing.command_timeout_s
            ));
        }
        if now_s >= resend_at {
            return self.resend(now_s);
        }
        Decision::Wait { until_s: resend_at.min(self.started_s + self.timing.command_timeout_s) }
    }

    fn resend(&mut self, now_s: f64) -> Decision {
        self.counters.state_resends += 1;
        self.last_send_s = now_s;
        Decision::Resend
    }

    fn poll_real_time(&mut self, now_s: f64, speeds_mps: &[f64]) -> Decision {
        if self.inputs.physics_mps.is_some() {
            let residual_due = (self.inputs.command_at_s + self.residual.timeout_s).min(self.deadline_s);
            if !self.residual.enabled || self.inputs.residual_mps.is_some() || now_s >= residual_due {
                if self.missing > 0 {
                    let text = format!("commands are back after {} steps without one", self.missing);
                    self.notice(false, text);
                }
                self.missing = 0;
                self.latest_mps.clone_from(&self.inputs.physics_mps);
                return Decision::Apply(self.apply(now_s, Source::Controller));
            }
            return Decision::Wait { until_s: residual_due };
        }
        if now_s < self.deadline_s {
            return Decision::Wait { until_s: self.deadline_s };
        }
        self.counters.commands_missing += 1;
        self.missing += 1;
        let missing_s = self.missing as f64 * self.period_s;
        let hold_s = self.timing.command_hold_s;
        let command = command_without_controller(&self.timing, missing_s, self.latest_mps.as_deref(), speeds_mps);
        if self.missing == 1 {
            self.notice(true, format!("no command: holding the last one for {hold_s} s (timing.command_hold_s)"));
        }
        let source = if missing_s > hold_s { Source::RampDown } else { Source::Hold };
        if source == Source::RampDown {
            self.counters.slowing_steps += 1;
            if (self.missing - 1) as f64 * self.period_s <= hold_s {
                let text = format!(
                    "no command for {missing_s:.2} s: ramping every follower's command down at {} m/s^2 (timing.stop_decel_mps2)",
                    self.timing.stop_decel_mps2
                );
                self.notice(true, text);
            }
        }
        // Not `latest`: a returning controller's first command replaces this one. A residual
        // belongs to a physics command, so none goes with this one.
        self.inputs = StepInputs { physics_mps: Some(command), ..StepInputs::default() };
        Decision::Apply(self.apply(now_s, source))
    }

    /// Takes the step's inputs as applied, counting what was missing.
    fn apply(&mut self, now_s: f64, source: Source) -> Applied {
        let inputs = std::mem::take(&mut self.inputs);
        if self.residual.enabled && inputs.residual_mps.is_none() {
            self.counters.residuals_missing += 1;
        }
        self.counters.fallback_commands += u64::from(inputs.fallback);
        self.counters.commands_applied += u64::from(source == Source::Controller);
        self.counters.step_times_s.push(now_s - self.started_s);
        let mut residual_mps = inputs.residual_mps;
        // Where the MPC brakes at its limit, a learned correction may deepen the braking,
        // never weaken it: the network of the NN baseline, trained on a few steps, otherwise
        // kept followers from stopping behind a leader braking at a_min (tests/safety.rs).
        for (r, &braking) in residual_mps.iter_mut().flatten().zip(&inputs.full_braking) {
            if braking && *r > 0.0 {
                *r = 0.0;
                self.counters.residuals_capped += 1;
            }
        }
        Applied { step: self.step, physics_mps: inputs.physics_mps.expect("a command to apply"), residual_mps, plan: inputs.plan, source }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arbiter(mode: TimingMode, residual: bool) -> StepArbiter {
        let timing = TimingParams { mode, command_hold_s: 0.5, stop_decel_mps2: 2.0, resend_period_s: 1.0, command_timeout_s: 30.0, ..Default::default() };
        StepArbiter::new(timing, ResidualParams { enabled: residual, timeout_s: 0.2 }, 2, 0.1).unwrap()
    }

    fn command(step: u64, speeds_mps: Vec<f64>, fallback: bool) -> PlatoonCommand {
        PlatoonCommand { step, speed_command_mps: speeds_mps, fallback, ..Default::default() }
    }

    fn applied(d: Decision) -> Applied {
        match d {
            Decision::Apply(a) => a,
            other => panic!("expected Apply, got {other:?}"),
        }
    }

    #[test]
    fn without_a_controller_the_last_command_is_held_then_ramped_down_to_a_stop() {
        let t = TimingParams { command_hold_s: 0.5, stop_decel_mps2: 2.0, ..Default::default() };
        let (last, speeds) = ([21.0, 19.0, 1.0], [20.0, 18.0, 0.1]);
        assert_eq!(command_without_controller(&t, 0.1, Some(&last), &speeds), last.to_vec());
        assert_eq!(command_without_controller(&t, 0.5, None, &speeds), speeds.to_vec());
        // 2 m/s^2 for the 0.25 s past the hold, from the held command, never backwards.
        let slow = command_without_controller(&t, 0.75, Some(&last), &speeds);
        assert_eq!(slow, vec![20.5, 18.5, 0.5]);
        assert_eq!(command_without_controller(&t, 20.0, Some(&last), &speeds), vec![0.0; 3]);
    }

    #[test]
    fn lockstep_waits_for_the_command_then_the_residual_resends_and_gives_up() {
        let mut a = arbiter(TimingMode::Lockstep, true);
        a.begin(0, 0.0, f64::INFINITY);
        assert_eq!(a.poll(0.0, &[]), Decision::Wait { until_s: 1.0 });
        assert_eq!(a.poll(1.0, &[]), Decision::Resend);
        // A command of another step is counted, not taken; a corrupt one is refused.
        a.offer_command(command(1, vec![20.0, 20.0], false), 1.1).unwrap();
        let refused = a.offer_command(command(0, vec![20.0, f64::NAN], false), 1.1).unwrap_err();
        assert_eq!(refused.to_string(), "rejected command for step 0: the speed of vehicle 2 is NaN, not a number within ±1e3 m/s");
        a.offer_command(command(0, vec![20.0, 21.0], true), 1.2).unwrap();
        // Up to residual.timeout_s for the residual.
        assert_eq!(a.poll(1.3, &[]), Decision::Wait { until_s: 1.2 + 0.2 });
        a.offer_residual(0, vec![0.5, -0.5]).unwrap();
        let step = applied(a.poll(1.3, &[]));
        assert_eq!((step.physics_mps, step.residual_mps), (vec![20.0, 21.0], Some(vec![0.5, -0.5])));
        let c = &a.counters;
        assert_eq!((c.commands_received, c.commands_other_step, c.commands_rejected, c.state_resends, c.fallback_commands), (3, 1, 1, 1, 1));
        // No command at all: the run gives up after command_timeout_s.
        a.begin(1, 2.0, f64::INFINITY);
        assert!(matches!(a.poll(32.0, &[]), Decision::GiveUp(t) if t.contains("timing.command_timeout_s")));
    }

    #[test]
    fn where_the_mpc_brakes_at_its_limit_only_a_residual_that_lowers_the_command_is_applied() {
        let mut a = arbiter(TimingMode::Lockstep, true);
        let braking = |step, flags: Vec<bool>| PlatoonCommand { full_braking: flags, ..command(step, vec![12.0, 13.0], false) };
        for (step, flags, residual, expected) in [
            (0, vec![true, false], [2.0, 2.0], [0.0, 2.0]),
            (1, vec![true, true], [-1.5, 0.5], [-1.5, 0.0]),
            // None given: nothing is held back.
            (2, vec![], [2.0, 2.0], [2.0, 2.0]),
        ] {
            a.begin(step, 0.0, f64::INFINITY);
            a.offer_command(braking(step, flags), 0.0).unwrap();
            a.offer_residual(step, residual.to_vec()).unwrap();
            let applied = applied(a.poll(0.0, &[]));
            assert_eq!((applied.physics_mps, applied.residual_mps), (vec![12.0, 13.0], Some(expected.to_vec())));
        }
        assert_eq!(a.counters.residuals_capped, 2);
        // Flags that do not fit the platoon make the command corrupt.
        a.begin(3, 0.0, f64::INFINITY);
        let refused = a.offer_command(braking(3, vec![true]), 0.0).unwrap_err();
        assert_eq!(refused.to_string(), "rejected command for step 3: full_braking has 1 entries for 2 followers (none, or one each)");
    }

    #[test]
    fn lockstep_stops_waiting_for_a_silent_learner_until_it_answers_again() {
        let mut a = arbiter(TimingMode::Lockstep, true);
        a.begin(0, 0.0, f64::INFINITY);
        a.offer_command(command(0, vec![20.0, 20.0], false), 0.0).unwrap();
        assert!(matches!(a.poll(0.1, &[]), Decision::Wait { .. }));
        assert_eq!(applied(a.poll(0.2, &[])).residual_mps, None);
        assert!(a.take_notices()[0].text.contains("no residual within 0.20 s"));
        // The next step goes on without waiting.
        a.begin(1, 0.3, f64::INFINITY);
        a.offer_command(command(1, vec![20.0, 20.0], false), 0.3).unwrap();
        assert_eq!(applied(a.poll(0.3, &[])).residual_mps, None);
        // A residual of any step shows the learner is back: the step after waits again.
        a.offer_residual(1, vec![0.0, 0.0]).unwrap();
        a.begin(2, 0.4, f64::INFINITY);
        assert_eq!(a.take_notices()[0].text, "residuals are back: physics plus residual again");
        a.offer_command(command(2, vec![20.0, 20.0], false), 0.4).unwrap();
        assert!(matches!(a.poll(0.4, &[]), Decision::Wait { .. }));
        assert_eq!(a.counters.residuals_missing, 2);
    }

    #[test]
    fn real_time_holds_the_last_command_then_ramps_it_down_and_takes_a_returning_one() {
        let mut a = arbiter(TimingMode::RealTime, false);
        a.begin(0, 0.0, 0.1);
        a.offer_command(command(0, vec![10.0, 8.0], false), 0.01).unwrap();
        assert_eq!(applied(a.poll(0.01, &[9.0, 9.0])).physics_mps, vec![10.0, 8.0]);
        // Held for 0.5 s (5 periods), then 2 m/s^2, that is 0.2 m/s per period.
        let mut commands = Vec::new();
        let mut sources = Vec::new();
        for k in 1..=8u64 {
            let t = k as f64 * 0.1;
            a.begin(k, t, t + 0.1);
            assert_eq!(a.poll(t, &[9.0, 9.0]), Decision::Wait { until_s: t + 0.1 });
            let step = applied(a.poll(t + 0.1, &[9.0, 9.0]));
            assert!(step.residual_mps.is_none());
            commands.push(step.physics_mps[0]);
            sources.push(step.source);
        }
        let want = [10.0, 10.0, 10.0, 10.0, 10.0, 9.8, 9.6, 9.4];
        assert!(commands.iter().zip(want).all(|(c, w)| (c - w).abs() < 1e-9), "{commands:?}");
        assert_eq!(sources, [[Source::Hold; 5].as_slice(), &[Source::RampDown; 3]].concat());
        assert_eq!((a.counters.commands_missing, a.counters.slowing_steps, a.counters.commands_applied), (8, 3, 1));
        let notices = a.take_notices();
        assert_eq!(notices.len(), 2, "{notices:?}");
        a.begin(9, 0.9, 1.0);
        a.offer_command(command(9, vec![7.0, 7.0], false), 0.95).unwrap();
        assert_eq!(applied(a.poll(0.95, &[9.0, 9.0])).physics_mps, vec![7.0, 7.0]);
        assert_eq!(a.take_notices()[0].text, "commands are back after 8 steps without one");
    }

    #[test]
    fn real_time_waits_for_the_residual_until_its_timeout_or_the_deadline() {
        let mut a = arbiter(TimingMode::RealTime, true);
        a.begin(0, 0.0, 0.1);
        a.offer_command(command(0, vec![10.0, 8.0], false), 0.05).unwrap();
        // The timeout (0.25 s) is past the deadline: the deadline decides.
        assert_eq!(a.poll(0.05, &[]), Decision::Wait { until_s: 0.1 });
        let step = applied(a.poll(0.1, &[]));
        assert_eq!(step.residual_mps, None);
        assert_eq!(a.counters.residuals_missing, 1);
    }

    #[test]
    fn the_plant_starts_once_its_peers_are_there() {
        let t = TimingParams { wait_for_subscribers: 2, ..Default::default() };
        let (on, off) = (ResidualParams { enabled: true, ..Default::default() }, ResidualParams::default());
        let p = Peers { state_subscribers: 2, command_publishers: 1, residual_publishers: 0 };
        assert!(peers_ready(&t, &off, &p));
        assert!(!peers_ready(&t, &on, &p));
        assert!(!peers_ready(&t, &off, &Peers { state_subscribers: 1, ..p }));
        assert!(peers_ready(
            &TimingParams { wait_for_subscribers: 0, ..t.clone() },
            &on,
            &Peers { state_subscribers: 0, command_publishers: 0, residual_publishers: 0 }
        ));
        assert_eq!(startup_failure(&t, &on, &p), "2 of 2 state subscribers, 1 command publishers, 0 residual publishers after 60 s (timing.startup_timeout_s)");
    }
}
