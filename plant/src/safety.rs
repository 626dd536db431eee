//! The last stage of what a plant applies: a braking rule that no controller, residual or
//! parameter can switch off. The plant runs it on every command it applies, after the step
//! arbiter chose that command, so whatever sent it (an MPC with odd weights, a learned
//! residual, a node started by hand) it holds.
//!
//! For each follower, front to back, the applied command is checked against what it leads
//! to: the follower takes the command for this step and brakes as hard as the vehicle can
//! (`max_decel_mps2`) from the next on, through the plant's first-order lag; the vehicle
//! ahead keeps its measured deceleration until it stops (a follower ahead, its deceleration
//! under the command it was just given). The actuator is taken to keep the error it showed
//! last (applied command against measured actuator speed). Where the smallest gap of that
//! future falls below `gap_min_m`, the command is lowered to the largest that keeps it (or,
//! where none does, to full braking): counted, and said once.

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

/// One follower as the rule sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Follower {
    pub now: VehicleKinematics,
    /// The lag's time constant [s].
    pub tau_s: f64,
    /// The actuator speed minus the command of the last step [m/s]: the error taken to hold.
    pub actuator_error_mps: f64,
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
}

impl SafetyLayer {
    pub fn new(params: SafetyParams) -> Result<Self, RangeError> {
        param_schema::check(&params)?;
        Ok(Self { params, interventions: 0 })
    }

    pub fn params(&self) -> &SafetyParams {
        &self.params
    }

    /// The smallest gap of `follower` to the vehicle `ahead` (keeping `ahead_decel_mps2`, see
    /// [`ahead_step`]) over at most `steps` steps of `dt_s`, given actuator speed
    /// `first_actuator_mps` this step and full braking after.
    fn smallest_gap(&self, follower: &Follower, first_actuator_mps: f64, ahead: VehicleKinematics, ahead_decel_mps2: f64, steps: usize, dt_s: f64) -> f64 {
        let (mut f, mut a) = (follower.now, ahead);
        let mut smallest = a.position_m - f.position_m;
        let braking = |k: &VehicleKinematics| full_braking_actuator_mps(&self.params, k, follower.tau_s, dt_s);
        let mut actuator = first_actuator_mps;
        for k in 1..=steps {
            f = f.step(actuator, dt_s, follower.tau_s);
            a = ahead_step(a, ahead_decel_mps2, dt_s);
            smallest = smallest.min(a.position_m - f.position_m);
            // From the second step the follower brakes at the limit; once it is no faster
            // than the vehicle ahead, which brakes no harder, the gap only grows. Stopped,
            // it stays.
            let parting = k >= 2 && f.speed_mps <= a.speed_mps && a.acceleration_mps2 >= -self.params.max_decel_mps2;
            if parting || (f.speed_mps <= 0.0 && f.acceleration_mps2 <= 0.0) {
                break;
            }
            actuator = braking(&f);
        }
        smallest
    }

    /// Steps the rule looks ahead for a follower at `speed_mps`: until it has stopped under
    /// full braking through the lag, with room to spare.
    fn horizon(&self, speed_mps: f64, tau_s: f64, dt_s: f64) -> usize {
        let stop_s = speed_mps.max(0.0) / self.params.max_decel_mps2 + 4.0 * tau_s + 2.0 * dt_s;
        ((stop_s / dt_s).ceil() as usize + 2).min(HORIZON_STEPS)
    }

