//! [`SimCore`]: one platoon simulation, stepped by whoever owns it (the node or the
//! in-process pipeline). It has no clock and no I/O: time is the step index times `dt`.

use param_schema::RangeError;
use platoon_msgs::{Header, PlatoonReference, PlatoonState, Time, VehicleState};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::arbiter::{check_speeds, SpeedsError};
use crate::metrics::GapWatch;
use crate::noise::NumpyLegacyNormal;
use crate::safety::{Follower, Lag, SafetyLayer, SafetyParams, Timing};
use crate::scenario::Scenario;
use crate::vehicle::{ErrorModel, MotorModel, VehicleKinematics};

/// Parameters of the simulation (the `sim_node` parameters that shape the plant).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SimParams {
    /// Time constant tau of the first-order lag per follower; one value applies to all.
    #[schemars(length(min = 1), extend("items" = {"type": "number", "exclusiveMinimum": 0.0, "maximum": 100.0, "x-unit": "s"}))]
    pub tau_s: Vec<f64>,
    /// Actuator error model.
    pub error_model: ErrorModel,
    /// Linear motor model of equation (29) used for the command round trip.
    pub motor: MotorModel,
    /// Seed of the actuator noise (NumPy legacy generator).
    pub seed: u32,
    /// Steps to run; 0 runs as many as the reference allows (rows - preview_steps).
    #[schemars(extend("x-unit" = "steps"))]
    pub steps: u64,
    /// Reference entries published per step (the MPC needs at least its horizon).
    #[schemars(range(min = 1, max = 1000), extend("x-unit" = "steps"))]
    pub preview_steps: usize,
    /// d_min the gaps are counted against (`below_gap_min`): the MPC's, which `platoon run`
    /// copies here unless given.
    #[schemars(range(min = 0.0, max = 1000.0), extend("x-unit" = "m"))]
    pub gap_min_m: f64,
    /// The braking rule every applied command passes ([`crate::safety`]).
    pub safety: SafetyParams,
    /// The hardest the vehicles brake, their physical limit (an emergency brake's): the
    /// lag's deceleration stops there whatever the actuator asks, and the leader of an
    /// `emergency` manoeuvre brakes at it. At least `safety.max_decel_mps2`, which the
    /// braking rule counts on.
    #[schemars(range(max = 100.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s^2"))]
    pub braking_limit_mps2: f64,
}

