//! The last stage of what a plant applies: a braking rule that no controller, residual or
//! parameter can switch off. The plant runs it on every command it applies, after the step
//! arbiter chose that command, so whatever sent it (an MPC with odd weights, a learned
//! residual, a node started by hand) it holds.
//!
//! For each follower, front to back, the applied command is checked against what it leads
//! to: the follower takes the command (until it surely arrived, the faster of it and the one
//! before) until the next one may arrive, and brakes as hard as the vehicle can
//! (`max_decel_mps2`) after, a command a period, through its lag ([`Lag`]: equation (1) as
//! the simulated plant moves, or a first-order lag as a robot's motors answer). The vehicle
//! ahead keeps its measured deceleration until it stops; a follower ahead, its deceleration
//! under the command it was just given (equation (1)), or it slows at once to that command
//! and may then stop at once (first order). The actuator is taken to keep the
//! error it showed last (applied command against measured actuator speed). Where the
//! smallest gap of that future falls below `gap_min_m`, the command is lowered to the
//! largest that keeps it (or, where none does, to full braking): counted, and said once.

use param_schema::RangeError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::vehicle::VehicleKinematics;

/// Parameters of the braking rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyParams {
    /// The gap to the vehicle ahead that the braking rule keeps (position difference).
    #[schemars(range(min = 0.01, max = 1000.0), extend("x-unit" = "m"))]
    pub gap_min_m: f64,
    /// The hardest braking the vehicles can do: the rule brakes up to it, never beyond.
    #[schemars(range(min = 1.0, max = 15.0), extend("x-unit" = "m/s^2"))]
    pub max_decel_mps2: f64,
}

impl Default for SafetyParams {
    fn default() -> Self {
        Self { gap_min_m: 2.0, max_decel_mps2: 8.0 }
    }
}

/// How a follower's speed answers its actuator, as the rule predicts it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Lag {
    /// Equation (1) stepped at the control period, as `sim_node`'s plant moves: the
    /// acceleration is a state, and a command moves the vehicle from the step after next;
    /// brakes stop it, they do not back it up ([`VehicleKinematics::braked_step`]).
    Equation1 { tau_s: f64 },
    /// A first-order lag in continuous time, `dv/dt = (s - v) / tau`, as a robot's motors
    /// answer a new duty: a command moves the vehicle at once. The rule steps it exactly,
    /// in steps of at most tau/4 (and at most 64 a period), braking with the limit as
    /// the mean deceleration of each period; a vehicle under it stops, never
    /// reverses. A tau below the vehicle's true one makes the rule safer, one above it less
    /// safe (a vehicle ahead is taken without its lag, see `Ahead::Commanded`). The actuator error, which changes with the speed (a robot's motors against
    /// equation (29)), is taken as seen or none, whichever is worse: at least none in the
    /// follower's own future, at most none where it is the vehicle ahead.
    FirstOrder { tau_s: f64 },
}

/// The most steps of a first-order lag per period.
const MAX_STEPS_PER_PERIOD: usize = 64;

impl Lag {
    fn tau_s(&self) -> f64 {
        match *self {
            Lag::Equation1 { tau_s } | Lag::FirstOrder { tau_s } => tau_s,
        }
    }

    /// Steps of the rule's prediction in a period of `period_s`.
    fn steps_per_period(&self, period_s: f64) -> usize {
        match *self {
            Lag::Equation1 { .. } => 1,
            Lag::FirstOrder { tau_s } => ((4.0 * period_s / tau_s).ceil() as usize).clamp(1, MAX_STEPS_PER_PERIOD),
        }
    }

    /// `k` after `h_s` with the actuator at `actuator_mps`.
    pub fn advance(&self, k: &VehicleKinematics, actuator_mps: f64, h_s: f64) -> VehicleKinematics {
        match *self {
            Lag::Equation1 { tau_s } => k.braked_step(actuator_mps, h_s, tau_s, f64::INFINITY).0,
            Lag::FirstOrder { tau_s } => first_order_advance(k, actuator_mps, h_s, tau_s),
        }
    }

