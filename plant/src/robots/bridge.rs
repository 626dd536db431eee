//! What `robot_bridge_node` computes, apart from its sockets and topics: its parameters,
//! the speed-to-duty map of equation (29), odometry from encoder telemetry, and the
//! reference the robots follow around the ring.

use crate::arbiter::{ResidualParams, TimingMode, TimingParams};
use crate::safety::{Follower, Lag, Leader, SafetyLayer, SafetyParams, Timing};
use crate::scenario::{Road, Scenario, ScenarioError};
use crate::vehicle::{MotorModel, VehicleKinematics};
use param_schema::RangeError;
use platoon_msgs::{Time, VehicleState};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::robots::emulator::TrackParams;
use crate::robots::link::{KeyError, LinkKey, Security};
use crate::robots::protocol::{Hello, Telemetry, MAX_DUTY};

/// The duty command (1/400 of full scale, as the firmware takes it) for `speed_mps`, by
/// equation (29) with `motor` in mm/s per unit duty and mm/s. The robots never reverse on
/// the ring: zero or negative speeds give zero duty.
pub fn duty(motor: &MotorModel, speed_mps: f64) -> i16 {
    if speed_mps.is_nan() || speed_mps <= 0.0 {
        return 0;
    }
    let u = motor.to_motor(speed_mps * 1000.0);
    (u * f64::from(MAX_DUTY)).round().clamp(0.0, f64::from(MAX_DUTY)) as i16
}

/// The reference: every robot follows a target speed (reached with a constant
/// acceleration from rest) at its starting gap, for a number of laps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ReferenceParams {
    /// Target speed of every robot.
    #[schemars(range(max = 2.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s"))]
    pub target_speed_mps: f64,
    /// Acceleration from rest to the target speed.
    #[schemars(range(max = 10.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s^2"))]
    pub acceleration_mps2: f64,
    /// Laps of the track the first robot drives.
    #[schemars(range(max = 1000.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "laps"))]
    pub laps: f64,
    /// Distance from the virtual leader to the first robot's front.
    #[schemars(range(max = 10.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m"))]
    pub leader_gap_m: f64,
    /// Steps of reference preview published with each state.
    #[schemars(range(min = 1, max = 1000), extend("x-unit" = "steps"))]
    pub preview_steps: usize,
}

impl Default for ReferenceParams {
    fn default() -> Self {
        Self { target_speed_mps: 0.3, acceleration_mps2: 0.2, laps: 10.0, leader_gap_m: 0.3, preview_steps: 6 }
    }
}

/// Reconnection to a robot that went away.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ReconnectParams {
    /// Longest wait for a TCP connection, and then for the robot's HELLO and first
    /// telemetry on it (a port held by something else that stays silent, or a robot that
    /// refused this PC's answer, is let go, with that reason).
    #[schemars(range(max = 60.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub connect_timeout_s: f64,
    /// First wait after a failure, doubled up to the maximum.
    #[schemars(range(max = 60.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub initial_backoff_s: f64,
    /// Longest wait between attempts; at least initial_backoff_s.
    #[schemars(range(max = 600.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub max_backoff_s: f64,
}

impl Default for ReconnectParams {
    fn default() -> Self {
        Self { connect_timeout_s: 1.0, initial_backoff_s: 0.1, max_backoff_s: 2.0 }
    }
}

/// How the bridge authenticates the robots (PROTOCOL.md).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LinkParams {
    /// Each robot's pre-shared key file (`platoon security create-robot-key FILE`, the
    /// same file as the robot's), one per entry of robot_addresses: every link speaks
    /// version 2, each frame authenticated, and a robot with another key is refused.
    pub key_files: Vec<String>,
    /// With no key_files: speak the unauthenticated version 1, for firmware without
    /// version 2. Whoever reaches the robots' network can then read and fake their
    /// telemetry and drive them.
    pub allow_version_1: bool,
}

