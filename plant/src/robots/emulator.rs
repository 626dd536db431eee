//! Emulated Zumo 32U4 robots on a ring track: the longitudinal physics a real Zumo has and
//! equation (29) lacks (driver dead band, back-EMF, Coulomb and viscous friction, battery
//! sag and internal resistance, encoder quantization, a noisy and range-limited IR sensor),
//! scheduled disturbances, and the firmware's watchdog and speed loop. Pure and seeded: the
//! same configuration, seed and command sequence give the same telemetry.

use param_schema::RangeError;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::robots::protocol::{status, Command, Hello, MotorMode, Telemetry, MAX_DUTY};

/// The ring track the robots follow (their line).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct TrackParams {
    /// Inner radius of the ring. The paper's track: 1.10 m.
    #[schemars(range(max = 100.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m"))]
    pub inner_radius_m: f64,
    /// Track width; the robots follow its centre line. The paper's: 0.05 m.
    #[schemars(range(min = 0.0, max = 10.0), extend("x-unit" = "m"))]
    pub width_m: f64,
}

impl Default for TrackParams {
    fn default() -> Self {
        Self { inner_radius_m: 1.10, width_m: 0.05 }
    }
}

impl TrackParams {
    /// Length of the centre line [m].
    pub fn length_m(&self) -> f64 {
        2.0 * std::f64::consts::PI * (self.inner_radius_m + self.width_m / 2.0)
    }
}

/// One DC gearmotor with its driver, at the wheel (gearbox included).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MotorParams {
    /// Back-EMF constant at the wheel [V s/rad] (75:1 HP: free run 400 RPM at 6 V).
    pub back_emf_v_s_per_rad: f64,
    /// Torque constant at the wheel [N m/A].
    pub torque_constant_nm_per_a: f64,
    /// Winding resistance [ohm] (stall current 1.6 A at 6 V).
    #[schemars(extend("exclusiveMinimum" = 0.0, "x-unit" = "ohm"))]
    pub resistance_ohm: f64,
    /// Gearbox efficiency [-].
    pub gear_efficiency: f64,
    /// Duties below this fraction of full scale give no voltage (driver dead band) [-].
    pub dead_band: f64,
}

impl Default for MotorParams {
    fn default() -> Self {
        Self { back_emf_v_s_per_rad: 0.143, torque_constant_nm_per_a: 0.143, resistance_ohm: 3.75, gear_efficiency: 0.75, dead_band: 0.05 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct BatteryParams {
    /// Open-circuit voltage when full [V] (4 NiMH AA cells).
    pub full_v: f64,
    /// Open-circuit voltage lost per second of running [V/s].
    pub sag_v_per_s: f64,
    /// Internal resistance [ohm]: the voltage drops while the motors draw current.
    pub internal_resistance_ohm: f64,
    /// Below this the low-battery bit is set [V].
    pub low_v: f64,
}

impl Default for BatteryParams {
    fn default() -> Self {
        Self { full_v: 5.2, sag_v_per_s: 0.0004, internal_resistance_ohm: 0.4, low_v: 4.0 }
    }
}

/// The Sharp GP2Y0A51SK0F distance sensor at the front.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct IrParams {
    /// Measuring range [m].
    pub min_m: f64,
    pub max_m: f64,
    /// Standard deviation of the reading [m].
    pub noise_std_m: f64,
}

impl Default for IrParams {
    fn default() -> Self {
        Self { min_m: 0.02, max_m: 0.15, noise_std_m: 0.003 }
    }
}

/// A Zumo 32U4 with 75:1 HP gearmotors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ZumoParams {
    /// [kg]
    #[schemars(extend("exclusiveMinimum" = 0.0, "x-unit" = "kg"))]
    pub mass_kg: f64,
    /// [m]
    pub length_m: f64,
    /// [m]
    #[schemars(extend("exclusiveMinimum" = 0.0, "x-unit" = "m"))]
    pub wheel_diameter_m: f64,
    /// Encoder counts per wheel revolution [counts] (12 CPR x 75.81).
    #[schemars(extend("exclusiveMinimum" = 0.0, "x-unit" = "counts"))]
    pub counts_per_rev: f64,
    /// Rolling and track resistance independent of speed [N].
    pub coulomb_friction_n: f64,
    /// Resistance per unit speed [N s/m].
    pub viscous_friction_n_s_per_m: f64,
    pub motor: MotorParams,
    pub battery: BatteryParams,
    pub ir: IrParams,
    /// Firmware speed loop (mode 1): duty per RPM of error, and per RPM-second [1/RPM],
    /// [1/(RPM s)].
    pub speed_loop_kp: f64,
    pub speed_loop_ki: f64,
}

impl Default for ZumoParams {
    fn default() -> Self {
        Self {
            mass_kg: 0.28,
            length_m: 0.10,
            wheel_diameter_m: 0.039,
            counts_per_rev: 909.72,
            coulomb_friction_n: 0.12,
            viscous_friction_n_s_per_m: 0.25,
            motor: MotorParams::default(),
            battery: BatteryParams::default(),
            ir: IrParams::default(),
            speed_loop_kp: 0.004,
            speed_loop_ki: 0.02,
        }
    }
}

/// Something that happens to the robots during a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Disturbance {
    /// Friction times `factor` on the arc [start_m, end_m) of the centre line, for all robots.
    FrictionPatch { start_m: f64, end_m: f64, factor: f64 },
    /// `extra_kg` loaded on robot `robot` (all robots when absent) from `at_s` on.
    Payload { at_s: f64, extra_kg: f64, robot: Option<u8> },
    /// The battery of robot `robot` (all when absent) loses `drop_v` at `at_s`.
    BatteryDrop { at_s: f64, drop_v: f64, robot: Option<u8> },
}