    /// The actuator speed [m/s] that brakes a vehicle `now` as hard as the limit allows
    /// over a period of `period_s`, without reversing (the target may lie below 0: the lag
    /// brakes towards it). Equation (1): the acceleration of the next step,
    /// `a' = (dt/tau)(s - v)`, is `-max_decel_mps2`, also where that stops the vehicle
    /// within the step: the brakes then hold it (a target of a standstill would leave a
    /// standing vehicle to its actuator's noise, which moves it forward, never back).
    /// First order: the period's mean deceleration is the limit, or what stops it.
    fn full_braking_actuator_mps(&self, p: &SafetyParams, now: &VehicleKinematics, period_s: f64) -> f64 {
        match *self {
            Lag::Equation1 { tau_s } => now.speed_mps - p.max_decel_mps2 * tau_s / period_s,
            Lag::FirstOrder { tau_s } => first_order_full_braking_mps(p, now, period_s, tau_s),
        }
    }
}

// The first-order lag's steps apart, and not inlined: inlined, its `exp` is computed on
// every step of equation (1) as well (LLVM speculates it out of the match), which made
// the simulated plant's rule 4 times slower.

#[inline(never)]
fn first_order_advance(k: &VehicleKinematics, actuator_mps: f64, h_s: f64, tau_s: f64) -> VehicleKinematics {
    let e = (-h_s / tau_s).exp();
    let speed = actuator_mps + (k.speed_mps - actuator_mps) * e;
    if actuator_mps < 0.0 && speed < 0.0 {
        // Stops within the step, at t0 = tau ln((v - s) / -s), after s t0 + tau v.
        let v = k.speed_mps.max(0.0);
        let t0 = tau_s * ((v - actuator_mps) / -actuator_mps).ln();
        return VehicleKinematics { position_m: k.position_m + actuator_mps * t0 + tau_s * v, speed_mps: 0.0, acceleration_mps2: 0.0 };
    }
    VehicleKinematics {
        position_m: k.position_m + actuator_mps * h_s + (k.speed_mps - actuator_mps) * tau_s * (1.0 - e),
        speed_mps: speed,
        acceleration_mps2: (actuator_mps - speed) / tau_s,
    }
}

#[inline(never)]
fn first_order_full_braking_mps(p: &SafetyParams, now: &VehicleKinematics, period_s: f64, tau_s: f64) -> f64 {
    let e = (-period_s / tau_s).exp();
    let lost = (p.max_decel_mps2 * period_s).min(now.speed_mps.max(0.0));
    now.speed_mps - lost / (1.0 - e)
}

/// The vehicle ahead of a follower as the rule predicts it.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Ahead {
    /// It keeps `decel_mps2` (none where it accelerates) until it stops: the leader, a
    /// follower of equation (1).
    Keeping { now: VehicleKinematics, decel_mps2: f64 },
    /// A first-order follower, taken at whichever of its lag's answers is worse for the
    /// follower behind: at once at the slower of its speed and its command (until that
    /// surely arrived, the slower of it and the one before, [m/s]), never faster, while
    /// the command holds; then it may stop at once (its next command may be a stop, which a
    /// robot's motors carry out within a few milliseconds, far harder than the rule brakes).
    Commanded { now: VehicleKinematics, arriving_mps: f64, holding_mps: f64 },
}

impl Ahead {
    fn now(&self) -> VehicleKinematics {
        match *self {
            Ahead::Keeping { now, .. } | Ahead::Commanded { now, .. } => now,
        }
    }
}

/// The vehicle ahead of the first follower, as the rule takes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Leader {
    /// It keeps its deceleration (none where it accelerates) until it stops: the leader's
    /// reference, a vehicle of equation (1).
    Keeping(VehicleKinematics),
    /// A robot whose command of this period is not decided yet (the last robot, a lap
    /// ahead of the first on the ring): it may stop at once, as a Zumo told to stop does.
    MayStopAtOnce(VehicleKinematics),
}

impl From<VehicleKinematics> for Leader {
    fn from(now: VehicleKinematics) -> Self {
        Leader::Keeping(now)
    }
}

/// One follower as the rule sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Follower {
    pub now: VehicleKinematics,
    pub lag: Lag,
    /// The actuator speed minus the command of the last step [m/s]: the error taken to hold.
    pub actuator_error_mps: f64,
    /// The actuator speed under the command of the last step [m/s]: it acts until the new
    /// command arrives.
    pub previous_actuator_mps: f64,
}

impl Follower {
    /// The error taken to hold in the follower's own future, and where it is the vehicle
    /// ahead [m/s].
    fn errors_mps(&self) -> (f64, f64) {
        let e = self.actuator_error_mps;
        match self.lag {
            Lag::Equation1 { .. } => (e, e),
            Lag::FirstOrder { .. } => (e.max(0.0), e.min(0.0)),
        }
    }