/// Why the robots' links cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum LinkSetupError {
    #[error(transparent)]
    Range(#[from] RangeError),
    #[error("link.key_files[{index}] (robot at {address}): {source}")]
    Key { index: usize, address: String, source: KeyError },
}

/// Parameters of `robot_bridge_node`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct BridgeParams {
    /// TCP address of each robot in platoon order (`IP:port`); the bridge connects to
    /// these only.
    #[schemars(length(min = 1))]
    pub robot_addresses: Vec<String>,
    /// Arc position of each robot's front at start (encoders count from there), one per
    /// address.
    #[schemars(extend("items" = {"type": "number", "x-unit": "m"}))]
    pub robot_start_m: Vec<f64>,
    /// Length of a robot, front to back: robots whose fronts are this close touch, which
    /// the run's metrics count as a collision. A Zumo 32U4: 0.10.
    #[schemars(range(max = 1.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m"))]
    pub robot_length_m: f64,
    /// Control period. The paper's robots: 0.08.
    #[schemars(range(min = 0.01, max = 1.0), extend("x-unit" = "s"))]
    pub control_period_s: f64,
    /// Watchdog time sent with every command.
    #[schemars(range(min = 50, max = 5000), extend("x-unit" = "ms"))]
    pub watchdog_ms: u16,
    /// A robot whose telemetry is older than this is marked stale.
    #[schemars(range(max = 10.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub stale_after_s: f64,
    /// Speed estimates are differences over this many telemetry frames.
    #[schemars(range(min = 1, max = 50), extend("x-unit" = "frames"))]
    pub speed_window_frames: usize,
    /// The speed a robot settled at on its last command (the state's
    /// `actuator_speed_mps`, what the learner compares with the command) is the difference
    /// over this many of the newest frames, at most speed_window_frames: a Zumo settles
    /// within about 40 ms of a new duty, so over a 80 ms period the older frames still
    /// show the transient.
    #[schemars(range(min = 1, max = 50), extend("x-unit" = "frames"))]
    pub settled_speed_frames: usize,
    /// Equation (29) for the robots: `motor.alpha` in mm/s per unit duty (the paper:
    /// 615.4) and `motor.beta` in mm/s (the paper: 25).
    pub motor: MotorModel,
    pub track: TrackParams,
    pub reference: ReferenceParams,
    pub reconnect: ReconnectParams,
    pub link: LinkParams,
    /// Pacing, start-up and what happens when commands stop, as in `sim_node`; the robots
    /// run in real time only.
    pub timing: TimingParams,
    /// The learned residual, as in `sim_node`.
    pub residual: ResidualParams,
    /// The braking rule every command sent passes, as in `sim_node`, on the robots'
    /// odometry; ahead of the first robot is the last one, a lap on. Positions are the
    /// robots' fronts: `gap_min_m` includes a robot's length (above robot_length_m).
    pub safety: SafetyParams,
    /// The robots' speed lag as the braking rule models it: a first-order lag in continuous
    /// time (a Zumo settles within about 40 ms of a new duty). Take it no longer than the
    /// robots' own: a shorter lag makes the rule safer, a longer one less safe.
    #[schemars(range(max = 1.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub safety_lag_s: f64,
    /// The longest a command takes to reach a robot (TCP, the Wi-Fi link), as the braking
    /// rule allows for it: the previous command may act this long, and the new one this
    /// much beyond the period. In one process (`--in-process`) the links are ideal.
    #[schemars(range(min = 0.0, max = 1.0), extend("x-unit" = "s"))]
    pub safety_link_delay_s: f64,
}

impl Default for BridgeParams {
    fn default() -> Self {
        Self {
            robot_addresses: vec!["127.0.0.1:47001".into()],
            robot_start_m: vec![0.0],
            robot_length_m: 0.10,
            control_period_s: 0.08,
            watchdog_ms: 300,
            stale_after_s: 0.25,
            speed_window_frames: 4,
            settled_speed_frames: 2,
            motor: MotorModel::default(),
            track: TrackParams::default(),
            reference: ReferenceParams::default(),
            reconnect: ReconnectParams::default(),
            link: LinkParams::default(),
            timing: TimingParams { mode: TimingMode::RealTime, startup_timeout_s: 30.0, ..TimingParams::default() },
            residual: ResidualParams { enabled: false, timeout_s: 0.03 },
            safety: SafetyParams { gap_min_m: 0.15, max_decel_mps2: 2.0 },
            safety_lag_s: 0.01,
            safety_link_delay_s: 0.01,
        }
    }
}