/// Where one robot starts, and how it speaks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    pub id: u8,
    /// TCP port on the listen address (0: any free port, printed at start).
    pub port: u16,
    /// Arc position of the robot's front on the centre line at start [m].
    pub start_m: f64,
    /// The robot's pre-shared key (`platoon security create-robot-key FILE`): it speaks
    /// version 2 of the link, authenticated. Without one it speaks version 1, which anyone
    /// who reaches its port can drive.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key_file: Option<std::path::PathBuf>,
}

/// Everything `zumo_emulator` needs, read from one YAML file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct EmulatorConfig {
    /// Seed of the sensor noise.
    pub seed: u64,
    /// Address the robots listen on (loopback unless told otherwise).
    pub listen_address: String,
    /// Physics step.
    #[schemars(range(min = 1e-4, max = 0.01), extend("x-unit" = "s"))]
    pub step_s: f64,
    /// Telemetry period.
    #[schemars(range(min = 0.005, max = 1.0), extend("x-unit" = "s"))]
    pub telemetry_period_s: f64,
    /// Watchdog before the first command [s].
    pub initial_watchdog_s: f64,
    pub firmware_version: u16,
    pub track: TrackParams,
    pub zumo: ZumoParams,
    /// At least one, with distinct ids.
    #[schemars(length(min = 1))]
    pub robots: Vec<RobotSpec>,
    pub disturbances: Vec<Disturbance>,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            listen_address: "127.0.0.1".into(),
            step_s: 0.001,
            telemetry_period_s: 0.02,
            initial_watchdog_s: 0.5,
            firmware_version: 1,
            track: TrackParams::default(),
            zumo: ZumoParams::default(),
            robots: vec![RobotSpec { id: 1, port: 47001, start_m: 0.0, key_file: None }],
            disturbances: Vec::new(),
        }
    }
}

/// A value of the emulator's configuration out of its range.
pub type ConfigError = RangeError;

/// Why an emulator configuration file was refused.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("cannot read {path}: {source}")]
    Read { path: std::path::PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: std::path::PathBuf, message: String },
    #[error("{path}: {source}")]
    Invalid { path: std::path::PathBuf, source: ConfigError },
}

