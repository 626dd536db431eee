//! [`SimCore`]: one platoon simulation, stepped by whoever owns it (the node or the
//! in-process pipeline). It has no clock and no I/O: time is the step index times `dt`.

use param_schema::RangeError;
use platoon_msgs::{Header, PlatoonReference, PlatoonState, Time, VehicleState};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::arbiter::{check_speeds, SpeedsError};
use crate::channel::{ChannelParams, Link, Order, Orders, Plan};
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
    /// The links between the controller and the followers (ideal by default), seeded by
    /// `seed` ([`crate::channel`]).
    pub channel: ChannelParams,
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
            channel: ChannelParams::default(),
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
    /// The actuator error model of each follower.
    error_models: Vec<ErrorModel>,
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
    /// Each follower's command link.
    links: Vec<Link<Order>>,
    /// What each follower holds from its controller.
    held: Vec<Orders>,
    /// Each follower's state link to the controller.
    state_links: Vec<Link<VehicleState>>,
    /// The newest state of each follower the controller has.
    received: Vec<VehicleState>,
}

/// The topic of the state as the controllers receive it, where the state links are not
/// ideal (they remap `platoon/state`, the ground truth, to it).
pub const RECEIVED_STATE: &str = "platoon/state_received";

/// Stream of follower `i`'s state link: apart from the command links' streams `i`.
const STATE_STREAMS: u64 = 1 << 32;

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
        let error_models = params.error_model.per_follower(n)?;
        let available = scenario.len().saturating_sub(params.preview_steps) as u64;
        let steps = if params.steps == 0 { available } else { params.steps };
        if steps == 0 || steps > available {
            return Err(parameter_error(
                "steps",
                params.steps,
                format!("[1, {available}] for a reference of {} rows and preview_steps {} (0 = all)", scenario.len(), params.preview_steps),
            ));
        }
        params.channel.check().map_err(|e| RangeError { key: format!("channel.{}", e.key), ..e })?;
        let vehicles = scenario.followers.iter().map(|t| t.at(0)).collect();
        let start_speed: Vec<f64> = scenario.followers.iter().map(|t| t.speed_mps[0]).collect();
        // Before any command arrives a follower holds its speed.
        let held = start_speed.iter().map(|&v| Orders::new(v)).collect();
        let seed = u64::from(params.seed);
        let links = (0..n as u64).map(|i| Link::new(params.channel.command, seed, i)).collect();
        let state_links = (0..n as u64).map(|i| Link::new(params.channel.state, seed, STATE_STREAMS + i)).collect();
        let mut sim = Self {
            links,
            held,
            state_links,
            received: Vec::new(),
            noise: NumpyLegacyNormal::new(params.seed),
            params,
            tau_s,
            error_models,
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
        };
        // The controller knows the platoon it starts with.
        sim.received = sim.state().vehicles;
        Ok(sim)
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

    /// [`SimCore::stamp`] in seconds, as the links time their messages
    /// ([`crate::channel::Link::send`]): a latency of whole steps arrives at a step's start.
    fn time_s(&self, step: u64) -> f64 {
        crate::channel::whole_nanoseconds(self.stamp(step).to_nanos() as f64 * 1e-9)
    }

    /// The header of the current step's messages.
    fn header(&self) -> Header {
        Header { stamp: self.stamp(self.step), frame_id: "platoon".into() }
    }

    pub fn state(&self) -> PlatoonState {
        PlatoonState {
            header: self.header(),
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
                    safety_braked: self.safety.lowered().get(i).copied().unwrap_or(false),
                    stale: false,
                    measured: self.stamp(self.step),
                })
                .collect(),
        }
    }

    /// The state as the controller has it where the state links delay or lose states: of
    /// each follower the newest that came over its state link, `measured` when it was,
    /// `stale` where nothing newer came since the previous step. None where they are ideal:
    /// the controller has the ground truth ([`SimCore::state`]).
    pub fn received_state(&self) -> Option<PlatoonState> {
        (!self.params.channel.state_is_ideal()).then(|| PlatoonState { header: self.header(), step: self.step, vehicles: self.received.clone() })
    }

    /// Sends every follower's state of the current step on its link and takes in what has
    /// arrived by now.
    fn exchange_states(&mut self) {
        let now_s = self.time_s(self.step);
        let state = self.state();
        for (i, (link, v)) in self.state_links.iter_mut().zip(state.vehicles).enumerate() {
            link.send(now_s, self.params.channel.is_out(i as u32 + 1, now_s), v);
            self.received[i].stale = true;
            if let Some(d) = link.deliver_by(now_s).pop() {
                self.received[i] = d.content;
            }
        }
    }

    /// States the links carried to the controller so far, and those lost.
    pub fn states_sent_lost(&self) -> (u64, u64) {
        Link::sent_lost(&self.state_links)
    }

    /// Reference for steps `step .. step + preview_steps`.
    pub fn reference(&self) -> PlatoonReference {
        self.scenario.reference(self.step, self.params.preview_steps, self.header())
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

    /// Commands sent on the links so far, and those lost (by the loss models or an outage).
    pub fn commands_sent_lost(&self) -> (u64, u64) {
        Link::sent_lost(&self.links)
    }

    /// What each follower executes during the current step, (physics, residual) [m/s]:
    /// sends this step's `orders` on the links, then the time average over the step of what
    /// the orders it holds and those that arrive within the step give for it, each from its
    /// arrival on (equation (1) takes the actuator's speed over a step; a command arriving
    /// mid-step acts for the rest of it).
    fn through_links(&mut self, orders: Vec<Order>) -> (Vec<f64>, Vec<f64>) {
        let dt = self.scenario.dt_s;
        let (step, decel) = (self.step, self.params.channel.stop_decel_mps2);
        let (start_s, end_s) = (self.time_s(step), self.time_s(step + 1));
        let mut out = (Vec::with_capacity(orders.len()), Vec::with_capacity(orders.len()));
        for (i, ((link, held), order)) in self.links.iter_mut().zip(&mut self.held).zip(orders).enumerate() {
            link.send(start_s, self.params.channel.is_out(i as u32 + 1, start_s), order);
            let mut segments = vec![(start_s, held.at(step, dt, decel))];
            for d in link.deliver_before(end_s) {
                held.push(d.content);
                let now = held.at(step, dt, decel);
                if now != segments[segments.len() - 1].1 {
                    segments.push((d.arrival_s.max(start_s), now));
                }
            }
            // One command over the whole step is that command, to the bit.
            let (physics, residual) = match segments.as_slice() {
                [.., (at, only)] if *at == start_s => *only,
                _ => {
                    let mut sum = (0.0, 0.0);
                    for (k, &(from_s, (p, r))) in segments.iter().enumerate() {
                        let to_s = segments.get(k + 1).map_or(end_s, |s| s.0);
                        let w = (to_s - from_s) / dt;
                        sum = (sum.0 + w * p, sum.1 + w * r);
                    }
                    sum
                }
            };
            out.0.push(physics);
            out.1.push(residual);
        }
        out
    }

    /// Applies `physics + residual` (the residual may be absent) as the speed command of the
    /// current step to every follower and advances one step. An invalid command is refused
    /// and leaves the simulation as it was.
    pub fn apply(&mut self, physics_mps: &[f64], residual_mps: Option<&[f64]>) -> Result<(), SimError> {
        self.apply_planned(physics_mps, residual_mps, None)
    }

    /// As [`SimCore::apply`], with the controller's `plan` ([`Plan`]) where it sent one: over
    /// ideal links the physics command of this step applies, over others what the newest
    /// command that arrived gives for each step.
    pub fn apply_planned(&mut self, physics_mps: &[f64], residual_mps: Option<&[f64]>, plan: Option<&Plan>) -> Result<(), SimError> {
        if self.is_finished() {
            return Err(SimError::Finished { steps: self.steps });
        }
        let n = self.vehicles.len();
        for speeds in std::iter::once(physics_mps).chain(residual_mps) {
            check_speeds(speeds, n).map_err(|source| SimError::Command { step: self.step, source })?;
        }
        if let Some(plan) = plan {
            plan.check(n).map_err(|source| SimError::Command { step: self.step, source })?;
        }
        let dt = self.scenario.dt_s;
        let residuals: Vec<f64> = (0..n).map(|i| residual_mps.map_or(0.0, |r| r[i])).collect();
        let (physics, residuals) = if self.params.channel.is_ideal() {
            (physics_mps.to_vec(), residuals)
        } else {
            let orders = (0..n)
                .map(|i| match plan {
                    Some(p) => Order { first_step: p.first_step, physics_mps: p.of(i, n).to_vec(), residual_mps: residuals[i], hold: false },
                    None => Order { first_step: self.step, physics_mps: vec![physics_mps[i]], residual_mps: residuals[i], hold: true },
                })
                .collect();
            self.through_links(orders)
        };
        let commands: Vec<f64> = physics.iter().zip(&residuals).map(|(p, r)| p + r).collect();
        let commands = self.safety.limit(&commands, self.leader_now(), &self.followers_now(), Timing { period_s: dt, delay_s: 0.0 });
        for (i, &command) in commands.iter().enumerate() {
            // The reference code converts speed + residual to a motor command and back.
            let motor = self.params.motor;
            let q = motor.to_speed(motor.to_motor(command));
            let s = self.error_models[i].apply(q, &mut self.noise);
            let (next, limited) = self.vehicles[i].braked_step(s, dt, self.tau_s[i], self.params.braking_limit_mps2);
            self.braking_limited += u64::from(limited);
            self.vehicles[i] = next;
            self.actuator_speed_mps[i] = s;
            self.applied_command_mps[i] = command;
            self.residual_mps[i] = residuals[i];
        }
        self.step += 1;
        // The states of the run (the one after the last step is never published).
        if !self.is_finished() {
            let positions: Vec<f64> = self.vehicles.iter().map(|v| v.position_m).collect();
            self.gaps.observe(self.scenario.leader.position_m[self.step as usize], &positions);
            if !self.params.channel.state_is_ideal() {
                self.exchange_states();
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::channel::LinkParams;
    use crate::vehicle::{ErrorModelKind, VehicleErrors};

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

    /// One follower at 10 m/s, 1 km behind a leader at 10 m/s, on an ideal actuator, with
    /// `channel` as its links.
    fn cruising(channel: ChannelParams) -> SimCore {
        let speeds = vec![vec![10.0; 100], vec![10.0; 100]];
        let scenario = Scenario::from_speeds("test".into(), 0.1, speeds, &[1000.0, 0.0]).unwrap();
        let params = SimParams { error_model: ErrorModel { kind: ErrorModelKind::None, ..Default::default() }, channel, ..Default::default() };
        SimCore::new(params, scenario).unwrap()
    }

    /// The commands the follower executed at steps 0..n, given `command(k)` at step k.
    fn executed(sim: &mut SimCore, n: u64, command: impl Fn(u64) -> f64) -> Vec<f64> {
        (0..n)
            .map(|k| {
                sim.apply(&[command(k)], None).unwrap();
                sim.state().vehicles[0].applied_command_mps
            })
            .collect()
    }

    #[test]
    fn a_late_command_acts_from_its_arrival_within_the_step_and_a_lost_one_is_held() {
        let link = |latency_s, loss| ChannelParams { command: LinkParams { latency_s, loss, ..Default::default() }, ..Default::default() };
        let step_up = |k: u64| if k < 5 { 10.0 } else { 12.0 };
        // 0.25 s: the command of step 5 (sent at 0.5 s) arrives halfway through step 7.
        let late = executed(&mut cruising(link(0.25, 0.0)), 10, step_up);
        let expected = [10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 11.0, 12.0, 12.0];
        assert!(late.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-12), "{late:?}");
        // Exactly one step late: one step's delay.
        let one = executed(&mut cruising(link(0.1, 0.0)), 10, step_up);
        assert!(one.iter().zip((0..10).map(|k| step_up(k.max(1) - 1))).all(|(a, b)| (a - b).abs() < 1e-12), "{one:?}");
        // Nothing arrives: the follower holds its speed.
        let mut lost = cruising(link(0.0, 1.0));
        assert_eq!(executed(&mut lost, 10, step_up), [10.0; 10]);
        assert_eq!(lost.commands_sent_lost(), (10, 10));
        // Its links down from 0.3 s to 0.6 s: the command of step 2 holds for steps 3 to 5.
        let out = ChannelParams { outages: crate::channel::Outages { vehicle: vec![1], start_s: vec![0.3], end_s: vec![0.6] }, ..Default::default() };
        let mut sim = cruising(out);
        let executed = executed(&mut sim, 8, |k| 10.0 + k as f64);
        assert_eq!(executed, [10.0, 11.0, 12.0, 12.0, 12.0, 12.0, 16.0, 17.0]);
        assert_eq!(sim.commands_sent_lost(), (8, 3));
    }

    #[test]
    fn a_follower_executes_its_plan_step_by_step_and_ramps_down_once_it_runs_out() {
        // Cut off from 0.1 s on: the plan of step 0 is all the follower gets.
        let out = crate::channel::Outages { vehicle: vec![1], start_s: vec![0.1], end_s: vec![9.0] };
        let mut sim = cruising(ChannelParams { outages: out, ..Default::default() });
        let mut executed = Vec::new();
        for k in 0..6 {
            let plan = Plan { first_step: k, speeds_mps: vec![11.0, 12.0, 13.0] };
            sim.apply_planned(&[11.0], None, Some(&plan)).unwrap();
            executed.push(sim.state().vehicles[0].applied_command_mps);
        }
        // Then 2 m/s^2 (stop_decel_mps2) down from the last entry, 0.2 m/s a step.
        let expected = [11.0, 12.0, 13.0, 12.8, 12.6, 12.4];
        assert!(executed.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-12), "{executed:?}");
        // A plan that starts later waits for its first step: until then the one before runs.
        let mut sim = cruising(ChannelParams { command: LinkParams { latency_s: 0.05, ..Default::default() }, ..Default::default() });
        let mut executed = Vec::new();
        for k in 0..4 {
            let plan = Plan { first_step: k + 1, speeds_mps: vec![20.0 + k as f64, 30.0 + k as f64] };
            sim.apply_planned(&[20.0 + k as f64], None, Some(&plan)).unwrap();
            executed.push(sim.state().vehicles[0].applied_command_mps);
        }
        assert_eq!(executed, [10.0, 20.0, 21.0, 22.0]);
        // A plan that does not fit the platoon is refused.
        let odd = Plan { first_step: 4, speeds_mps: vec![] };
        assert!(matches!(sim.apply_planned(&[1.0], None, Some(&odd)), Err(SimError::Command { step: 4, .. })));
    }

    #[test]
    fn the_controller_sees_each_state_as_late_as_its_link_brings_it_stamped_when_it_was_measured() {
        let speeds = vec![vec![10.0; 100], (0..100).map(|k| 10.0 + k as f64 * 0.1).collect()];
        let scenario = Scenario::from_speeds("test".into(), 0.1, speeds, &[1000.0, 0.0]).unwrap();
        let out = crate::channel::Outages { vehicle: vec![1], start_s: vec![0.75], end_s: vec![1.05] };
        let channel = ChannelParams { state: LinkParams { latency_s: 0.2, ..Default::default() }, outages: out, ..Default::default() };
        let params = SimParams { error_model: ErrorModel { kind: ErrorModelKind::None, ..Default::default() }, channel, ..Default::default() };
        let mut sim = SimCore::new(params, scenario).unwrap();
        let mut truth = vec![sim.state()];
        for k in 0..14 {
            let v = 10.0 + k as f64 * 0.1;
            sim.apply(&[v], None).unwrap();
            truth.push(sim.state());
            let seen = &sim.received_state().expect("a delaying state link").vehicles[0];
            let k = k + 1;
            // Two steps late (steps 1 and 2 still see step 0's, which the controller starts
            // with, stale); the states sent in the outage (steps 8 to 10) never come, so
            // steps 10 to 12 see step 7's, stale.
            let measured = match k {
                0..=2 => 0,
                10..=12 => 7,
                _ => k - 2,
            };
            let expected = VehicleState { stale: k <= 2 || (10..=12).contains(&k), ..truth[measured].vehicles[0].clone() };
            // (gap_ahead_m is NaN: compared as printed.)
            assert_eq!(format!("{seen:?}"), format!("{expected:?}"), "step {k}");
            assert_eq!(seen.measured, sim.stamp(measured as u64));
        }
        assert_eq!(sim.states_sent_lost(), (14, 3));
    }

    #[test]
    fn each_follower_of_a_heterogeneous_platoon_has_its_own_actuator() {
        // Three followers 1 km apart at 10 m/s: an exact actuator, the paper's affine one
        // without noise, and the quadratic one with its offset raised to +1 m/s.
        let speeds = vec![vec![10.0; 20]; 4];
        let scenario = Scenario::from_speeds("test".into(), 0.1, speeds, &[3000.0, 2000.0, 1000.0, 0.0]).unwrap();
        let per_vehicle = VehicleErrors {
            kind: vec![ErrorModelKind::None, ErrorModelKind::Affine, ErrorModelKind::Quadratic],
            offset_mps: vec![-3.0, -3.0, 1.0],
            noise_std_mps: vec![0.0; 3],
            ..Default::default()
        };
        let params = SimParams { error_model: ErrorModel { per_vehicle, ..Default::default() }, ..Default::default() };
        let mut sim = SimCore::new(params.clone(), scenario.clone()).unwrap();
        sim.apply(&[10.0; 3], None).unwrap();
        let s: Vec<f64> = sim.state().vehicles.iter().map(|v| v.actuator_speed_mps).collect();
        let want = [10.0, 1.1 * 10.0 - 3.0, 10.0 + 0.01 * 100.0 + 1.0];
        for (i, (s, want)) in s.iter().zip(want).enumerate() {
            assert!((s - want).abs() < 1e-9, "follower {}: actuator {s}, want {want}", i + 1);
        }
        // A list for another platoon is refused, naming it.
        let mut wrong = params;
        wrong.error_model.per_vehicle.affine_gain = vec![1.0, 1.2];
        let err = SimCore::new(wrong, scenario).unwrap_err().to_string();
        assert!(err.contains("error_model.per_vehicle.affine_gain") && err.contains("one per follower (3)"), "{err}");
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