impl BridgeParams {
    /// Every value within its schema's range, and the values that depend on each other
    /// consistent.
    pub fn validate(&self) -> Result<(), RangeError> {
        param_schema::check(self)?;
        let bad = |key: &str, value: String, allowed: &str| Err(RangeError { key: key.into(), value, allowed: allowed.into() });
        if self.settled_speed_frames > self.speed_window_frames {
            return bad("settled_speed_frames", self.settled_speed_frames.to_string(), "at most speed_window_frames");
        }
        if self.reconnect.max_backoff_s < self.reconnect.initial_backoff_s {
            return bad("reconnect.max_backoff_s", format!("{:?}", self.reconnect.max_backoff_s), "at least reconnect.initial_backoff_s");
        }
        if self.timing.mode != TimingMode::RealTime {
            return bad("timing.mode", "lockstep".into(), "real_time: robots do not wait for their commands");
        }
        if self.safety.gap_min_m <= self.robot_length_m {
            return bad(
                "safety.gap_min_m",
                format!("{:?}", self.safety.gap_min_m),
                "above robot_length_m: the braking rule's distance is between the robots' fronts",
            );
        }
        if self.robot_addresses.len() != self.robot_start_m.len() {
            return bad("robot_start_m", format!("{:?}", self.robot_start_m), "one start position per entry of robot_addresses");
        }
        if let Some(a) = self.robot_addresses.iter().find(|a| a.parse::<std::net::SocketAddr>().is_err()) {
            return bad("robot_addresses", a.clone(), "IP:port, e.g. 127.0.0.1:47001");
        }
        let keys = &self.link.key_files;
        if !keys.is_empty() && keys.len() != self.robot_addresses.len() {
            return bad("link.key_files", format!("{keys:?}"), "one key file per entry of robot_addresses");
        }
        if !keys.is_empty() && self.link.allow_version_1 {
            return bad("link.allow_version_1", "true".into(), "false where link.key_files are given: a robot with a key speaks version 2 only");
        }
        Ok(())
    }

    /// How the link to each robot speaks: version 2 with its key, read from
    /// `link.key_files`, or version 1 where `link.allow_version_1` allows it.
    pub fn link_securities(&self) -> Result<Vec<Security>, LinkSetupError> {
        if self.link.key_files.is_empty() {
            if !self.link.allow_version_1 {
                return Err(RangeError {
                    key: "link.key_files".into(),
                    value: "[]".into(),
                    allowed: "one key file per robot (`platoon security create-robot-key FILE`), or link.allow_version_1: true for firmware that speaks the unauthenticated version 1 only".into(),
                }
                .into());
            }
            return Ok(vec![Security::Version1; self.robot_addresses.len()]);
        }
        self.link
            .key_files
            .iter()
            .zip(&self.robot_addresses)
            .enumerate()
            .map(|(index, (file, address))| {
                LinkKey::load(std::path::Path::new(file)).map(Security::Version2).map_err(|source| LinkSetupError::Key {
                    index,
                    address: address.clone(),
                    source,
                })
            })
            .collect()
    }

    /// Steps of a run: the ramp to the target speed, then the laps at it.
    pub fn steps(&self) -> usize {
        let r = &self.reference;
        let distance = r.laps * self.track.length_m();
        let ramp_s = r.target_speed_mps / r.acceleration_mps2;
        let ramp_m = r.target_speed_mps * ramp_s / 2.0;
        let duration_s = if distance <= ramp_m { (2.0 * distance / r.acceleration_mps2).sqrt() } else { ramp_s + (distance - ramp_m) / r.target_speed_mps };
        (duration_s / self.control_period_s).ceil() as usize
    }