impl EmulatorConfig {
    /// Reads and validates a YAML configuration.
    pub fn load(path: &std::path::Path) -> Result<Self, LoadError> {
        let text = std::fs::read_to_string(path).map_err(|source| LoadError::Read { path: path.to_owned(), source })?;
        let mut config: Self = serde_yaml_ng::from_str(&text).map_err(|e| LoadError::Parse { path: path.to_owned(), message: e.to_string() })?;
        // Key files are named relative to the configuration's folder.
        let folder = path.parent().unwrap_or(std::path::Path::new("."));
        for key in config.robots.iter_mut().filter_map(|r| r.key_file.as_mut()) {
            *key = folder.join(&*key);
        }
        config.validate().map_err(|source| LoadError::Invalid { path: path.to_owned(), source })?;
        Ok(config)
    }

    /// The default robots, one at each of `start_m` (ids 1, 2, ...).
    pub fn with_robots_at(start_m: &[f64]) -> Self {
        let robots = start_m.iter().enumerate().map(|(i, &start_m)| RobotSpec { id: i as u8 + 1, port: 0, start_m, key_file: None }).collect();
        Self { robots, ..Self::default() }
    }

    /// Every value within its schema's range, and distinct robot ids.
    pub fn validate(&self) -> Result<(), ConfigError> {
        param_schema::check(self)?;
        let mut ids: Vec<u8> = self.robots.iter().map(|r| r.id).collect();
        ids.sort_unstable();
        if ids.windows(2).any(|w| w[0] == w[1]) {
            return Err(RangeError { key: "robots".into(), value: format!("{ids:?}"), allowed: "distinct ids".into() });
        }
        Ok(())
    }
}

/// One emulated robot: its physics and its firmware.
#[derive(Debug, Clone)]
struct Robot {
    id: u8,
    /// Front of the robot along the centre line, unwrapped [m].
    position_m: f64,
    /// Where it was switched on: its encoders count from there [m].
    start_m: f64,
    speed_mps: f64,
    /// Duty applied to each side [-1, 1].
    duty: [f64; 2],
    command: Option<Command>,
    /// Time of the last COMMAND or HEARTBEAT [s].
    fed_at_s: f64,
    watchdog_s: f64,
    stopped_by_watchdog: bool,
    refused: bool,
    integral_rpm_s: [f64; 2],
    battery_v: f64,
    telemetry_seq: u32,
    connected: bool,
}

/// The emulated robots on one track.
pub struct Emulator {
    pub config: EmulatorConfig,
    time_s: f64,
    robots: Vec<Robot>,
    noise: ChaCha8Rng,
}

