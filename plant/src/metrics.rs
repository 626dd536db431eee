//! The paper's metrics: cumulative absolute error (CAE), maximum absolute error (the paper's
//! "MAE") and mean squared error of position and speed against the reference; and the gaps
//! the followers kept to the vehicle ahead, with the collisions (the vehicles touch) and the
//! gaps below d_min.

use crate::scenario::{Road, Scenario};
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
    /// Smallest gap of any follower to the vehicle ahead (the leader on its reference, or
    /// on a ring the last follower a lap on) over every step, front to front [m]; NaN when
    /// a position was not a number.
    pub min_gap_m: f64,
    /// Follower-steps whose gap was `vehicle_length_m` or less: the follower touching or
    /// past the vehicle ahead.
    pub collisions: u64,
    /// Follower-steps whose gap was below `gap_min_m`.
    pub below_gap_min: u64,
    /// The d_min `below_gap_min` counts against [m].
    pub gap_min_m: f64,
    /// The gap at which vehicles touch: the scenario's vehicle length [m].
    pub vehicle_length_m: f64,
}

/// The gap below which a follower counts as too close when nothing else is said: the MPC's
/// default d_min [m].
pub const DEFAULT_GAP_MIN_M: f64 = 5.0;

/// The smallest gap to the vehicle ahead, the collisions (the vehicles touch) and the gaps
/// below d_min over the steps seen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GapWatch {
    /// [m]; NaN once a position was not a number (an unreadable position is no safe gap).
    pub min_gap_m: f64,
    /// Follower-steps touching or past the vehicle ahead.
    pub collisions: u64,
    /// Follower-steps closer than `gap_min_m` (or not a number).
    pub below_gap_min: u64,
    /// d_min [m].
    pub gap_min_m: f64,
    /// What is ahead of the first follower, and the gap at which vehicles touch.
    pub road: Road,
}

impl GapWatch {
    /// Counting gaps below `gap_min_m` [m] on `road`.
    pub fn new(road: Road, gap_min_m: f64) -> Self {
        Self { min_gap_m: f64::INFINITY, collisions: 0, below_gap_min: 0, gap_min_m, road }
    }

    /// Takes in one step: the leader's position and the followers' [m]; returns the
    /// collisions of this step.
    pub fn observe(&mut self, leader_m: f64, positions_m: &[f64]) -> u64 {
        let before = self.collisions;
        for gap in gaps_m(&self.road, leader_m, positions_m) {
            self.min_gap_m = if gap.is_nan() || self.min_gap_m.is_nan() { f64::NAN } else { self.min_gap_m.min(gap) };
            self.collisions += u64::from(gap.is_nan() || gap <= self.road.vehicle_length_m);
            self.below_gap_min += u64::from(gap.is_nan() || gap < self.gap_min_m);
        }
        self.collisions - before
    }
}

/// The gap of each follower to the vehicle ahead, front to front [m]: the first
/// follower's to the leader at `leader_m` (on a ring, to the last follower a lap on), then
/// each follower's predecessor's position minus its own.
pub fn gaps_m<'a>(road: &Road, leader_m: f64, positions_m: &'a [f64]) -> impl Iterator<Item = f64> + 'a {
    let ahead_of_first = match (road.ring_length_m, positions_m.last()) {
        (Some(lap_m), Some(last_m)) => last_m + lap_m,
        _ => leader_m,
    };
    std::iter::once(ahead_of_first).chain(positions_m.iter().copied()).zip(positions_m).map(|(ahead, own)| ahead - own)
}

/// Which steps the errors count (the reference implementation skips the first two), and the
/// d_min the gaps are held to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MetricWindow {
    /// First step whose error counts [-].
    pub first_step: u64,
    /// Gaps below this count in `below_gap_min` [m].
    pub gap_min_m: f64,
}

impl Default for MetricWindow {
    fn default() -> Self {
        Self { first_step: 2, gap_min_m: DEFAULT_GAP_MIN_M }
    }
}