    /// The reference of the run (with `preview_steps` rows to spare at the end): the virtual
    /// leader `leader_gap_m` ahead of the first robot, every vehicle at the same speed, on
    /// the ring (ahead of the first robot is the last, a lap on).
    pub fn scenario(&self) -> Result<Scenario, ScenarioError> {
        let r = &self.reference;
        let rows = self.steps() + r.preview_steps;
        let speed: Vec<f64> = (0..rows).map(|k| (k as f64 * self.control_period_s * r.acceleration_mps2).min(r.target_speed_mps)).collect();
        let mut starts = vec![self.robot_start_m[0] + r.leader_gap_m];
        starts.extend(&self.robot_start_m);
        let scenario = Scenario::from_speeds("robot ring reference".into(), self.control_period_s, vec![speed; starts.len()], &starts)?;
        Ok(Scenario { road: Road { ring_length_m: Some(self.track.length_m()), vehicle_length_m: self.robot_length_m }, ..scenario })
    }
}

/// Position, speed and acceleration of one robot from its encoder telemetry.
#[derive(Debug, Clone)]
pub struct Odometry {
    start_m: f64,
    metres_per_count: f64,
    window: usize,
    /// Recent (robot time [s], position [m]), oldest first.
    history: std::collections::VecDeque<(f64, f64)>,
    /// Recent speed estimates (time [s], speed [m/s]), oldest first, for the acceleration
    /// over the same window as the speed (differences of overlapping windows 20 ms apart
    /// would be mostly quantization noise).
    speeds: std::collections::VecDeque<(f64, f64)>,
    settled_frames: usize,
    pub speed_mps: f64,
    /// Speed over the newest `settled_frames` frames [m/s].
    pub settled_speed_mps: f64,
    pub acceleration_mps2: f64,
    pub position_m: f64,
    /// Distance to the robot ahead [m], NaN when out of the sensor's range.
    pub gap_ahead_m: f64,
}

impl Odometry {
    /// For a robot that said `hello`, starting at `start_m`, estimating the speed over
    /// `window` frames and the settled speed over the newest `settled_frames` of them.
    pub fn new(hello: &Hello, start_m: f64, window: usize, settled_frames: usize) -> Self {
        let wheel_m = f64::from(hello.wheel_diameter_um) * 1e-6;
        let counts = f64::from(hello.counts_per_rev_x100) / 100.0;
        Self {
            start_m,
            metres_per_count: std::f64::consts::PI * wheel_m / counts,
            window: window.max(1),
            settled_frames: settled_frames.clamp(1, window.max(1)),
            history: Default::default(),
            speeds: Default::default(),
            speed_mps: 0.0,
            settled_speed_mps: 0.0,
            acceleration_mps2: 0.0,
            position_m: start_m,
            gap_ahead_m: f64::NAN,
        }
    }

    /// Takes in one telemetry frame. Encoder counts are the mean of both sides.
    pub fn update(&mut self, t: &Telemetry) {
        let counts = (f64::from(t.left_counts) + f64::from(t.right_counts)) / 2.0;
        let time_s = f64::from(t.time_ms) / 1e3;
        self.position_m = self.start_m + counts * self.metres_per_count;
        self.gap_ahead_m = if t.ir_distance_mm == 0 { f64::NAN } else { f64::from(t.ir_distance_mm) / 1e3 };
        if self.history.back().is_some_and(|(t0, _)| time_s <= *t0) {
            return; // a repeated or reordered frame carries no new motion
        }
        self.history.push_back((time_s, self.position_m));
        while self.history.len() > self.window + 1 {
            self.history.pop_front();
        }
        let settled_from = self.history.len().saturating_sub(self.settled_frames + 1);
        if let (Some(&(t0, p0)), Some(&(t1, p1))) = (self.history.get(settled_from), self.history.back()) {
            if t1 > t0 {
                self.settled_speed_mps = (p1 - p0) / (t1 - t0);
            }
        }
        if let (Some(&(t0, p0)), Some(&(t1, p1))) = (self.history.front(), self.history.back()) {
            if t1 > t0 {
                self.speed_mps = (p1 - p0) / (t1 - t0);
                // The speed estimate belongs to the middle of its window.
                self.speeds.push_back(((t0 + t1) / 2.0, self.speed_mps));
                while self.speeds.len() > self.window + 1 {
                    self.speeds.pop_front();
                }
                if let (Some(&(a0, v0)), Some(&(a1, v1))) = (self.speeds.front(), self.speeds.back()) {
                    if a1 > a0 {
                        self.acceleration_mps2 = (v1 - v0) / (a1 - a0);
                    }
                }
            }
        }
    }
}