impl Emulator {
    pub fn new(config: EmulatorConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let robots = config
            .robots
            .iter()
            .map(|r| Robot {
                id: r.id,
                position_m: r.start_m,
                start_m: r.start_m,
                speed_mps: 0.0,
                duty: [0.0; 2],
                command: None,
                fed_at_s: 0.0,
                watchdog_s: config.initial_watchdog_s,
                stopped_by_watchdog: false,
                refused: false,
                integral_rpm_s: [0.0; 2],
                battery_v: config.zumo.battery.full_v,
                telemetry_seq: 0,
                connected: false,
            })
            .collect();
        let noise = ChaCha8Rng::seed_from_u64(config.seed);
        Ok(Self { config, time_s: 0.0, robots, noise })
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    fn index(&self, id: u8) -> Option<usize> {
        self.robots.iter().position(|r| r.id == id)
    }

    pub fn hello(&self, id: u8) -> Hello {
        let z = &self.config.zumo;
        Hello {
            robot_id: id,
            firmware_version: self.config.firmware_version,
            counts_per_rev_x100: (z.counts_per_rev * 100.0).round() as u32,
            wheel_diameter_um: (z.wheel_diameter_m * 1e6).round() as u32,
            challenge: [0; crate::robots::protocol::NONCE],
        }
    }

    /// A PC connected to robot `id` (or left it: the motors stop at once).
    pub fn set_connected(&mut self, id: u8, connected: bool) {
        let now = self.time_s;
        if let Some(r) = self.index(id).map(|i| &mut self.robots[i]) {
            r.connected = connected;
            r.fed_at_s = now;
            if !connected {
                r.command = None;
                r.duty = [0.0; 2];
            }
        }
    }

    /// A COMMAND for robot `id`; out of range it is refused and the previous one stays.
    pub fn command(&mut self, id: u8, c: Command) {
        let now = self.time_s;
        let Some(r) = self.index(id).map(|i| &mut self.robots[i]) else { return };
        r.fed_at_s = now;
        if !c.in_range() {
            r.refused = true;
            return;
        }
        r.refused = false;
        r.watchdog_s = f64::from(c.watchdog_ms) / 1e3;
        r.stopped_by_watchdog = false;
        if c.mode == MotorMode::Duty {
            r.duty = [f64::from(c.left) / f64::from(MAX_DUTY), f64::from(c.right) / f64::from(MAX_DUTY)];
        }
        r.command = Some(c);
    }

    /// Whether robot `id` is connected and its watchdog was fed within the watchdog time:
    /// its PC is alive.
    pub fn fed(&self, id: u8) -> bool {
        self.index(id).is_some_and(|i| self.robots[i].connected && self.time_s - self.robots[i].fed_at_s <= self.robots[i].watchdog_s)
    }

    /// A HEARTBEAT for robot `id`: the watchdog is fed, the command stays.
    pub fn heartbeat(&mut self, id: u8) {
        let now = self.time_s;
        if let Some(r) = self.index(id).map(|i| &mut self.robots[i]) {
            r.fed_at_s = now;
        }
    }

    fn friction_factor(&self, position_m: f64) -> f64 {
        let s = position_m.rem_euclid(self.config.track.length_m());
        self.config
            .disturbances
            .iter()
            .filter_map(|d| match d {
                Disturbance::FrictionPatch { start_m, end_m, factor } if (*start_m..*end_m).contains(&s) => Some(*factor),
                _ => None,
            })
            .product()
    }

    fn applies(robot: Option<u8>, id: u8) -> bool {
        robot.is_none_or(|r| r == id)
    }

    /// The sum of what `pick` takes from the disturbances under way for robot `id`; `pick`
    /// gives (start time [s], robot or all, value).
    fn scheduled(&self, id: u8, pick: impl Fn(&Disturbance) -> Option<(f64, Option<u8>, f64)>) -> f64 {
        self.config
            .disturbances
            .iter()
            .filter_map(pick)
            .filter(|(at_s, robot, _)| self.time_s >= *at_s && Self::applies(*robot, id))
            .map(|(_, _, value)| value)
            .sum()
    }

    fn extra_mass_kg(&self, id: u8) -> f64 {
        self.scheduled(id, |d| match d {
            Disturbance::Payload { at_s, extra_kg, robot } => Some((*at_s, *robot, *extra_kg)),
            _ => None,
        })
    }

    fn battery_drop_v(&self, id: u8) -> f64 {
        self.scheduled(id, |d| match d {
            Disturbance::BatteryDrop { at_s, drop_v, robot } => Some((*at_s, *robot, *drop_v)),
            _ => None,
        })
    }

    fn wheel_rpm(&self, speed_mps: f64) -> f64 {
        speed_mps / (std::f64::consts::PI * self.config.zumo.wheel_diameter_m) * 60.0
    }

    /// Advances every robot by `dt` [s] (in steps of at most `step_s`).
    pub fn advance(&mut self, dt: f64) {
        let steps = (dt / self.config.step_s).round().max(0.0) as usize;
        for _ in 0..steps {
            self.step(self.config.step_s);
        }
    }

    fn step(&mut self, dt: f64) {
        let z = self.config.zumo.clone();
        let radius = z.wheel_diameter_m / 2.0;
        for i in 0..self.robots.len() {
            let id = self.robots[i].id;
            let (friction, extra, drop) = (self.friction_factor(self.robots[i].position_m), self.extra_mass_kg(id), self.battery_drop_v(id));
            let rpm = self.wheel_rpm(self.robots[i].speed_mps);
            let r = &mut self.robots[i];
            if !r.connected || self.time_s - r.fed_at_s > r.watchdog_s {
                if r.connected && !r.stopped_by_watchdog && r.command.is_some() {
                    r.stopped_by_watchdog = true;
                }
                r.duty = [0.0; 2];
                r.integral_rpm_s = [0.0; 2];
            } else if let Some(c) = r.command.filter(|c| c.mode == MotorMode::Rpm && !r.stopped_by_watchdog) {
                // The firmware's PI speed loop on the measured wheel speed.
                for (side, target) in [f64::from(c.left) / 10.0, f64::from(c.right) / 10.0].into_iter().enumerate() {
                    let error = target - rpm;
                    r.integral_rpm_s[side] = (r.integral_rpm_s[side] + error * dt).clamp(-1.0 / z.speed_loop_ki, 1.0 / z.speed_loop_ki);
                    r.duty[side] = (z.speed_loop_kp * error + z.speed_loop_ki * r.integral_rpm_s[side]).clamp(-1.0, 1.0);
                }
            }
            // Motors: voltage from the duty (none inside the dead band), current from the
            // back-EMF, force at the track.
            let open_circuit_v = (z.battery.full_v - z.battery.sag_v_per_s * self.time_s - drop).max(0.0);
            let omega = r.speed_mps / radius;
            let m = &z.motor;
            let mut current = 0.0;
            let mut force = 0.0;
            for d in r.duty {
                let v = if d.abs() < m.dead_band { 0.0 } else { d * r.battery_v };
                let i_motor = (v - m.back_emf_v_s_per_rad * omega) / m.resistance_ohm;
                current += i_motor.abs();
                force += m.torque_constant_nm_per_a * i_motor * m.gear_efficiency / radius;
            }
            r.battery_v = (open_circuit_v - z.battery.internal_resistance_ohm * current).max(0.0);
            let mass = z.mass_kg + extra;
            let coulomb = z.coulomb_friction_n * friction;
            let viscous = z.viscous_friction_n_s_per_m * friction * r.speed_mps;
            let drive = force - viscous;
            let accel = if r.speed_mps == 0.0 {
                // Static friction holds a robot at rest until the drive exceeds it.
                if drive.abs() <= coulomb {
                    0.0
                } else {
                    (drive - coulomb * drive.signum()) / mass
                }
            } else {
                (drive - coulomb * r.speed_mps.signum()) / mass
            };
            let new_speed = r.speed_mps + accel * dt;
            // Friction stops a robot; it never reverses it.
            r.speed_mps = if r.speed_mps != 0.0 && new_speed.signum() != r.speed_mps.signum() { 0.0 } else { new_speed };
            r.position_m += r.speed_mps * dt;
        }
        self.time_s += dt;
    }

    /// The telemetry robot `id` sends now.
    pub fn telemetry(&mut self, id: u8) -> Option<Telemetry> {
        let i = self.index(id)?;
        let z = &self.config.zumo;
        let length = self.config.track.length_m();
        // Gap to the nearest robot ahead along the ring, front to rear.
        let me = &self.robots[i];
        let gap =
            self.robots.iter().filter(|o| o.id != id).map(|o| (o.position_m - me.position_m).rem_euclid(length) - z.length_m).fold(f64::INFINITY, f64::min);
        let ir = &z.ir;
        let noisy = gap + Normal::new(0.0, ir.noise_std_m.max(0.0)).map_or(0.0, |n| n.sample(&mut self.noise));
        let ir_distance_mm = if (ir.min_m..=ir.max_m).contains(&gap) { (noisy.clamp(ir.min_m, ir.max_m) * 1000.0).round() as u16 } else { 0 };
        let counts = ((me.position_m - me.start_m) / (std::f64::consts::PI * z.wheel_diameter_m) * z.counts_per_rev).floor() as i64 as i32;
        let r = &mut self.robots[i];
        let t = Telemetry {
            seq: r.telemetry_seq,
            time_ms: (self.time_s * 1000.0).round() as u32,
            left_counts: counts,
            right_counts: counts,
            ir_distance_mm,
            battery_mv: (r.battery_v * 1000.0).round().clamp(0.0, 65535.0) as u16,
            status: (if r.stopped_by_watchdog { status::WATCHDOG_STOPPED } else { 0 })
                | (if r.battery_v < z.battery.low_v { status::LOW_BATTERY } else { 0 })
                | (if r.refused { status::COMMAND_REFUSED } else { 0 }),
            ack_seq: r.command.map_or(0, |c| c.seq),
        };
        r.telemetry_seq = r.telemetry_seq.wrapping_add(1);
        Some(t)
    }

    /// True speed and position of robot `id` [m/s], [m] (for tests and plots, not on the wire).
    pub fn truth(&self, id: u8) -> Option<(f64, f64)> {
        self.index(id).map(|i| (self.robots[i].speed_mps, self.robots[i].position_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn duty(seq: u32, d: i16) -> Command {
        Command { seq, mode: MotorMode::Duty, left: d, right: d, watchdog_ms: 300 }
    }

    fn emulator(disturbances: Vec<Disturbance>) -> Emulator {
        let mut e = Emulator::new(EmulatorConfig { disturbances, ..Default::default() }).unwrap();
        e.set_connected(1, true);
        e
    }

    /// Drives robot 1 at `d` for `seconds`, feeding the watchdog every 80 ms.
    fn drive(e: &mut Emulator, d: i16, seconds: f64) {
        for k in 0..(seconds / 0.08).round() as u32 {
            e.command(1, duty(k, d));
            e.advance(0.08);
        }
    }

    #[test]
    fn a_configuration_out_of_range_is_refused_with_key_value_and_range() {
        let bad = |c: EmulatorConfig| c.validate().unwrap_err();
        let e = bad(EmulatorConfig { step_s: 0.5, ..Default::default() });
        assert_eq!((e.key.as_str(), e.value.as_str(), e.allowed.as_str()), ("step_s", "0.5", "[1e-4, 0.01] s"));
        let mut zumo = ZumoParams::default();
        zumo.motor.resistance_ohm = 0.0;
        assert_eq!(bad(EmulatorConfig { zumo, ..Default::default() }).key, "zumo.motor.resistance_ohm");
        assert_eq!(bad(EmulatorConfig { robots: vec![], ..Default::default() }).allowed, "non-empty");
        let twice = vec![RobotSpec { id: 1, port: 0, start_m: 0.0, key_file: None }, RobotSpec { id: 1, port: 0, start_m: 0.3, key_file: None }];
        assert_eq!(bad(EmulatorConfig { robots: twice, ..Default::default() }).allowed, "distinct ids");
        // A disturbance for all robots (no `robot`) is no missing number.
        let payload = vec![Disturbance::Payload { at_s: 1.0, extra_kg: 0.1, robot: None }];
        assert!(EmulatorConfig { disturbances: payload, ..Default::default() }.validate().is_ok());
    }

    #[test]
    fn full_duty_reaches_the_speed_equation_29_predicts_roughly() {
        // Eq. (29) with alpha = 615.4 mm/s, beta = 25 mm/s: about 0.64 m/s at full duty; the
        // emulated motor, with its losses, lands near but not on it.
        let mut e = emulator(vec![]);
        drive(&mut e, 400, 3.0);
        let (v, _) = e.truth(1).unwrap();
        assert!((0.45..0.70).contains(&v), "{v}");
        let mut half = emulator(vec![]);
        drive(&mut half, 200, 3.0);
        let (v_half, _) = half.truth(1).unwrap();
        // Friction and the battery's internal resistance make the map affine, not linear.
        assert!(v_half < v / 2.0 && v_half > 0.1, "{v_half} vs {v}");
    }

    #[test]
    fn the_dead_band_and_static_friction_hold_a_robot_still() {
        let mut e = emulator(vec![]);
        drive(&mut e, 15, 1.0);
        assert_eq!(e.truth(1).unwrap().0, 0.0);
    }

    #[test]
    fn the_watchdog_stops_the_motors_when_commands_stop() {
        let mut e = emulator(vec![]);
        drive(&mut e, 300, 2.0);
        assert!(e.truth(1).unwrap().0 > 0.3);
        // The last command came 80 ms before the end of `drive`.
        e.advance(0.15);
        assert_eq!(e.telemetry(1).unwrap().status & status::WATCHDOG_STOPPED, 0, "300 ms not yet over");
        e.advance(2.0);
        let t = e.telemetry(1).unwrap();
        assert_ne!(t.status & status::WATCHDOG_STOPPED, 0);
        assert_eq!(e.truth(1).unwrap().0, 0.0, "stopped by friction");
        // A new command starts it again.
        drive(&mut e, 300, 1.0);
        assert!(e.truth(1).unwrap().0 > 0.2);
        assert_eq!(e.telemetry(1).unwrap().status & status::WATCHDOG_STOPPED, 0);
    }

    #[test]
    fn disturbances_slow_the_robot() {
        let mut free = emulator(vec![]);
        drive(&mut free, 300, 4.0);
        let mut heavy = emulator(vec![
            Disturbance::Payload { at_s: 0.0, extra_kg: 0.3, robot: None },
            Disturbance::FrictionPatch { start_m: 0.0, end_m: 10.0, factor: 6.0 },
        ]);
        drive(&mut heavy, 300, 4.0);
        let mut weak = emulator(vec![Disturbance::BatteryDrop { at_s: 1.0, drop_v: 1.0, robot: Some(1) }]);
        drive(&mut weak, 300, 4.0);
        let v = |e: &Emulator| e.truth(1).unwrap().0;
        assert!(v(&heavy) < 0.95 * v(&free) && v(&weak) < 0.9 * v(&free), "{} {} {}", v(&free), v(&heavy), v(&weak));
        assert!(weak.telemetry(1).unwrap().battery_mv < free.telemetry(1).unwrap().battery_mv);
    }

    #[test]
    fn encoders_and_ir_report_what_the_robots_do() {
        let cfg = EmulatorConfig {
            robots: vec![RobotSpec { id: 1, port: 1, start_m: 0.0, key_file: None }, RobotSpec { id: 2, port: 2, start_m: 0.18, key_file: None }],
            ..Default::default()
        };
        let mut e = Emulator::new(cfg).unwrap();
        e.set_connected(1, true);
        drive(&mut e, 250, 1.0);
        let (_, s) = e.truth(1).unwrap();
        let t = e.telemetry(1).unwrap();
        let per_count = std::f64::consts::PI * 0.039 / 909.72;
        assert!((f64::from(t.left_counts) * per_count - s).abs() <= per_count, "{} counts vs {s} m", t.left_counts);
        // Robot 2 stood still 0.18 m ahead: the gap front to rear is 0.08 - travelled.
        let gap = 0.18 - 0.10 - s;
        if (0.02..=0.15).contains(&gap) {
            assert!((f64::from(t.ir_distance_mm) / 1000.0 - gap).abs() < 0.015, "{} mm vs {gap}", t.ir_distance_mm);
        } else {
            assert_eq!(t.ir_distance_mm, 0);
        }
        assert_eq!(e.telemetry(2).unwrap().ir_distance_mm, 0, "the ring ahead of robot 2 is empty for 6 m");
    }

    #[test]
    fn the_same_seed_gives_the_same_telemetry() {
        let run = || {
            let mut e = Emulator::new(EmulatorConfig {
                robots: vec![RobotSpec { id: 1, port: 1, start_m: 0.0, key_file: None }, RobotSpec { id: 2, port: 2, start_m: 0.2, key_file: None }],
                ..Default::default()
            })
            .unwrap();
            e.set_connected(1, true);
            let mut out = Vec::new();
            for k in 0..50 {
                e.command(1, duty(k, 200));
                e.advance(0.02);
                out.push(e.telemetry(1).unwrap());
            }
            out
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn the_speed_loop_holds_an_rpm_target() {
        let mut e = emulator(vec![]);
        for k in 0..40 {
            e.command(1, Command { seq: k, mode: MotorMode::Rpm, left: 1500, right: 1500, watchdog_ms: 300 });
            e.advance(0.08);
        }
        let (v, _) = e.truth(1).unwrap();
        let rpm = v / (std::f64::consts::PI * 0.039) * 60.0;
        assert!((rpm - 150.0).abs() < 10.0, "{rpm} RPM");
    }
}
