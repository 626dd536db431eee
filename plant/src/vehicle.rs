//! The vehicle plant of equation (1) and the actuator error models of section 4.1.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::noise::NumpyLegacyNormal;

/// State of one vehicle: position [m], speed [m/s], acceleration [m/s^2].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct VehicleKinematics {
    pub position_m: f64,
    pub speed_mps: f64,
    pub acceleration_mps2: f64,
}

impl VehicleKinematics {
    /// One step of equation (1): `p' = p + v dt + a dt^2/2`, `v' = v + a dt`,
    /// `a' = (dt/tau)(s - v)`, where `s` is the speed the actuator produced [m/s].
    pub fn step(&self, actuator_speed_mps: f64, dt_s: f64, tau_s: f64) -> Self {
        Self {
            position_m: self.position_m + self.speed_mps * dt_s + self.acceleration_mps2 * dt_s * dt_s / 2.0,
            speed_mps: self.speed_mps + self.acceleration_mps2 * dt_s,
            acceleration_mps2: dt_s / tau_s * (actuator_speed_mps - self.speed_mps),
        }
    }

    /// One step of equation (1) as a vehicle with brakes moves: its deceleration no harder
    /// than `braking_limit_mps2` (positive), and where the step would take its speed below
    /// 0 it stops where the speed reaches 0 and stands until the actuator pulls it forward
    /// (brakes stop a vehicle, they do not drive it backwards; equation (1) alone would,
    /// under an actuator speed below 0). Also whether the limit cut the deceleration.
    pub fn braked_step(&self, actuator_speed_mps: f64, dt_s: f64, tau_s: f64, braking_limit_mps2: f64) -> (Self, bool) {
        let mut next = self.step(actuator_speed_mps, dt_s, tau_s);
        let limited = next.acceleration_mps2 < -braking_limit_mps2;
        if limited {
            next.acceleration_mps2 = -braking_limit_mps2;
        }
        if next.speed_mps < 0.0 || (next.speed_mps == 0.0 && next.acceleration_mps2 < 0.0) {
            let travel_m = if self.acceleration_mps2 < 0.0 { self.speed_mps.max(0.0).powi(2) / (-2.0 * self.acceleration_mps2) } else { 0.0 };
            let pull_mps2 = (dt_s / tau_s * actuator_speed_mps).max(0.0);
            next = Self { position_m: self.position_m + travel_m, speed_mps: 0.0, acceleration_mps2: pull_mps2 };
        }
        (next, limited)
    }
}

/// How the actuator distorts a speed command (the unknown the residual learner must learn).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorModelKind {
    /// `s = q`: an ideal actuator, no noise.
    None,
    /// `s = c1 q + c0 + n` (paper: `1.1 q - 3 + n`).
    Affine,
    /// `s = q + c2 q^2 + c0 + n` (paper: `q + 0.01 q^2 - 3 + n`).
    #[default]
    Quadratic,
}

impl std::str::FromStr for ErrorModelKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "affine" => Ok(Self::Affine),
            "quadratic" => Ok(Self::Quadratic),
            _ => Err(format!("unknown error model '{s}' (allowed: none, affine, quadratic)")),
        }
    }
}

/// Actuator error model `s = c1 q + c2 q^2 + c0 + n`, `n ~ N(0, noise_std^2)`, with the
/// coefficients that do not belong to the chosen kind ignored; per follower where
/// `per_vehicle` says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ErrorModel {
    /// `none`, `affine` or `quadratic`.
    pub kind: ErrorModelKind,
    /// Linear gain c1 of the affine model.
    pub affine_gain: f64,
    /// Quadratic coefficient c2 of the quadratic model.
    #[schemars(extend("x-unit" = "1/(m/s)"))]
    pub quadratic_coefficient: f64,
    /// Constant offset c0 of both models.
    #[schemars(extend("x-unit" = "m/s"))]
    pub offset_mps: f64,
    /// Standard deviation of the additive noise n.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "m/s"))]
    pub noise_std_mps: f64,
    #[serde(default)]
    pub per_vehicle: VehicleErrors,
}