/// The state-and-command bookkeeping of the bridge, apart from time and the wire: it
/// remembers what each robot was told, to report it in the next state, and passes every
/// command through the braking rule.
#[derive(Debug, Clone)]
pub struct BridgeCore {
    start_m: Vec<f64>,
    applied_mps: Vec<f64>,
    applied_residual_mps: Vec<f64>,
    safety: SafetyLayer,
    /// The ring's length [m]: the last robot is this much ahead of the first.
    lap_m: f64,
    lag: Lag,
    /// The speed of full duty, the most a robot can be told [m/s].
    full_duty_mps: f64,
}

/// When the commands of [`BridgeCore::apply`] act.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandTiming<'a> {
    /// How old each robot's newest telemetry is as its command is sent [s].
    pub telemetry_age_s: &'a [f64],
    /// The longest until the next commands are sent [s]: the control period, or more.
    pub period_s: f64,
    /// The longest a command takes to reach a robot (`safety_link_delay_s`; none in one
    /// process, whose links are ideal) [s].
    pub link_delay_s: f64,
}

impl BridgeCore {
    /// For the robots of `params` on its ring.
    pub fn new(params: &BridgeParams) -> Result<Self, RangeError> {
        let n = params.robot_start_m.len();
        Ok(Self {
            start_m: params.robot_start_m.clone(),
            applied_mps: vec![0.0; n],
            applied_residual_mps: vec![0.0; n],
            safety: SafetyLayer::new(params.safety).map_err(|e| RangeError { key: format!("safety.{}", e.key), ..e })?,
            lap_m: params.track.length_m(),
            lag: Lag::FirstOrder { tau_s: params.safety_lag_s },
            full_duty_mps: params.motor.to_speed(1.0) / 1000.0,
        })
    }

    /// The vehicles of this period's state, stamped `stamp`, from each robot's odometry
    /// (none before its HELLO) and whether its telemetry is fresh.
    pub fn vehicles(&self, robots: &[(Option<&Odometry>, bool)], stamp: &Time) -> Vec<VehicleState> {
        robots
            .iter()
            .enumerate()
            .map(|(i, &(o, fresh))| VehicleState {
                id: i as u32 + 1,
                position_m: o.map_or(self.start_m[i], |o| o.position_m),
                speed_mps: o.map_or(0.0, |o| o.speed_mps),
                acceleration_mps2: o.map_or(0.0, |o| o.acceleration_mps2),
                // What the robot settled at on the command of the previous period.
                actuator_speed_mps: o.map_or(0.0, |o| o.settled_speed_mps),
                applied_command_mps: self.applied_mps[i],
                residual_mps: self.applied_residual_mps[i],
                gap_ahead_m: o.map_or(f64::NAN, |o| o.gap_ahead_m),
                safety_braked: self.safety.lowered().get(i).copied().unwrap_or(false),
                stale: !fresh,
                measured: stamp.clone(),
            })
            .collect()
    }