    /// This follower, given `actuator_mps` for a period of `period_s`, as the vehicle ahead
    /// of the next. Equation (1): it keeps the harder of its deceleration now and the next
    /// step's. First order: it slows at once to its command, never speeds up, while that
    /// acts, and then may stop at once.
    fn ahead(&self, actuator_mps: f64, period_s: f64) -> Ahead {
        let now = self.now;
        match self.lag {
            Lag::Equation1 { .. } => {
                let next = self.lag.advance(&now, actuator_mps, period_s);
                Ahead::Keeping { now, decel_mps2: now.acceleration_mps2.min(next.acceleration_mps2) }
            }
            Lag::FirstOrder { .. } => Ahead::Commanded { now, arriving_mps: actuator_mps.min(self.previous_actuator_mps), holding_mps: actuator_mps },
        }
    }
}

/// The longest future the rule looks at [steps], whatever the speed and the step.
const HORIZON_STEPS: usize = 100_000;

/// Steps of the bisection for the largest safe command: 2^-50 of the interval.
const BISECTION_STEPS: usize = 50;

/// The rule with what it did.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyLayer {
    params: SafetyParams,
    /// Follower-steps whose command the rule lowered.
    pub interventions: u64,
    /// Per follower, whether the last [`SafetyLayer::limit`] lowered its command.
    lowered: Vec<bool>,
}

impl SafetyLayer {
    pub fn new(params: SafetyParams) -> Result<Self, RangeError> {
        param_schema::check(&params)?;
        Ok(Self { params, interventions: 0, lowered: Vec::new() })
    }

    pub fn params(&self) -> &SafetyParams {
        &self.params
    }

    /// Per follower, whether the last [`SafetyLayer::limit`] lowered its command.
    pub fn lowered(&self) -> &[bool] {
        &self.lowered
    }

    /// The smallest gap of `follower` to the vehicle `ahead` under `plan`, given actuator
    /// speed `actuator_mps` from when the command arrives, and full braking after.
    fn smallest_gap(&self, follower: &Follower, actuator_mps: f64, ahead: &Ahead, plan: &Plan) -> f64 {
        let (mut f, mut a) = (follower.now, ahead.now());
        let mut smallest = a.position_m - f.position_m;
        let (n, d) = (plan.period_steps, plan.delay_steps);
        // The follower: the faster of the command and the one before until the command surely
        // arrived, the command until the next one surely arrived, then full braking. The
        // vehicle ahead (commanded): the slower until its command surely arrived, the
        // command until its next one may arrive, then stopped where it is.
        let arriving = actuator_mps.max(follower.previous_actuator_mps);
        // The follower's braking commands are given every period from the first on, from
        // its state then, and act once they arrive.
        let (mut acting, mut pending) = (actuator_mps, None);
        // The next step a command is given at, and the next a braking command surely arrived by.
        let (mut next_send, mut next_arrival) = (n, n + d);
        for k in 1..=plan.steps {
            f = follower.lag.advance(&f, if k <= d { arriving } else { acting }, plan.h_s);
            a = match *ahead {
                Ahead::Keeping { decel_mps2, .. } => ahead_step(a, decel_mps2, plan.h_s),
                Ahead::Commanded { arriving_mps, holding_mps, .. } if k <= n => {
                    let speed_mps = a.speed_mps.min(if k <= d { arriving_mps } else { holding_mps }).max(0.0);
                    VehicleKinematics { position_m: a.position_m + speed_mps * plan.h_s, speed_mps, acceleration_mps2: 0.0 }
                }
                Ahead::Commanded { .. } => VehicleKinematics { speed_mps: 0.0, acceleration_mps2: 0.0, ..a },
            };
            smallest = smallest.min(a.position_m - f.position_m);
            // A vehicle ahead that keeps its deceleration: once the follower brakes at the
            // limit, no faster than the vehicle ahead, which brakes no harder, the gap only
            // grows. Stopped, it stays.
            let arrival = k == next_arrival;
            if arrival {
                next_arrival += n;
            }
            let parting = match ahead {
                Ahead::Keeping { .. } => arrival && k > n + d && f.speed_mps <= a.speed_mps && a.acceleration_mps2 >= -self.params.max_decel_mps2,
                Ahead::Commanded { .. } => false,
            };
            if parting || (f.speed_mps <= 0.0 && f.acceleration_mps2 <= 0.0) {
                break;
            }
            if k == next_send {
                next_send += n;
                pending = Some((k + d, follower.lag.full_braking_actuator_mps(&self.params, &f, plan.period_s)));
            }
            if let Some((arrives, u)) = pending {
                if k >= arrives {
                    (acting, pending) = (u, None);
                }
            }
        }
        smallest
    }

