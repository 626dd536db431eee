//! The paper's metrics: cumulative absolute error (CAE), maximum absolute error (the paper's
//! "MAE") and mean squared error of position and speed against the reference.

use crate::scenario::Scenario;
use platoon_msgs::PlatoonState;
use serde::{Deserialize, Serialize};

/// Errors of one vehicle, or of the whole platoon (sums for CAE, maxima, means for MSE).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ErrorMetrics {
    /// Sum of |position error| over steps [m].
    pub cae_p: f64,
    /// Sum of |speed error| over steps [m/s].
    pub cae_v: f64,
    /// Maximum |position error| [m].
    pub max_e_p: f64,
    /// Maximum |speed error| [m/s].
    pub max_e_v: f64,
    /// Mean squared position error [m^2].
    pub mse_p: f64,
    /// Mean squared speed error [m^2/s^2].
    pub mse_v: f64,
}

/// Metrics of one run.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RunMetrics {
    #[serde(flatten)]
    pub total: ErrorMetrics,
    pub per_vehicle: Vec<ErrorMetrics>,
    /// Steps the errors were taken over, first and last (inclusive).
    pub first_step: u64,
    pub last_step: u64,
}

/// Which steps count. The reference implementation skips the first two steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MetricWindow {
    /// First step whose error counts [-].
    pub first_step: u64,
}

impl Default for MetricWindow {
    fn default() -> Self {
        Self { first_step: 2 }
    }
}

/// Computes the metrics from the states of a run (one per step, any order, duplicates
/// ignored by step) against the scenario reference.
pub fn evaluate(states: &[PlatoonState], scenario: &Scenario, window: MetricWindow) -> RunMetrics {
    let followers = scenario.followers.len();
    let mut per_vehicle = vec![ErrorMetrics::default(); followers];
    let mut counts = vec![0usize; followers];
    let mut first = u64::MAX;
    let mut last = 0;
    let mut seen = std::collections::BTreeSet::new();
    for s in states {
        let k = s.step as usize;
        if s.step < window.first_step || k >= scenario.len() || !seen.insert(s.step) {
            continue;
        }
        first = first.min(s.step);
        last = last.max(s.step);
        for v in &s.vehicles {
            let Some(i) = (v.id as usize).checked_sub(1).filter(|i| *i < followers) else { continue };
            let r = &scenario.followers[i];
            let ep = (v.position_m - r.position_m[k]).abs();
            let ev = (v.speed_mps - r.speed_mps[k]).abs();
            let m = &mut per_vehicle[i];
            m.cae_p += ep;
            m.cae_v += ev;
            m.max_e_p = m.max_e_p.max(ep);
            m.max_e_v = m.max_e_v.max(ev);
            m.mse_p += ep * ep;
            m.mse_v += ev * ev;
            counts[i] += 1;
        }
    }
    let mut total = ErrorMetrics::default();
    let n_total: usize = counts.iter().sum();
    for (m, &n) in per_vehicle.iter_mut().zip(&counts) {
        total.cae_p += m.cae_p;
        total.cae_v += m.cae_v;
        total.max_e_p = total.max_e_p.max(m.max_e_p);
        total.max_e_v = total.max_e_v.max(m.max_e_v);
        total.mse_p += m.mse_p;
        total.mse_v += m.mse_v;
        if n > 0 {
            m.mse_p /= n as f64;
            m.mse_v /= n as f64;
        }
    }
    if n_total > 0 {
        total.mse_p /= n_total as f64;
        total.mse_v /= n_total as f64;
    }
    RunMetrics { total, per_vehicle, first_step: if first == u64::MAX { 0 } else { first }, last_step: last }
}

/// The `q` quantile (0..=1) of `sorted` by nearest rank; NaN when empty.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// The paper's Gap: how much lower `best` is than `x`, in percent of `x`.
pub fn gap_percent(x: f64, best: f64) -> f64 {
    (x - best) / x * 100.0
}