    /// The speed each robot is told, the robots being as `vehicles` reports them: the
    /// physics command plus the residual (none: zero), lowered by the braking rule where
    /// it would close a gap below the rule's minimum; the rule takes the commands within
    /// what a duty can ask of a robot (zero to full duty). The rule takes each robot at the speed of its newest
    /// frames, moved on by the age of its telemetry, and the commands to act as `timing`
    /// says.
    pub fn apply(&mut self, vehicles: &[VehicleState], physics_mps: &[f64], residual_mps: Option<&[f64]>, timing: CommandTiming) -> &[f64] {
        let residual: Vec<f64> = (0..self.applied_mps.len()).map(|i| residual_mps.map_or(0.0, |r| r[i])).collect();
        let told: Vec<f64> = physics_mps.iter().zip(&residual).map(|(p, r)| p + r).collect();
        // The rule works on what a duty can do (a NaN is no command: zero, f64::max gives
        // the number); a command it keeps is reported as given.
        let within = |c: f64| c.max(0.0).min(self.full_duty_mps);
        let commands: Vec<f64> = told.iter().map(|&c| within(c)).collect();
        let followers: Vec<Follower> = vehicles
            .iter()
            .zip(timing.telemetry_age_s)
            .map(|(v, age_s)| {
                let speed_mps = v.actuator_speed_mps;
                Follower {
                    now: VehicleKinematics { position_m: v.position_m + speed_mps * age_s, speed_mps, acceleration_mps2: v.acceleration_mps2 },
                    lag: self.lag,
                    actuator_error_mps: v.actuator_speed_mps - within(v.applied_command_mps),
                    previous_actuator_mps: v.actuator_speed_mps,
                }
            })
            .collect();
        // Around the ring the first robot follows the last; a robot alone follows itself.
        // The last robot's command of this period is decided after the first's: it may be
        // a stop, which a Zumo carries out at once.
        let last = followers.last().map_or(VehicleKinematics { position_m: 0.0, speed_mps: 0.0, acceleration_mps2: 0.0 }, |f| f.now);
        let ahead = Leader::MayStopAtOnce(VehicleKinematics { position_m: last.position_m + self.lap_m, ..last });
        let rule = Timing { period_s: timing.period_s, delay_s: timing.link_delay_s };
        let limited = self.safety.limit(&commands, ahead, &followers, rule);
        self.applied_mps = told.iter().zip(commands.iter().zip(limited)).map(|(&c, (&w, l))| if l < w { l } else { c }).collect();
        self.applied_residual_mps = residual;
        &self.applied_mps
    }

    /// Follower-steps whose command the braking rule lowered.
    pub fn safety_interventions(&self) -> u64 {
        self.safety.interventions
    }

    pub fn safety(&self) -> &SafetyParams {
        self.safety.params()
    }

