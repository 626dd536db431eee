//! Parameters of `sim_node` and building a [`SimCore`] from them.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::core::{SimCore, SimError, SimParams};
use crate::scenario::{self, GapWarning, IdmParams, Scenario, ScenarioError};

/// Where the reference comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScenarioParams {
    /// Reference speed CSV (`Time,Speed_1,...`); empty uses the built-in IDM generator.
    pub reference_csv: String,
    /// Initial reference gap between consecutive vehicles [m]; the last follower starts at
    /// 0 m. Range (0, 1000].
    pub initial_gap_m: f64,
    /// IDM generator used when `reference_csv` is empty.
    pub idm: IdmParams,
    /// Reference gaps below this are reported before the run [m] (the MPC's d_min).
    pub check_gap_min_m: f64,
    /// Reference gaps above this are reported before the run [m] (the MPC's d_max).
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimingMode {
    /// Publish state k, wait for the command of step k, then step: deterministic.
    Lockstep,
    /// Step at a fixed rate of 1/dt with the latest command; late commands are counted.
    RealTime,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TimingParams {
    pub mode: TimingMode,
    /// Lockstep: give up when no command for the current step comes within this [s].
    /// Range (0, 3600].
    pub command_timeout_s: f64,
    /// Lockstep: publish the state of the current step again after this long without a
    /// command [s], for a controller that joined late. Range (0, 60].
    pub resend_period_s: f64,
    /// Subscribers of the state topic to wait for before the first step [-].
    /// Range [0, 100].
    pub wait_for_subscribers: u32,
    /// Longest wait for those subscribers [s]. Range (0, 3600].
    pub startup_timeout_s: f64,
}

impl Default for TimingParams {
    fn default() -> Self {
        Self {
            mode: TimingMode::Lockstep,
            command_timeout_s: 30.0,
            resend_period_s: 1.0,
            wait_for_subscribers: 1,
            startup_timeout_s: 60.0,
        }
    }
}

/// The learned residual added to the physics command (PERL).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResidualParams {
    /// Subscribe to `platoon/residual` and apply `physics + residual`.
    pub enabled: bool,
    /// Lockstep: after the physics command of a step, wait this long for its residual,
    /// then apply the physics command alone and count it [s]. Range (0, 3600].
    pub timeout_s: f64,
}

impl Default for ResidualParams {
    fn default() -> Self {
        Self { enabled: false, timeout_s: 5.0 }
    }
}

/// All parameters of `sim_node`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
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
    #[error("parameter {key} = {value} is out of range: {allowed}")]
    Parameter { key: &'static str, value: String, allowed: &'static str },
}

impl ConfigError {
    /// The `sim_node` parameter the error is about, if it is about one.
    pub fn key(&self) -> Option<String> {
        match self {
            ConfigError::Parameter { key, .. } => Some((*key).to_owned()),
            ConfigError::Sim(SimError::Parameter { key, .. }) => Some(format!("sim.{key}")),
            ConfigError::Scenario(ScenarioError::Parameter { key, .. }) => Some(format!("scenario.{key}")),
            _ => None,
        }
    }
}

impl SimNodeParams {
    fn validate(&self) -> Result<(), ConfigError> {
        let t = &self.timing;
        let s = &self.scenario;
        let r = &self.residual;
        let checks: [(&'static str, f64, bool, &'static str); 6] = [
            ("residual.timeout_s", r.timeout_s, r.timeout_s > 0.0 && r.timeout_s <= 3600.0, "(0, 3600] s"),
            ("scenario.initial_gap_m", s.initial_gap_m, s.initial_gap_m > 0.0 && s.initial_gap_m <= 1000.0, "(0, 1000] m"),
            ("timing.command_timeout_s", t.command_timeout_s, t.command_timeout_s > 0.0 && t.command_timeout_s <= 3600.0, "(0, 3600] s"),
            ("timing.resend_period_s", t.resend_period_s, t.resend_period_s > 0.0 && t.resend_period_s <= 60.0, "(0, 60] s"),
            ("timing.wait_for_subscribers", t.wait_for_subscribers as f64, t.wait_for_subscribers <= 100, "[0, 100]"),
            ("timing.startup_timeout_s", t.startup_timeout_s, t.startup_timeout_s > 0.0 && t.startup_timeout_s <= 3600.0, "(0, 3600] s"),
        ];
        for (key, value, ok, allowed) in checks {
            if !ok {
                return Err(ConfigError::Parameter { key, value: value.to_string(), allowed });
            }
        }
        Ok(())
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