impl Default for SimParams {
    fn default() -> Self {
        Self {
            tau_s: vec![0.15],
            error_model: ErrorModel::default(),
            motor: MotorModel::default(),
            seed: 1,
            steps: 0,
            preview_steps: 6,
            gap_min_m: crate::metrics::DEFAULT_GAP_MIN_M,
            safety: SafetyParams::default(),
            braking_limit_mps2: 9.0,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SimError {
    #[error(transparent)]
    Parameter(#[from] RangeError),
    #[error("command for step {step}: {source}")]
    Command { step: u64, source: SpeedsError },
    #[error("the run is complete after {steps} steps")]
    Finished { steps: u64 },
}

/// One simulated platoon: followers driven by the plant, the leader on its reference.
#[derive(Debug, Clone)]
pub struct SimCore {
    params: SimParams,
    scenario: Scenario,
    tau_s: Vec<f64>,
    vehicles: Vec<VehicleKinematics>,
    actuator_speed_mps: Vec<f64>,
    applied_command_mps: Vec<f64>,
    residual_mps: Vec<f64>,
    noise: NumpyLegacyNormal,
    step: u64,
    steps: u64,
    gaps: GapWatch,
    safety: SafetyLayer,
    braking_limited: u64,
}

/// Whether the discrete lag of equation (1) settles for a time constant `tau_s` and step
/// `dt_s` [s]: `v[k+1] = v[k] + (dt^2/tau)(s - v[k-1])` has characteristic roots of product
/// `dt^2/tau`, inside the unit circle exactly while that is below 1.
pub fn lag_is_stable(tau_s: f64, dt_s: f64) -> bool {
    dt_s * dt_s / tau_s < 1.0
}

fn parameter_error(key: &str, value: impl std::fmt::Debug, allowed: impl Into<String>) -> SimError {
    RangeError { key: key.into(), value: format!("{value:?}"), allowed: allowed.into() }.into()
}

impl SimCore {
    pub fn new(params: SimParams, scenario: Scenario) -> Result<Self, SimError> {
        param_schema::check(&params)?;
        let (gap_min_m, safety, road) = (params.gap_min_m, params.safety, scenario.road);
        if params.braking_limit_mps2 < safety.max_decel_mps2 {
            return Err(parameter_error(
                "braking_limit_mps2",
                params.braking_limit_mps2,
                format!("at least safety.max_decel_mps2 = {} m/s^2, the braking the rule counts on", safety.max_decel_mps2),
            ));
        }
        let n = scenario.followers.len();
        let tau_s = match params.tau_s.len() {
            1 => vec![params.tau_s[0]; n],
            len if len == n => params.tau_s.clone(),
            _ => return Err(parameter_error("tau_s", &params.tau_s, format!("one value, or one per follower ({n})"))),
        };
        if let Some(tau) = tau_s.iter().find(|&&tau| !lag_is_stable(tau, scenario.dt_s)) {
            return Err(parameter_error(
                "tau_s",
                &params.tau_s,
                format!(
                    "above dt^2 = {:.3} s for the scenario's steps of dt = {} s (tau {tau:?} s here): equation (1) moves the speed by dt^2/tau of the error a step before, and diverges from dt^2/tau = 1 on; give a shorter step or a larger tau",
                    scenario.dt_s * scenario.dt_s,
                    scenario.dt_s
                ),
            ));
        }
        let available = scenario.len().saturating_sub(params.preview_steps) as u64;
        let steps = if params.steps == 0 { available } else { params.steps };
        if steps == 0 || steps > available {
            return Err(parameter_error(
                "steps",
                params.steps,
                format!("[1, {available}] for a reference of {} rows and preview_steps {} (0 = all)", scenario.len(), params.preview_steps),
            ));
        }
        let vehicles = scenario.followers.iter().map(|t| t.at(0)).collect();
        let start_speed: Vec<f64> = scenario.followers.iter().map(|t| t.speed_mps[0]).collect();
        Ok(Self {
            noise: NumpyLegacyNormal::new(params.seed),
            params,
            tau_s,
            vehicles,
            actuator_speed_mps: start_speed.clone(),
            residual_mps: vec![0.0; start_speed.len()],
            applied_command_mps: start_speed,
            scenario,
            step: 0,
            steps,
            gaps: GapWatch::new(road, gap_min_m),
            safety: SafetyLayer::new(safety).map_err(|e| RangeError { key: format!("safety.{}", e.key), ..e })?,
            braking_limited: 0,
        })
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Steps this run takes in all.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Index of the current step (the state not yet acted on).
    pub fn step_index(&self) -> u64 {
        self.step
    }

    /// The braking rule's parameters.
    pub fn safety(&self) -> &SafetyParams {
        self.safety.params()
    }

    /// Follower-steps whose command the braking rule lowered so far.
    pub fn safety_interventions(&self) -> u64 {
        self.safety.interventions
    }

    /// The physical braking limit [m/s^2, positive].
    pub fn braking_limit_mps2(&self) -> f64 {
        self.params.braking_limit_mps2
    }

    /// Follower-steps whose deceleration the physical limit (`braking_limit_mps2`) cut so far.
    pub fn braking_limited(&self) -> u64 {
        self.braking_limited
    }

    /// The smallest gap, the collisions and the gaps below d_min of the states so far.
    pub fn gaps(&self) -> GapWatch {
        self.gaps
    }

    pub fn is_finished(&self) -> bool {
        self.step >= self.steps
    }

    /// Simulation time of step `step` (step * dt).
    pub fn stamp(&self, step: u64) -> Time {
        Time::from_nanos((step as f64 * self.scenario.dt_s * 1e9).round() as i64)
    }

    pub fn state(&self) -> PlatoonState {
        PlatoonState {
            header: Header { stamp: self.stamp(self.step), frame_id: "platoon".into() },
            step: self.step,
            vehicles: self
                .vehicles
                .iter()
                .enumerate()
                .map(|(i, v)| VehicleState {
                    id: i as u32 + 1,
                    position_m: v.position_m,
                    speed_mps: v.speed_mps,
                    acceleration_mps2: v.acceleration_mps2,
                    actuator_speed_mps: self.actuator_speed_mps[i],
                    applied_command_mps: self.applied_command_mps[i],
                    residual_mps: self.residual_mps[i],
                    // The simulated vehicles carry no distance sensor.
                    gap_ahead_m: f64::NAN,
                    stale: false,
                })
                .collect(),
        }
    }

    /// Reference for steps `step .. step + preview_steps`.
    pub fn reference(&self) -> PlatoonReference {
        self.scenario.reference(self.step, self.params.preview_steps, Header { stamp: self.stamp(self.step), frame_id: "platoon".into() })
    }

    /// The leader now, as the braking rule sees the vehicle ahead of the first follower.
    fn leader_now(&self) -> VehicleKinematics {
        self.scenario.leader.at(self.step as usize)
    }

    /// The followers now, as the braking rule sees them.
    fn followers_now(&self) -> Vec<Follower> {
        (0..self.vehicles.len())
            .map(|i| {
                let v = &self.vehicles[i];
                Follower {
                    now: *v,
                    lag: Lag::Equation1 { tau_s: self.tau_s[i] },
                    actuator_error_mps: self.actuator_speed_mps[i] - self.applied_command_mps[i],
                    previous_actuator_mps: self.actuator_speed_mps[i],
                }
            })
            .collect()
    }

    /// Applies `physics + residual` (the residual may be absent) as the speed command of the
    /// current step to every follower and advances one step. An invalid command is refused
    /// and leaves the simulation as it was.
    pub fn apply(&mut self, physics_mps: &[f64], residual_mps: Option<&[f64]>) -> Result<(), SimError> {
        if self.is_finished() {
            return Err(SimError::Finished { steps: self.steps });
        }
        let n = self.vehicles.len();
        for speeds in std::iter::once(physics_mps).chain(residual_mps) {
            check_speeds(speeds, n).map_err(|source| SimError::Command { step: self.step, source })?;
        }
        let dt = self.scenario.dt_s;
        let commands: Vec<f64> = physics_mps.iter().enumerate().map(|(i, p)| p + residual_mps.map_or(0.0, |r| r[i])).collect();
        let commands = self.safety.limit(&commands, self.leader_now(), &self.followers_now(), Timing { period_s: dt, delay_s: 0.0 });
        for (i, &command) in commands.iter().enumerate() {
            // The reference code converts speed + residual to a motor command and back.
            let motor = self.params.motor;
            let q = motor.to_speed(motor.to_motor(command));
            let s = self.params.error_model.apply(q, &mut self.noise);
            let (next, limited) = self.vehicles[i].braked_step(s, dt, self.tau_s[i], self.params.braking_limit_mps2);
            self.braking_limited += u64::from(limited);
            self.vehicles[i] = next;
            self.actuator_speed_mps[i] = s;
            self.applied_command_mps[i] = command;
            self.residual_mps[i] = residual_mps.map_or(0.0, |r| r[i]);
        }
        self.step += 1;
        // The states of the run (the one after the last step is never published).
        if !self.is_finished() {
            let positions: Vec<f64> = self.vehicles.iter().map(|v| v.position_m).collect();
            self.gaps.observe(self.scenario.leader.position_m[self.step as usize], &positions);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::ErrorModelKind;

    /// One follower 50 m behind a leader standing still, at `speed_mps`, on an ideal actuator.
    fn standing_leader(speed_mps: f64) -> SimCore {
        let speeds = vec![vec![0.0; 100], vec![speed_mps; 100]];
        let scenario = Scenario::from_speeds("test".into(), 0.1, speeds, &[50.0, 0.0]).unwrap();
        let params = SimParams {
            error_model: ErrorModel { kind: ErrorModelKind::None, ..Default::default() },
            safety: SafetyParams { gap_min_m: 0.01, max_decel_mps2: 1.0 },
            ..Default::default()
        };
        SimCore::new(params, scenario).unwrap()
    }

    #[test]
    fn the_plant_brakes_no_harder_than_its_limit_and_stops_without_backing_up() {
        let mut sim = standing_leader(10.0);
        let tau = sim.params.tau_s[0];
        // A command 100 m/s below the speed asks for (dt/tau) 100 m/s^2 of deceleration.
        sim.apply(&[-90.0], None).unwrap();
        assert_eq!(sim.vehicles[0].acceleration_mps2, -sim.braking_limit_mps2());
        assert_eq!(sim.braking_limited(), 1);
        // Then it stops, within a step, where v^2 / (2 a) puts it, and stands however far
        // below 0 the command stays.
        let mut stopped_at = None;
        for _ in 0..30 {
            let before = sim.vehicles[0];
            sim.apply(&[-20.0], None).unwrap();
            let now = sim.vehicles[0];
            assert!(now.speed_mps >= 0.0 && now.position_m >= before.position_m, "{before:?} -> {now:?}");
            if now.speed_mps == 0.0 && stopped_at.is_none() {
                stopped_at = Some(before.position_m + before.speed_mps.powi(2) / (-2.0 * before.acceleration_mps2));
                assert!((now.position_m - stopped_at.unwrap()).abs() < 1e-12);
            }
        }
        let stopped_at = stopped_at.expect("stopped");
        assert_eq!(sim.vehicles[0], VehicleKinematics { position_m: stopped_at, speed_mps: 0.0, acceleration_mps2: 0.0 });
        // A command above 0 pulls it forward through the lag again.
        sim.apply(&[2.0], None).unwrap();
        assert!((sim.vehicles[0].acceleration_mps2 - 0.1 / tau * 2.0).abs() < 1e-12);
    }
}