    /// The robots were stopped.
    pub fn stop(&mut self) {
        self.applied_mps.iter_mut().for_each(|a| *a = 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equation_29_turns_speeds_into_duties() {
        let m = MotorModel::default();
        // u = (300 - 25) / 615.4 = 0.4469 -> 178.7 of 400.
        assert_eq!(duty(&m, 0.3), 179);
        assert_eq!(duty(&m, 0.0), 0);
        assert_eq!(duty(&m, -0.2), 0);
        assert_eq!(duty(&m, 5.0), 400);
        assert_eq!(duty(&m, f64::NAN), 0);
    }

    #[test]
    fn odometry_follows_the_encoders() {
        let hello = Hello { robot_id: 1, firmware_version: 1, counts_per_rev_x100: 90972, wheel_diameter_um: 39000, challenge: [0; 16] };
        let mut o = Odometry::new(&hello, 1.5, 4, 2);
        let per_count = std::f64::consts::PI * 0.039 / 909.72;
        // 0.25 m/s accelerating by 0.5 m/s^2, a frame every 20 ms.
        for k in 0..=50u32 {
            let t = f64::from(k) * 0.02;
            let s = 0.25 * t + 0.25 * t * t;
            let counts = (s / per_count).floor() as i32;
            o.update(&Telemetry {
                seq: k,
                time_ms: k * 20,
                left_counts: counts,
                right_counts: counts,
                ir_distance_mm: 95,
                battery_mv: 5000,
                status: 0,
                ack_seq: 0,
            });
        }
        // At t = 1 s: speed 0.75 m/s (the window's centre lags 40 ms: 0.73), position 1.5 + 0.5;
        // the acceleration is constant.
        assert!((o.position_m - 2.0).abs() < 2.0 * per_count, "{}", o.position_m);
        assert!((o.speed_mps - 0.73).abs() < 0.01, "{}", o.speed_mps);
        assert!((o.acceleration_mps2 - 0.5).abs() < 0.1, "{}", o.acceleration_mps2);
        // Over the newest 2 frames the centre lags 20 ms: 0.74.
        assert!((o.settled_speed_mps - 0.74).abs() < 0.01, "{}", o.settled_speed_mps);
        assert_eq!(o.gap_ahead_m, 0.095);
    }

    #[test]
    fn the_reference_drives_the_laps_at_the_target_speed() {
        let p = BridgeParams { robot_addresses: vec!["127.0.0.1:1".into(); 3], robot_start_m: vec![0.6, 0.3, 0.0], ..Default::default() };
        p.validate().unwrap();
        let s = p.scenario().unwrap();
        let steps = p.steps();
        // 10 laps of 7.07 m at 0.3 m/s after a 1.5 s ramp: about 237 s.
        assert!((steps as f64 * 0.08 - (1.5 + (10.0 * p.track.length_m() - 0.225) / 0.3)).abs() < 0.1);
        assert_eq!(s.followers.len(), 3);
        let last = steps - 1;
        assert!((s.followers[0].position_m[last] - 0.6 - 10.0 * p.track.length_m()).abs() < 0.05);
        assert!((s.followers[0].position_m[last] - s.followers[1].position_m[last] - 0.3).abs() < 1e-9);
        assert_eq!(s.road, Road { ring_length_m: Some(p.track.length_m()), vehicle_length_m: 0.10 });
        let reference = s.reference(0, 1, Default::default());
        assert_eq!((reference.ring_length_m, reference.vehicle_length_m), (p.track.length_m(), 0.10));
        let bad = BridgeParams { robot_length_m: 0.15, ..p.clone() };
        assert_eq!(bad.validate().unwrap_err().key, "safety.gap_min_m");
        let bad = BridgeParams { robot_start_m: vec![], ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().key, "robot_start_m");
        let bad = BridgeParams { robot_addresses: vec!["robot.local".into()], ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().key, "robot_addresses");
        let bad = BridgeParams { timing: TimingParams { mode: TimingMode::Lockstep, ..p.timing.clone() }, ..p.clone() };
        assert_eq!(bad.validate().unwrap_err().key, "timing.mode");
    }

    #[test]
    fn the_braking_rule_lowers_a_command_that_would_run_a_robot_into_the_one_ahead() {
        let p = BridgeParams { robot_addresses: vec!["127.0.0.1:1".into(); 2], robot_start_m: vec![0.3, 0.0], ..Default::default() };
        let mut core = BridgeCore::new(&p).unwrap();
        let robot = |position_m: f64, speed_mps: f64| VehicleState {
            id: 1,
            position_m,
            speed_mps,
            acceleration_mps2: 0.0,
            actuator_speed_mps: speed_mps,
            applied_command_mps: speed_mps,
            residual_mps: 0.0,
            gap_ahead_m: f64::NAN,
            ..Default::default()
        };
        let fresh = CommandTiming { telemetry_age_s: &[0.0, 0.0], period_s: 0.08, link_delay_s: 0.01 };
        // At the start, 0.3 m apart and at rest: the reference's speeds pass unchanged; so
        // does what no duty gives, which the rule takes as full duty (equation (29):
        // 0.6404 m/s, 0.3 m ahead of a standing robot: kept) or zero.
        let apart = [robot(0.3, 0.0), robot(0.0, 0.0)];
        assert_eq!(core.apply(&apart, &[0.1, 0.1], None, fresh), [0.1, 0.1]);
        assert_eq!(core.apply(&apart, &[5.0, -1.0], None, fresh), [5.0, -1.0]);
        assert_eq!(core.safety_interventions(), 0);
        // The second robot 0.16 m behind the first at 0.4 m/s while the first stands: 0.5 m/s
        // would close the 0.15 m; the rule lowers it below what it drives now.
        let closing = [robot(0.3, 0.0), robot(0.14, 0.4)];
        let applied = core.apply(&closing, &[0.0, 0.5], Some(&[0.0, 0.1]), fresh).to_vec();
        assert_eq!(applied[0], 0.0);
        assert!(applied[1] < 0.4, "{applied:?}");
        assert_eq!(core.safety_interventions(), 1);
        // The state reports what was applied, the residual as given, and which was braked.
        let v = core.vehicles(&[(None, true), (None, true)], &Time::default());
        assert_eq!((v[1].applied_command_mps, v[1].residual_mps), (applied[1], 0.1));
        assert_eq!((v[0].safety_braked, v[1].safety_braked), (false, true));
        // 0.25 m behind at 0.4 m/s, told to keep it: 32 mm in the period, 40 mm braking at
        // 2 m/s^2 and 4 mm over the link leave more than 0.15 m; from telemetry 0.1 s old
        // the robot is 40 mm nearer, and the rule lowers the command.
        let behind = [robot(0.3, 0.0), robot(0.05, 0.4)];
        assert_eq!(core.apply(&behind, &[0.0, 0.4], None, fresh)[1], 0.4);
        let old = CommandTiming { telemetry_age_s: &[0.1, 0.1], ..fresh };
        assert!(core.apply(&behind, &[0.0, 0.4], None, old)[1] < 0.4);
        assert_eq!(core.safety_interventions(), 2);
    }

    #[test]
    fn the_links_speak_version_2_with_a_key_per_robot_and_version_1_only_when_allowed() {
        let p = BridgeParams { robot_addresses: vec!["127.0.0.1:1".into(), "127.0.0.1:2".into()], robot_start_m: vec![0.3, 0.0], ..Default::default() };
        let Err(LinkSetupError::Range(e)) = p.link_securities() else { panic!("no keys, no version 1") };
        assert!(e.key == "link.key_files" && e.allowed.contains("create-robot-key") && e.allowed.contains("allow_version_1"), "{e}");
        let v1 = BridgeParams { link: LinkParams { key_files: vec![], allow_version_1: true }, ..p.clone() };
        assert!(v1.link_securities().unwrap().iter().all(|s| s.version() == 1));
        let dir = tempfile::tempdir().unwrap();
        let files: Vec<String> = (1..=2).map(|i| dir.path().join(format!("r{i}.key")).display().to_string()).collect();
        let keys: Vec<LinkKey> = files.iter().map(|f| LinkKey::create(std::path::Path::new(f)).unwrap()).collect();
        let v2 = BridgeParams { link: LinkParams { key_files: files.clone(), allow_version_1: false }, ..p.clone() };
        v2.validate().unwrap();
        let got: Vec<LinkKey> = v2
            .link_securities()
            .unwrap()
            .into_iter()
            .map(|s| match s {
                Security::Version2(k) => k,
                Security::Version1 => panic!("version 1"),
            })
            .collect();
        assert_eq!(got, keys);
        let one_short = BridgeParams { link: LinkParams { key_files: files[..1].to_vec(), allow_version_1: false }, ..p.clone() };
        assert_eq!(one_short.validate().unwrap_err().key, "link.key_files");
        let both = BridgeParams { link: LinkParams { key_files: files.clone(), allow_version_1: true }, ..p.clone() };
        assert_eq!(both.validate().unwrap_err().key, "link.allow_version_1");
        let missing = BridgeParams { link: LinkParams { key_files: vec![files[0].clone(), "/nonexistent/r2.key".into()], allow_version_1: false }, ..p };
        let e = missing.link_securities().unwrap_err().to_string();
        assert!(e.starts_with("link.key_files[1] (robot at 127.0.0.1:2): cannot read the robot key /nonexistent/r2.key"), "{e}");
    }
}