/// A heterogeneous platoon's actuators: per follower (the first first), the values that
/// replace the ones above, each list empty (the value above for every follower) or one value
/// per follower.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleErrors {
    /// `none`, `affine` or `quadratic` per follower.
    pub kind: Vec<ErrorModelKind>,
    /// c1 per follower.
    pub affine_gain: Vec<f64>,
    /// c2 per follower.
    #[schemars(extend("items" = {"type": "number", "x-unit": "1/(m/s)"}))]
    pub quadratic_coefficient: Vec<f64>,
    /// c0 per follower.
    #[schemars(extend("items" = {"type": "number", "x-unit": "m/s"}))]
    pub offset_mps: Vec<f64>,
    /// The noise's standard deviation per follower.
    #[schemars(extend("items" = {"type": "number", "minimum": 0.0, "maximum": 100.0, "x-unit": "m/s"}))]
    pub noise_std_mps: Vec<f64>,
}

impl VehicleErrors {
    /// The followers the lists are for: the longest one's length (0: none given).
    pub fn followers(&self) -> usize {
        [self.kind.len(), self.affine_gain.len(), self.quadratic_coefficient.len(), self.offset_mps.len(), self.noise_std_mps.len()]
            .into_iter()
            .max()
            .unwrap_or(0)
    }
}

impl Default for ErrorModel {
    fn default() -> Self {
        Self {
            kind: ErrorModelKind::Quadratic,
            affine_gain: 1.1,
            quadratic_coefficient: 0.01,
            offset_mps: -3.0,
            noise_std_mps: 1.0,
            per_vehicle: VehicleErrors::default(),
        }
    }
}

impl ErrorModel {
    /// The model of each of `followers` followers, `per_vehicle` applied; the key of a list
    /// that is neither empty nor one per follower (the values' ranges are the schema's).
    pub fn per_follower(&self, followers: usize) -> Result<Vec<ErrorModel>, param_schema::RangeError> {
        fn pick<T: Copy + std::fmt::Debug>(key: &str, list: &[T], all: T, followers: usize) -> Result<Vec<T>, param_schema::RangeError> {
            match list.len() {
                0 => Ok(vec![all; followers]),
                n if n == followers => Ok(list.to_vec()),
                _ => Err(param_schema::RangeError {
                    key: format!("error_model.per_vehicle.{key}"),
                    value: format!("{list:?}"),
                    allowed: format!("empty (the value above for all), or one per follower ({followers})"),
                }),
            }
        }
        let v = &self.per_vehicle;
        let kind = pick("kind", &v.kind, self.kind, followers)?;
        let gain = pick("affine_gain", &v.affine_gain, self.affine_gain, followers)?;
        let quadratic = pick("quadratic_coefficient", &v.quadratic_coefficient, self.quadratic_coefficient, followers)?;
        let offset = pick("offset_mps", &v.offset_mps, self.offset_mps, followers)?;
        let noise = pick("noise_std_mps", &v.noise_std_mps, self.noise_std_mps, followers)?;
        Ok((0..followers)
            .map(|i| ErrorModel {
                kind: kind[i],
                affine_gain: gain[i],
                quadratic_coefficient: quadratic[i],
                offset_mps: offset[i],
                noise_std_mps: noise[i],
                per_vehicle: VehicleErrors::default(),
            })
            .collect())
    }

    /// Speed the actuator produces for the commanded speed `q` [m/s]. Draws noise only when
    /// the model has any, one draw per call, so the draw sequence is the reference's.
    pub fn apply(&self, q: f64, noise: &mut NumpyLegacyNormal) -> f64 {
        match self.kind {
            ErrorModelKind::None => q,
            ErrorModelKind::Affine => self.affine_gain * q + self.offset_mps + noise.normal(0.0, self.noise_std_mps),
            ErrorModelKind::Quadratic => q + self.quadratic_coefficient * q * q + self.offset_mps + noise.normal(0.0, self.noise_std_mps),
        }
    }
}

/// The linear motor model of equation (29), `v = alpha * rpm + beta`, used to turn a speed
/// command into a motor command and back (the reference code does the round trip).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct MotorModel {
    /// Speed per unit of motor command, in the paper's units (615.4); the robot bridge
    /// reads it in mm/s per unit duty.
    #[schemars(range(min = 1e-9, max = 1e6))]
    pub alpha: f64,
    /// Speed offset, in the paper's units (25); the robot bridge reads it in mm/s.
    #[schemars(range(min = -1e6, max = 1e6))]
    pub beta: f64,
}

impl Default for MotorModel {
    fn default() -> Self {
        Self { alpha: 615.4, beta: 25.0 }
    }
}

impl MotorModel {
    pub fn to_motor(&self, speed_mps: f64) -> f64 {
        (speed_mps - self.beta) / self.alpha
    }
    pub fn to_speed(&self, motor: f64) -> f64 {
        self.alpha * motor + self.beta
    }
}