    /// How the rule steps the future of `follower`: until it has stopped under full braking
    /// through the lag, with room to spare.
    fn plan(&self, follower: &Follower, timing: Timing) -> Plan {
        let period_steps = follower.lag.steps_per_period(timing.period_s);
        let h_s = timing.period_s / period_steps as f64;
        let delay_steps = (timing.delay_s / h_s).ceil() as usize;
        let stop_s = follower.now.speed_mps.max(0.0) / self.params.max_decel_mps2 + 4.0 * follower.lag.tau_s() + 2.0 * timing.period_s + timing.delay_s;
        let steps = ((stop_s / h_s).ceil() as usize + 2).min(HORIZON_STEPS);
        Plan { h_s, period_s: timing.period_s, period_steps, delay_steps, steps }
    }

    /// The commands [m/s] the plant applies instead of `commands_mps`, as `timing` says they
    /// act (equation (1): at once, for the control period): each kept where it keeps the
    /// gap, else lowered. `leader` is the vehicle ahead of the first follower.
    pub fn limit(&mut self, commands_mps: &[f64], leader: impl Into<Leader>, followers: &[Follower], timing: Timing) -> Vec<f64> {
        let mut out = Vec::with_capacity(commands_mps.len());
        self.lowered.clear();
        let mut ahead = match leader.into() {
            Leader::Keeping(now) => Ahead::Keeping { now, decel_mps2: now.acceleration_mps2 },
            // Standing from now on: the worst its next command can do.
            Leader::MayStopAtOnce(now) => Ahead::Commanded { now, arriving_mps: 0.0, holding_mps: 0.0 },
        };
        for (follower, &command) in followers.iter().zip(commands_mps) {
            let plan = self.plan(follower, timing);
            let (error, error_ahead) = follower.errors_mps();
            let gap_for = |c: f64| self.smallest_gap(follower, c + error, &ahead, &plan);
            let mut applied = command;
            let lowered = gap_for(command) < self.params.gap_min_m;
            if lowered {
                // The hardest braking the rule commands: at the limit over the period.
                let full = (follower.lag.full_braking_actuator_mps(&self.params, &follower.now, timing.period_s) - error).min(command);
                applied = if gap_for(full) < self.params.gap_min_m {
                    full
                } else {
                    // The gap falls as the command grows: the largest command that keeps it.
                    let (mut safe, mut unsafe_) = (full, command);
                    for _ in 0..BISECTION_STEPS {
                        let mid = 0.5 * (safe + unsafe_);
                        if gap_for(mid) >= self.params.gap_min_m {
                            safe = mid;
                        } else {
                            unsafe_ = mid;
                        }
                    }
                    safe
                };
                self.interventions += 1;
            }
            self.lowered.push(lowered);
            out.push(applied);
            // The next follower's vehicle ahead: this one, decelerating as its command will
            // make it.
            ahead = follower.ahead(applied + error_ahead, timing.period_s);
        }
        out
    }
}

/// When the commands the rule checks act.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// The longest until the next commands are given [s]: the control period.
    pub period_s: f64,
    /// The longest a command takes to arrive [s]; the one before acts until it does. The
    /// simulated plant: none (its lag is equation (1)'s).
    pub delay_s: f64,
}

/// How the rule steps one follower's future.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Plan {
    /// Step [s].
    h_s: f64,
    period_s: f64,
    /// Steps of a period, and of the delay (rounded up).
    period_steps: usize,
    delay_steps: usize,
    /// Steps looked at, at most.
    steps: usize,
}

