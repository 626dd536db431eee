//! Parameters of `sim_node` and building a [`SimCore`] from them.

use std::path::Path;

use param_schema::RangeError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::sim::{SimCore, SimError, SimParams};
use crate::scenario::{self, GapWarning, IdmParams, Scenario, ScenarioError};

/// Where the reference comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ScenarioParams {
    /// Reference speed CSV (`Time,Speed_1,...`); empty uses the built-in IDM generator.
    pub reference_csv: String,
    /// Initial reference gap between consecutive vehicles; the last follower starts at 0 m.
    #[schemars(range(max = 1000.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m"))]
    pub initial_gap_m: f64,
    /// IDM generator used when `reference_csv` is empty.
    pub idm: IdmParams,
    /// Reference gaps below this are reported before the run (the MPC's d_min).
    #[schemars(extend("x-unit" = "m"))]
    pub check_gap_min_m: f64,
    /// Reference gaps above this are reported before the run (the MPC's d_max).
    #[schemars(extend("x-unit" = "m"))]
    pub check_gap_max_m: f64,
}

impl Default for ScenarioParams {
    fn default() -> Self {
        Self {
            reference_csv: String::new(),
            initial_gap_m: 20.0,
            idm: IdmParams::default(),
            check_gap_min_m: 5.0,
            check_gap_max_m: 80.0,
        }
    }
}

/// How the simulation advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum TimingMode {
    /// Publish state k, wait for the command of step k, then step: deterministic.
    Lockstep,
    /// Step at a fixed rate of 1/dt with the latest command; late commands are counted.
    RealTime,
}

/// How `sim_node` paces the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct TimingParams {
    /// `lockstep` (deterministic) or `real_time`.
    pub mode: TimingMode,
    /// Lockstep: give up when no command for the current step comes within this.
    #[schemars(range(max = 3600.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub command_timeout_s: f64,
    /// Lockstep: publish the state of the current step again after this long without a
    /// command, for a controller that joined late.
    #[schemars(range(max = 60.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub resend_period_s: f64,
    /// Subscribers of the state topic to wait for before the first step.
    #[schemars(range(min = 0, max = 100))]
    pub wait_for_subscribers: u32,
    /// Longest wait for those subscribers.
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
            command_timeout_s: 30.0,
            resend_period_s: 1.0,
            wait_for_subscribers: 1,
            startup_timeout_s: 60.0,
            command_hold_s: 0.5,
            stop_decel_mps2: 2.0,
            linger_s: 0.2,
        }
    }
}

/// What to command `missing_s` after the last command, when none comes: the last command
/// (or, before any, the current speeds) for `hold_s`, then that command ramped down at
/// `decel_mps2` for the time since, not below 0. The ramp starts from the command, not from
/// the measured speed, so it slows the vehicles whatever the actuator's error.
pub fn command_without_controller(t: &TimingParams, missing_s: f64, last: Option<&[f64]>, speeds_mps: &[f64]) -> Vec<f64> {
    let held = last.unwrap_or(speeds_mps);
    let slowing_s = (missing_s - t.command_hold_s).max(0.0);
    held.iter().map(|c| (c - t.stop_decel_mps2 * slowing_s).max(0.0)).collect()
}

/// The learned residual added to the physics command (PERL).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ResidualParams {
    /// Subscribe to `platoon/residual` and apply `physics + residual`.
    pub enabled: bool,
    /// Lockstep: after the physics command of a step, wait this long for its residual,
    /// then apply the physics command alone and count it.
    #[schemars(range(max = 3600.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub timeout_s: f64,
}

impl Default for ResidualParams {
    fn default() -> Self {
        Self { enabled: false, timeout_s: 5.0 }
    }
}

/// All parameters of `sim_node`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SimNodeParams {
    pub scenario: ScenarioParams,
    pub sim: SimParams,
    pub timing: TimingParams,
    pub residual: ResidualParams,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Parameter(#[from] RangeError),
}

impl ConfigError {
    /// The `sim_node` parameter the error is about, if it is about one.
    pub fn key(&self) -> Option<String> {
        match self {
            ConfigError::Parameter(e) => Some(e.key.clone()),
            ConfigError::Sim(SimError::Parameter(e)) => Some(format!("sim.{}", e.key)),
            ConfigError::Scenario(ScenarioError::Parameter(e)) => Some(format!("scenario.{}", e.key)),
            _ => None,
        }
    }
}

impl SimNodeParams {
    fn validate(&self) -> Result<(), ConfigError> {
        Ok(param_schema::check(self)?)
    }

    /// The reference scenario these parameters name.
    pub fn scenario(&self) -> Result<Scenario, ConfigError> {
        self.validate()?;
        let s = &self.scenario;
        let (source, dt_s, speeds) = if s.reference_csv.is_empty() {
            let idm = &s.idm;
            ("built-in IDM generator".to_owned(), idm.dt_s, scenario::idm_speeds(idm)?)
        } else {
            let (dt, speeds) = scenario::read_speed_csv(Path::new(&s.reference_csv))?;
            (s.reference_csv.clone(), dt, speeds)
        };
        let positions = scenario::evenly_spaced(speeds.len() - 1, s.initial_gap_m);
        Ok(Scenario::from_speeds(source, dt_s, speeds, &positions)?)
    }

    /// The simulation, and where its reference leaves the gap bounds. An overlapping
    /// (infeasible) reference is an error.
    pub fn build(&self) -> Result<(SimCore, Vec<GapWarning>), ConfigError> {
        let scenario = self.scenario()?;
        let warnings = scenario.check_gaps(self.scenario.check_gap_min_m, self.scenario.check_gap_max_m)?;
        Ok((SimCore::new(self.sim.clone(), scenario)?, warnings))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
