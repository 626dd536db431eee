//! Parameters of `sim_node` and building a [`SimCore`] from them.

use param_schema::RangeError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::arbiter::{ResidualParams, TimingParams};
use crate::manoeuvre::{ManoeuvreParams, Profile};
use crate::scenario::{self, GapWarning, IdmParams, Scenario, ScenarioError};
use crate::sim::{SimCore, SimError, SimParams};

/// Where the reference comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ScenarioParams {
    /// Reference speed CSV (`Time,Speed_1,...`); empty uses the built-in IDM generator. A
    /// relative name not found from the working folder is looked up in the data folder
    /// (`PLATOON_DATA`, or `--data` of `platoon`).
    pub reference_csv: String,
    /// Initial reference gap between consecutive vehicles; the last follower starts at 0 m.
    #[schemars(range(max = 1000.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m"))]
    pub initial_gap_m: f64,
    /// IDM generator used when `reference_csv` is empty and there is no manoeuvre.
    pub idm: IdmParams,
    /// A built-in leader manoeuvre, with the followers' references from a spacing policy
    /// (`initial_gap_m` and `idm` then do not apply); none by default.
    pub manoeuvre: ManoeuvreParams,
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
            manoeuvre: ManoeuvreParams::default(),
            check_gap_min_m: 5.0,
            check_gap_max_m: 80.0,
        }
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
        if s.manoeuvre.profile != Profile::None {
            if !s.reference_csv.is_empty() {
                return Err(RangeError {
                    key: "scenario.manoeuvre.profile".into(),
                    value: param_schema::spelled(&s.manoeuvre.profile),
                    allowed: format!("none while scenario.reference_csv is given ({})", s.reference_csv),
                }
                .into());
            }
            let (speeds, positions) = s.manoeuvre.speeds(self.sim.braking_limit_mps2).map_err(|e| match e {
                ScenarioError::Parameter(e) => ConfigError::Parameter(RangeError { key: format!("scenario.{}", e.key), ..e }),
                e => e.into(),
            })?;
            return Ok(Scenario::from_speeds(s.manoeuvre.describe(), s.manoeuvre.dt_s, speeds, &positions)?);
        }
        let (source, dt_s, speeds) = if s.reference_csv.is_empty() {
            let idm = &s.idm;
            ("built-in IDM generator".to_owned(), idm.dt_s, scenario::idm_speeds(idm)?)
        } else {
            let path = scenario::find_reference(&s.reference_csv)?;
            let (dt, speeds) = scenario::read_speed_csv(&path)?;
            (path.display().to_string(), dt, speeds)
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