/// A step of a vehicle that keeps the deceleration `decel_mps2` (none when it accelerates)
/// until it stops.
fn ahead_step(k: VehicleKinematics, decel_mps2: f64, dt_s: f64) -> VehicleKinematics {
    let a = decel_mps2.min(0.0);
    let v = (k.speed_mps + a * dt_s).max(0.0);
    // Stops within the step: the distance to the stop, no further.
    let moved = if k.speed_mps + a * dt_s < 0.0 { k.speed_mps * k.speed_mps / (-2.0 * a) } else { (k.speed_mps + v) / 2.0 * dt_s };
    VehicleKinematics { position_m: k.position_m + moved.max(0.0), speed_mps: v, acceleration_mps2: if v > 0.0 { a } else { 0.0 } }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(position_m: f64, speed_mps: f64) -> VehicleKinematics {
        VehicleKinematics { position_m, speed_mps, acceleration_mps2: 0.0 }
    }

    /// A command of the simulated plant: at once, for 0.1 s.
    const PERIOD: Timing = Timing { period_s: 0.1, delay_s: 0.0 };

    fn follower(position_m: f64, speed_mps: f64) -> Follower {
        Follower { now: at(position_m, speed_mps), lag: Lag::Equation1 { tau_s: 0.5 }, actuator_error_mps: 0.0, previous_actuator_mps: speed_mps }
    }

    #[test]
    fn a_command_that_keeps_the_gap_is_applied_unchanged() {
        let mut layer = SafetyLayer::new(SafetyParams::default()).unwrap();
        // 30 m behind a leader at the same speed, commanded to hold it.
        let out = layer.limit(&[20.0], at(30.0, 20.0), &[follower(0.0, 20.0)], PERIOD);
        assert_eq!(out, [20.0]);
        assert_eq!(layer.interventions, 0);
        assert_eq!(layer.lowered(), [false]);
    }

    #[test]
    fn a_follower_closing_on_a_stopped_vehicle_is_braked_in_time_and_no_harder_than_the_limit() {
        // A stopped vehicle 60 m ahead, the follower at 20 m/s commanded to keep its speed.
        // Stepped in the plant with the rule each step, it stops before the gap falls below
        // the minimum, and never decelerates beyond the limit (within the lag's one-step
        // response).
        let p = SafetyParams::default();
        let mut layer = SafetyLayer::new(p).unwrap();
        let (dt, tau) = (0.1, 0.5);
        let mut f = at(0.0, 20.0);
        let (mut smallest, mut lowered) = (f64::INFINITY, 0);
        for _ in 0..400 {
            let view = Follower { now: f, lag: Lag::Equation1 { tau_s: tau }, actuator_error_mps: 0.0, previous_actuator_mps: f.speed_mps };
            let u = layer.limit(&[20.0], at(60.0, 0.0), &[view], Timing { period_s: dt, delay_s: 0.0 })[0];
            assert_eq!(layer.lowered(), [u < 20.0]);
            lowered += u64::from(layer.lowered()[0]);
            f = view.lag.advance(&f, u, dt);
            smallest = smallest.min(60.0 - f.position_m);
            assert!(f.acceleration_mps2 >= -p.max_decel_mps2 - 1e-9, "{f:?}");
        }
        assert!(smallest >= p.gap_min_m - 1e-6 && smallest < p.gap_min_m + 1.0, "smallest gap {smallest}");
        // Held at the gap by braking commands against the command to go on: stopped, not
        // reversing.
        assert!(f.speed_mps.abs() < 1e-6, "{f:?}");
        assert!(layer.interventions > 0);
        assert_eq!(layer.interventions, lowered);
    }

    #[test]
    fn an_actuator_that_lags_behind_its_command_is_accounted_for() {
        // The same closing, but the actuator gives 3 m/s more than commanded: the rule,
        // which takes the error it last saw to hold, lowers the command by as much.
        let p = SafetyParams::default();
        let mut plain = SafetyLayer::new(p).unwrap();
        let mut biased = SafetyLayer::new(p).unwrap();
        let f = follower(0.0, 20.0);
        let u = plain.limit(&[20.0], at(30.0, 0.0), &[f], PERIOD)[0];
        let v = biased.limit(&[20.0], at(30.0, 0.0), &[Follower { actuator_error_mps: 3.0, ..f }], PERIOD)[0];
        assert!(u < 20.0 && (u - 3.0 - v).abs() < 1e-9, "{u} {v}");
    }

    #[test]
    fn a_first_order_lag_moves_as_its_exact_solution_and_stops_without_reversing() {
        let lag = Lag::FirstOrder { tau_s: 0.02 };
        // From 0.1 m/s towards 0.5 m/s for 0.05 s: v = s + (v0 - s) e^(-t/tau),
        // x = s t + (v0 - s) tau (1 - e^(-t/tau)).
        let k = lag.advance(&at(1.0, 0.1), 0.5, 0.05);
        let e = (-2.5f64).exp();
        assert!((k.speed_mps - (0.5 - 0.4 * e)).abs() < 1e-12);
        assert!((k.position_m - (1.0 + 0.025 - 0.4 * 0.02 * (1.0 - e))).abs() < 1e-12);
        assert!((k.acceleration_mps2 - 0.4 * e / 0.02).abs() < 1e-9);
        // Braking towards -1 m/s from 0.5 m/s: it stops at tau ln(1.5) after x = s t0 + tau v0.
        let stop = lag.advance(&at(0.0, 0.5), -1.0, 0.1);
        let t0 = 0.02 * 1.5f64.ln();
        assert_eq!((stop.speed_mps, stop.acceleration_mps2), (0.0, 0.0));
        assert!((stop.position_m - (-t0 + 0.02 * 0.5)).abs() < 1e-12, "{stop:?}");
    }

    /// A robot-like follower: a first-order lag of 10 ms, commands every 80 ms that arrive
    /// 10 ms late (the one before acting until then), stepped at 1 ms by its exact solution,
    /// closing at 0.6 m/s on a vehicle stopped 0.4 m ahead. The rule, told of the delay,
    /// keeps the 0.15 m; told of none, it lets the follower come nearer.
    #[test]
    fn a_first_order_follower_whose_commands_arrive_late_is_braked_in_time() {
        let p = SafetyParams { gap_min_m: 0.15, max_decel_mps2: 2.0 };
        let lag = Lag::FirstOrder { tau_s: 0.01 };
        let smallest_gap = |told_delay_s: f64| {
            let mut layer = SafetyLayer::new(p).unwrap();
            let (mut f, mut acting) = (at(0.0, 0.6), 0.6);
            let mut smallest = f64::INFINITY;
            for _ in 0..100 {
                let view = Follower { now: f, lag, actuator_error_mps: 0.0, previous_actuator_mps: acting };
                let u = layer.limit(&[0.6], at(0.4, 0.0), &[view], Timing { period_s: 0.08, delay_s: told_delay_s })[0];
                for ms in 0..80 {
                    if ms == 10 {
                        acting = u;
                    }
                    f = lag.advance(&f, acting, 0.001);
                    smallest = smallest.min(0.4 - f.position_m);
                }
            }
            assert!(f.speed_mps.abs() < 1e-9, "{f:?}");
            smallest
        };
        let told = smallest_gap(0.01);
        assert!(told >= p.gap_min_m - 1e-9 && told < p.gap_min_m + 0.02, "{told}");
        assert!(smallest_gap(0.0) < p.gap_min_m - 1e-3);
    }

    /// Two robot-like followers 0.2 m apart at 0.6 m/s, stepped at 1 ms by a lag of 5 ms
    /// (faster than the rule's 10 ms). At 0.4 s the first is told to stop and does, within
    /// millimetres, much harder than the rule brakes; the second, told to keep 0.6 m/s, is
    /// held 0.15 m off it by the rule, which takes a robot ahead to stop at once.
    #[test]
    fn a_first_order_follower_keeps_its_gap_to_one_ahead_that_stops_at_once() {
        let p = SafetyParams { gap_min_m: 0.15, max_decel_mps2: 2.0 };
        let (rule, truth) = (Lag::FirstOrder { tau_s: 0.01 }, Lag::FirstOrder { tau_s: 0.005 });
        let mut layer = SafetyLayer::new(p).unwrap();
        let mut robots = [at(0.2, 0.6), at(0.0, 0.6)];
        let mut acting = [0.6, 0.6];
        let mut smallest = f64::INFINITY;
        for period in 0..40 {
            let told = [if period < 5 { 0.6 } else { 0.0 }, 0.6];
            let views = [0, 1].map(|i| Follower { now: robots[i], lag: rule, actuator_error_mps: 0.0, previous_actuator_mps: acting[i] });
            acting.copy_from_slice(&layer.limit(&told, at(100.0, 0.6), &views, Timing { period_s: 0.08, delay_s: 0.0 }));
            for _ in 0..80 {
                robots = [0, 1].map(|i| truth.advance(&robots[i], acting[i], 0.001));
                smallest = smallest.min(robots[0].position_m - robots[1].position_m);
            }
        }
        assert!(robots.iter().all(|r| r.speed_mps.abs() < 1e-6), "{robots:?}");
        assert!(smallest >= p.gap_min_m - 1e-9 && smallest < p.gap_min_m + 0.05, "{smallest}");
        assert!(layer.interventions > 0);
    }

    #[test]
    fn the_limits_are_checked() {
        assert!(SafetyLayer::new(SafetyParams { gap_min_m: 0.0, ..Default::default() }).is_err());
        assert!(SafetyLayer::new(SafetyParams { max_decel_mps2: 100.0, ..Default::default() }).is_err());
    }
}