/// The larger of two errors, NaN if either is: `f64::max` would drop a NaN error (a NaN
/// position) and report the others' maximum as if all were measured.
fn max_nan(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.max(b)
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
    let mut gaps = GapWatch::new(scenario.road, window.gap_min_m);
    for s in states {
        let k = s.step as usize;
        if k >= scenario.len() || !seen.insert(s.step) {
            continue;
        }
        let positions: Vec<f64> = s.vehicles.iter().map(|v| v.position_m).collect();
        gaps.observe(scenario.leader.position_m[k], &positions);
        if s.step < window.first_step {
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
            m.max_e_p = max_nan(m.max_e_p, ep);
            m.max_e_v = max_nan(m.max_e_v, ev);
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
        total.max_e_p = max_nan(total.max_e_p, m.max_e_p);
        total.max_e_v = max_nan(total.max_e_v, m.max_e_v);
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
    RunMetrics {
        total,
        per_vehicle,
        first_step: if first == u64::MAX { 0 } else { first },
        last_step: last,
        min_gap_m: gaps.min_gap_m,
        collisions: gaps.collisions,
        below_gap_min: gaps.below_gap_min,
        gap_min_m: gaps.gap_min_m,
        vehicle_length_m: gaps.road.vehicle_length_m,
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_are_taken_to_the_vehicle_ahead_and_collisions_counted() {
        assert_eq!(gaps_m(&Road::default(), 100.0, &[80.0, 70.0, 71.0]).collect::<Vec<_>>(), vec![20.0, 10.0, -1.0]);
        let mut w = GapWatch::new(Road::default(), 12.0);
        assert_eq!(w.observe(100.0, &[80.0, 70.0]), 0);
        assert_eq!(w.below_gap_min, 1, "10 m < 12 m");
        assert_eq!(w.observe(100.0, &[100.0, 101.0]), 2, "touching counts, and so does passing");
        assert_eq!((w.min_gap_m, w.collisions, w.below_gap_min), (-1.0, 2, 3));
        assert_eq!(w.observe(100.0, &[f64::NAN, 50.0]), 2, "a position that is not a number is no safe gap");
        assert!(w.min_gap_m.is_nan());
    }

    #[test]
    fn on_a_ring_the_first_follower_is_behind_the_last_and_vehicles_touch_at_their_length() {
        let ring = Road { ring_length_m: Some(10.0), vehicle_length_m: 0.1 };
        let gaps = |leader_m: f64, positions_m: &[f64]| gaps_m(&ring, leader_m, positions_m).map(|g| (g * 1e9).round() / 1e9).collect::<Vec<_>>();
        // The leader is a reference only: 1 m behind the first follower is no collision.
        assert_eq!(gaps(4.0, &[5.0, 4.7, 4.4]), vec![9.4, 0.3, 0.3]);
        let mut w = GapWatch::new(ring, 0.15);
        assert_eq!(w.observe(4.0, &[5.0, 4.7, 4.4]), 0);
        // Fronts 0.05 m apart: the follower's front is inside the robot ahead.
        assert_eq!(w.observe(5.3, &[5.0, 4.95, 4.4]), 1);
        // The first follower reaches the last one a lap on, with its reference leader 0.3 m
        // ahead of it.
        assert_eq!(w.observe(10.25, &[9.95, 5.0, 0.0]), 1);
        assert_eq!((w.collisions, w.below_gap_min), (2, 2));
        assert!((w.min_gap_m - 0.05).abs() < 1e-9, "{}", w.min_gap_m);
        // On an open road the same fronts 0.05 m apart are a collision only with a length.
        let mut point_masses = GapWatch::new(Road::default(), 0.15);
        assert_eq!(point_masses.observe(5.3, &[5.0, 4.95, 4.4]), 0);
    }

    #[test]
    fn a_position_that_is_not_a_number_makes_every_metric_it_enters_nan() {
        use crate::scenario::Track;
        use platoon_msgs::VehicleState;
        let track = |start: f64| Track { position_m: vec![start, start + 1.0, start + 2.0], speed_mps: vec![10.0; 3], acceleration_mps2: vec![0.0; 3] };
        let scenario = Scenario { source: "test".into(), dt_s: 0.1, leader: track(40.0), followers: vec![track(20.0), track(0.0)], road: Road::default() };
        let state = |step: u64, first_m: f64| PlatoonState {
            step,
            vehicles: vec![
                VehicleState { id: 1, position_m: first_m, speed_mps: 10.0, ..Default::default() },
                VehicleState { id: 2, position_m: step as f64 + 0.5, speed_mps: 10.0, ..Default::default() },
            ],
            ..Default::default()
        };
        let m = evaluate(&[state(0, 20.0), state(1, f64::NAN), state(2, 22.0)], &scenario, MetricWindow { first_step: 0, ..Default::default() });
        let first = &m.per_vehicle[0];
        assert!(first.cae_p.is_nan() && first.max_e_p.is_nan() && first.mse_p.is_nan(), "{first:?}");
        assert!(m.total.max_e_p.is_nan() && m.total.cae_p.is_nan());
        // The other follower's errors stay its own.
        assert_eq!((m.per_vehicle[1].max_e_p, m.per_vehicle[1].cae_p), (0.5, 1.5));
    }
}
