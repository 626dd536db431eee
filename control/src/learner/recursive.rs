//! Estimators that learn in [`Estimator::observe`], one sample at a time, with no retrain:
//! recursive least squares on a polynomial in the command ([`RlsEstimator`]), a
//! disturbance observer on the actuator's bias ([`ObserverEstimator`]), and the
//! simulator's own error map as a reference line ([`OracleEstimator`]). Each keeps one
//! model per vehicle (their actuators may differ) and learns the PERL sample: features
//! (command q, speed, last residual), target the actuator's error `s - q`. All three are
//! closed-form updates of a few numbers, written here rather than taken from a crate:
//! nalgebra holds the matrices, the update itself is four lines of algebra.

use nalgebra::{DMatrix, DVector};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::estimator::{Estimator, Sample};
use super::LearnerParams;

/// Recursive least squares on `[1, q/q0, (q/q0)^2, ...]` (q0 = [`RLS_SCALE_MPS`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RlsParams {
    /// Degree of the polynomial in the command: 0 a bias, 1 affine, 2 quadratic.
    #[schemars(range(min = 0, max = 4))]
    pub degree: usize,
    /// Forgetting factor lambda: a sample n steps old weighs lambda^n (1: never forget).
    #[schemars(range(min = 0.5, max = 1.0))]
    pub forgetting: f64,
    /// Initial covariance: the prior's variance of each coefficient [(m/s)^2].
    #[schemars(range(min = 1e-6, max = 1e9))]
    pub initial_covariance: f64,
    /// One map for all vehicles, learned from all their samples (their actuators alike),
    /// instead of one per vehicle.
    pub pooled: bool,
    /// How far beyond the commands it learned from the polynomial is trusted before it is
    /// held (`hold_outside_samples`) [m/s]: a low-degree polynomial extrapolates smoothly a
    /// little way, and the feedback's noise keeps the newest commands at the edge.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "m/s"))]
    pub extrapolation_mps: f64,
}

impl Default for RlsParams {
    fn default() -> Self {
        Self { degree: 2, forgetting: 0.995, initial_covariance: 0.3, pooled: false, extrapolation_mps: 2.0 }
    }
}

/// Commands are divided by this before the powers are taken, so the coefficients share a
/// scale [m/s].
pub const RLS_SCALE_MPS: f64 = 10.0;

/// One map's least-squares state.
#[derive(Debug, Clone)]
struct Rls {
    theta: DVector<f64>,
    p: DMatrix<f64>,
}

#[derive(Debug, Clone)]
pub struct RlsEstimator {
    params: RlsParams,
    vehicles: Vec<Option<Rls>>,
}

impl RlsEstimator {
    pub fn new(params: RlsParams) -> Self {
        Self { params, vehicles: Vec::new() }
    }

    /// The map `vehicle` uses.
    fn map_of(&self, vehicle: usize) -> usize {
        if self.params.pooled {
            0
        } else {
            vehicle
        }
    }
}

/// `[1, x, x^2, ...]` of `x = q / RLS_SCALE_MPS`.
fn features(degree: usize, q: f64) -> DVector<f64> {
    let x = q / RLS_SCALE_MPS;
    DVector::from_iterator(degree + 1, (0..=degree).map(|k| x.powi(k as i32)))
}

/// The slot of `vehicle`, grown as vehicles appear.
fn slot<T>(v: &mut Vec<Option<T>>, vehicle: usize) -> &mut Option<T> {
    if v.len() <= vehicle {
        v.resize_with(vehicle + 1, || None);
    }
    &mut v[vehicle]
}

impl Estimator for RlsEstimator {
    fn configure(&mut self, params: &LearnerParams) {
        if params.rls.degree != self.params.degree || params.rls.pooled != self.params.pooled {
            self.vehicles.clear();
        }
        self.params = params.rls;
    }

    fn observe(&mut self, vehicle: usize, (x, y): &Sample) {
        let n = self.params.degree + 1;
        let p0 = self.params.initial_covariance;
        let map = self.map_of(vehicle);
        let rls = slot(&mut self.vehicles, map).get_or_insert_with(|| Rls { theta: DVector::zeros(n), p: DMatrix::identity(n, n) * p0 });
        let phi = features(self.params.degree, x[0]);
        // Forgetting pauses while the covariance is as wide as the prior's: a command held
        // nearly constant (a robot cruising) excites no slope, and forgetting alone would
        // wind the slope's variance up until noise drives it (measured on the robots: speed
        // MSE 71 against 57 (mm/s)^2).
        let lambda = if rls.p.trace() >= p0 * n as f64 { 1.0 } else { self.params.forgetting };
        let pphi = &rls.p * &phi;
        let gain = &pphi / (lambda + phi.dot(&pphi));
        let error = y - phi.dot(&rls.theta);
        rls.theta += &gain * error;
        rls.p = (&rls.p - &gain * pphi.transpose()) / lambda;
    }

    fn retrains(&self) -> bool {
        false
    }

    fn extrapolation(&self) -> f64 {
        self.params.extrapolation_mps
    }