    /// The commands [m/s] the plant applies instead of `commands_mps`: each kept where it
    /// keeps the gap, else lowered. `leader` is the vehicle ahead of the first follower.
    pub fn limit(&mut self, commands_mps: &[f64], leader: VehicleKinematics, followers: &[Follower], dt_s: f64) -> Vec<f64> {
        let mut out = Vec::with_capacity(commands_mps.len());
        let mut ahead = leader;
        // The acceleration of the vehicle ahead over the coming steps.
        let mut ahead_decel = leader.acceleration_mps2;
        for (follower, &command) in followers.iter().zip(commands_mps) {
            let steps = self.horizon(follower.now.speed_mps, follower.tau_s, dt_s);
            let gap_for = |c: f64| self.smallest_gap(follower, c + follower.actuator_error_mps, ahead, ahead_decel, steps, dt_s);
            let mut applied = command;
            if gap_for(command) < self.params.gap_min_m {
                // The hardest braking the rule commands: -max_decel at the next step.
                let full = (full_braking_actuator_mps(&self.params, &follower.now, follower.tau_s, dt_s) - follower.actuator_error_mps).min(command);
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
            out.push(applied);
            // The next follower's vehicle ahead: this one, decelerating as its command will
            // make it at the next step.
            let next = follower.now.step(applied + follower.actuator_error_mps, dt_s, follower.tau_s);
            ahead = follower.now;
            ahead_decel = follower.now.acceleration_mps2.min(next.acceleration_mps2);
        }
        out
    }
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

/// The actuator speed [m/s] that brakes a vehicle `now` as hard as it can without
/// reversing: the acceleration of the next step, through the lag `a' = (dt/tau)(s - v)`,
/// is `-max_decel_mps2`, or what brings the speed of the step after to 0 where that is less
/// (the target may lie below 0: the lag brakes towards it).
fn full_braking_actuator_mps(p: &SafetyParams, now: &VehicleKinematics, tau_s: f64, dt_s: f64) -> f64 {
    let next_speed = now.speed_mps + now.acceleration_mps2 * dt_s;
    let decel = (-p.max_decel_mps2).max(-next_speed / dt_s);
    now.speed_mps + decel * tau_s / dt_s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(position_m: f64, speed_mps: f64) -> VehicleKinematics {
        VehicleKinematics { position_m, speed_mps, acceleration_mps2: 0.0 }
    }

    fn follower(position_m: f64, speed_mps: f64) -> Follower {
        Follower { now: at(position_m, speed_mps), tau_s: 0.5, actuator_error_mps: 0.0 }
    }

    #[test]
    fn a_command_that_keeps_the_gap_is_applied_unchanged() {
        let mut layer = SafetyLayer::new(SafetyParams::default()).unwrap();
        // 30 m behind a leader at the same speed, commanded to hold it.
        let out = layer.limit(&[20.0], at(30.0, 20.0), &[follower(0.0, 20.0)], 0.1);
        assert_eq!(out, [20.0]);
        assert_eq!(layer.interventions, 0);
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
        let mut smallest = f64::INFINITY;
        for _ in 0..400 {
            let view = Follower { now: f, tau_s: tau, actuator_error_mps: 0.0 };
            let u = layer.limit(&[20.0], at(60.0, 0.0), &[view], dt)[0];
            f = f.step(u, dt, tau);
            smallest = smallest.min(60.0 - f.position_m);
            assert!(f.acceleration_mps2 >= -p.max_decel_mps2 - 1e-9, "{f:?}");
        }
        assert!(smallest >= p.gap_min_m - 1e-6 && smallest < p.gap_min_m + 1.0, "smallest gap {smallest}");
        // Held at the gap by braking commands against the command to go on: stopped, not
        // reversing.
        assert!(f.speed_mps.abs() < 1e-6, "{f:?}");
        assert!(layer.interventions > 0);
    }

    #[test]
    fn an_actuator_that_lags_behind_its_command_is_accounted_for() {
        // The same closing, but the actuator gives 3 m/s more than commanded: the rule,
        // which takes the error it last saw to hold, lowers the command by as much.
        let p = SafetyParams::default();
        let mut plain = SafetyLayer::new(p).unwrap();
        let mut biased = SafetyLayer::new(p).unwrap();
        let f = follower(0.0, 20.0);
        let u = plain.limit(&[20.0], at(30.0, 0.0), &[f], 0.1)[0];
        let v = biased.limit(&[20.0], at(30.0, 0.0), &[Follower { actuator_error_mps: 3.0, ..f }], 0.1)[0];
        assert!(u < 20.0 && (u - 3.0 - v).abs() < 1e-9, "{u} {v}");
    }

    #[test]
    fn the_limits_are_checked() {
        assert!(SafetyLayer::new(SafetyParams { gap_min_m: 0.0, ..Default::default() }).is_err());
        assert!(SafetyLayer::new(SafetyParams { max_decel_mps2: 100.0, ..Default::default() }).is_err());
    }
}