    fn is_trained(&self) -> bool {
        self.vehicles.iter().any(Option::is_some)
    }

    fn predict(&mut self, vehicle: usize, x: &[f64]) -> Option<f64> {
        let rls = self.vehicles.get(self.map_of(vehicle))?.as_ref()?;
        // The polynomial by Horner's rule: no feature vector to allocate per prediction.
        let q = x[0] / RLS_SCALE_MPS;
        Some(rls.theta.iter().rev().fold(0.0, |acc, c| acc * q + c))
    }

    fn clone_box(&self) -> Box<dyn Estimator> {
        Box::new(self.clone())
    }
}

/// A disturbance observer: per vehicle, an exponential filter on the actuator's error
/// `d = s - q`, `d <- d + gain (s - q - d)`; the map is that bias, whatever the command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ObserverParams {
    /// Filter gain: the weight of the newest error (1: the last error alone).
    #[schemars(range(min = 0.0, max = 1.0), extend("exclusiveMinimum" = 0.0))]
    pub gain: f64,
}

impl Default for ObserverParams {
    fn default() -> Self {
        Self { gain: 0.7 }
    }
}

#[derive(Debug, Clone)]
pub struct ObserverEstimator {
    params: ObserverParams,
    bias_mps: Vec<Option<f64>>,
}

impl ObserverEstimator {
    pub fn new(params: ObserverParams) -> Self {
        Self { params, bias_mps: Vec::new() }
    }
}

impl Estimator for ObserverEstimator {
    fn configure(&mut self, params: &LearnerParams) {
        self.params = params.observer;
    }

    fn observe(&mut self, vehicle: usize, (_, y): &Sample) {
        let bias = slot(&mut self.bias_mps, vehicle);
        *bias = Some(bias.map_or(*y, |d| d + self.params.gain * (y - d)));
    }

    fn retrains(&self) -> bool {
        false
    }

    fn is_trained(&self) -> bool {
        self.bias_mps.iter().any(Option::is_some)
    }

    fn predict(&mut self, vehicle: usize, _x: &[f64]) -> Option<f64> {
        *self.bias_mps.get(vehicle)?
    }

    fn clone_box(&self) -> Box<dyn Estimator> {
        Box::new(self.clone())
    }
}

/// The actuator's true error map without its noise, `s - q = c1 q + c2 q^2 + c0 - q`, as
/// the simulator's error model has it: a reference line for what a perfect map gives, not
/// a controller (no real actuator tells its map). The launcher copies the coefficients
/// from the simulator's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct OracleParams {
    /// c1.
    pub gain: f64,
    /// c2 [1/(m/s)].
    pub quadratic: f64,
    /// c0 [m/s].
    pub offset_mps: f64,
    pub per_vehicle: OracleVehicles,
}

/// A heterogeneous platoon's maps: per follower (the first first) the coefficients that
/// replace the ones above, each list empty (the value above for every follower) or one per
/// follower.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct OracleVehicles {
    /// c1 per follower.
    pub gain: Vec<f64>,
    /// c2 per follower.
    #[schemars(extend("items" = {"type": "number", "x-unit": "1/(m/s)"}))]
    pub quadratic: Vec<f64>,
    /// c0 per follower.
    #[schemars(extend("items" = {"type": "number", "x-unit": "m/s"}))]
    pub offset_mps: Vec<f64>,
}

impl Default for OracleParams {
    /// The ideal actuator, `s = q`.
    fn default() -> Self {
        Self { gain: 1.0, quadratic: 0.0, offset_mps: 0.0, per_vehicle: OracleVehicles::default() }
    }
}

impl OracleParams {
    /// (c1, c2, c0) of follower `vehicle`.
    fn of(&self, vehicle: usize) -> (f64, f64, f64) {
        let v = &self.per_vehicle;
        let at = |list: &[f64], all: f64| list.get(vehicle).copied().unwrap_or(all);
        (at(&v.gain, self.gain), at(&v.quadratic, self.quadratic), at(&v.offset_mps, self.offset_mps))
    }
}

#[derive(Debug, Clone)]
pub struct OracleEstimator {
    params: OracleParams,
}

impl OracleEstimator {
    pub fn new(params: OracleParams) -> Self {
        Self { params }
    }
}

impl Estimator for OracleEstimator {
    fn configure(&mut self, params: &LearnerParams) {
        self.params.clone_from(&params.oracle);
    }

    fn retrains(&self) -> bool {
        false
    }

    fn is_trained(&self) -> bool {
        true
    }

    /// Exact everywhere: nothing to hold at the edge of the samples.
    fn extrapolation(&self) -> f64 {
        f64::INFINITY
    }

    fn predict(&mut self, vehicle: usize, x: &[f64]) -> Option<f64> {
        let ((gain, quadratic, offset_mps), q) = (self.params.of(vehicle), x[0]);
        Some(gain * q + quadratic * q * q + offset_mps - q)
    }

    fn clone_box(&self) -> Box<dyn Estimator> {
        Box::new(self.clone())
    }
}
