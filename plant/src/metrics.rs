//! The paper's metrics: cumulative absolute error (CAE), maximum absolute error (the paper's
//! "MAE") and mean squared error of position and speed against the reference; the gaps
//! the followers kept to the vehicle ahead, with the collisions (the vehicles touch), the
//! gaps below d_min and the time to collision; how spacing errors grow along the platoon
//! (string stability); and the comfort of the ride (acceleration and jerk).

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
    /// Time the followers spent below d_min, summed over followers [s]: `below_gap_min`
    /// follower-steps times the step.
    #[serde(default)]
    pub below_gap_min_s: f64,
    /// Smallest time to collision of any follower over every step: its gap to the vehicle
    /// ahead (less the vehicle length) over the speed it closes that gap at [s]; `None` when
    /// no follower ever closed on the vehicle ahead.
    #[serde(default)]
    pub min_time_to_collision_s: Option<f64>,
    /// How the spacing errors grow along the platoon over the window.
    #[serde(default)]
    pub string_stability: StringStability,
    /// Root mean square of the followers' accelerations over the window, from their speeds'
    /// step-to-step change [m/s^2].
    #[serde(default)]
    pub rms_acceleration_mps2: f64,
    /// Root mean square of the followers' jerk over the window, from the acceleration's
    /// step-to-step change [m/s^3].
    #[serde(default)]
    pub rms_jerk_mps3: f64,
}

/// How the followers' spacing errors grow along the platoon over the window. A follower's
/// spacing error is its gap to its predecessor less the reference's gap (for the first
/// follower, to the leader's reference): the error of the spacing policy the references
/// encode. A platoon whose gains stay at or below 1 is string stable in the L2 sense on
/// that run.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct StringStability {
    /// Per follower: sqrt(sum of e^2 dt) over the window [m s^0.5].
    pub spacing_l2: Vec<f64>,
    /// Per follower: max |e| over the window [m].
    pub spacing_max_m: Vec<f64>,
    /// Per follower from the second: its `spacing_l2` over its predecessor's [-] (`None`
    /// where the predecessor's is 0).
    pub gains_l2: Vec<Option<f64>>,
    /// The last follower's `spacing_l2` over the first's [-] (`None` where the first's is 0).
    pub head_to_tail_l2: Option<f64>,
}

impl StringStability {
    /// From each follower's sum of squared spacing errors and largest one, at step `dt_s`.
    fn from_sums(squares: &[f64], max_m: Vec<f64>, dt_s: f64) -> Self {
        let spacing_l2: Vec<f64> = squares.iter().map(|s| (s * dt_s).sqrt()).collect();
        let ratio = |num: f64, den: f64| if den == 0.0 { None } else { Some(num / den) };
        let gains_l2 = spacing_l2.windows(2).map(|w| ratio(w[1], w[0])).collect();
        let head_to_tail_l2 = match (spacing_l2.first(), spacing_l2.last()) {
            (Some(&head), Some(&tail)) => ratio(tail, head),
            _ => None,
        };
        Self { spacing_l2, spacing_max_m: max_m, gains_l2, head_to_tail_l2 }
    }

    /// The gains follower to follower, for a report: `2.42 / 1.11 / 1.29`; `-` for a gain
    /// that is not defined, or where there is none (one follower).
    pub fn gains_text(&self) -> String {
        if self.gains_l2.is_empty() {
            return "-".into();
        }
        self.gains_l2.iter().map(|g| gain_text(*g)).collect::<Vec<_>>().join(" / ")
    }

    /// [`StringStability::head_to_tail_l2`] for a report.
    pub fn head_to_tail_text(&self) -> String {
        gain_text(self.head_to_tail_l2)
    }
}

fn gain_text(gain: Option<f64>) -> String {
    gain.map_or_else(|| "-".into(), |g| format!("{g:.2}"))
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
    let mut ttc = f64::INFINITY;
    let (mut spacing_squares, mut spacing_max) = (vec![0.0; followers], vec![0.0; followers]);
    let mut speeds_by_step = std::collections::BTreeMap::new();
    for s in states {
        let k = s.step as usize;
        if k >= scenario.len() || !seen.insert(s.step) {
            continue;
        }
        let positions: Vec<f64> = s.vehicles.iter().map(|v| v.position_m).collect();
        gaps.observe(scenario.leader.position_m[k], &positions);
        let speeds: Vec<f64> = s.vehicles.iter().map(|v| v.speed_mps).collect();
        ttc = min_nan(ttc, time_to_collision_s(&scenario.road, scenario.leader.speed_mps[k], &speeds, &positions, scenario.leader.position_m[k]));
        if s.step < window.first_step {
            continue;
        }
        first = first.min(s.step);
        last = last.max(s.step);
        speeds_by_step.insert(s.step, speeds);
        for (i, e) in spacing_errors_m(s, scenario) {
            spacing_squares[i] += e * e;
            spacing_max[i] = max_nan(spacing_max[i], e.abs());
        }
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
        below_gap_min_s: gaps.below_gap_min as f64 * scenario.dt_s,
        min_time_to_collision_s: (ttc != f64::INFINITY).then_some(ttc),
        string_stability: StringStability::from_sums(&spacing_squares, spacing_max, scenario.dt_s),
        rms_acceleration_mps2: rms(&differences(&speeds_by_step, scenario.dt_s)),
        rms_jerk_mps3: rms(&differences(&differences(&speeds_by_step, scenario.dt_s), scenario.dt_s)),
    }
}

/// Each follower's spacing error in `state` [m], by its index from 0: its gap to the vehicle
/// ahead less the reference's gap (for the first follower, to the leader's reference), that
/// is the difference of the two position errors. Nothing for a step beyond the scenario.
pub fn spacing_errors_m(state: &PlatoonState, scenario: &Scenario) -> Vec<(usize, f64)> {
    let k = state.step as usize;
    let mut ahead_error_m = 0.0;
    let mut errors = Vec::with_capacity(state.vehicles.len());
    for v in state.vehicles.iter().filter(|_| k < scenario.len()) {
        let Some(i) = (v.id as usize).checked_sub(1).filter(|i| *i < scenario.followers.len()) else { continue };
        let own_error_m = v.position_m - scenario.followers[i].position_m[k];
        errors.push((i, ahead_error_m - own_error_m));
        ahead_error_m = own_error_m;
    }
    errors
}

/// The smaller of two values, NaN if either is (see [`max_nan`]).
fn min_nan(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.min(b)
    }
}

/// The smallest time to collision of one step [s]: each follower's gap to the vehicle ahead
/// (as [`gaps_m`] takes it) less the vehicle length, over the speed it closes at; infinite
/// where no follower closes in. The leader is at `leader_m` with `leader_mps`.
fn time_to_collision_s(road: &Road, leader_mps: f64, speeds_mps: &[f64], positions_m: &[f64], leader_m: f64) -> f64 {
    let ahead_of_first_mps = match road.ring_length_m {
        Some(_) => speeds_mps.last().copied().unwrap_or(leader_mps),
        None => leader_mps,
    };
    let ahead_mps = std::iter::once(ahead_of_first_mps).chain(speeds_mps.iter().copied());
    gaps_m(road, leader_m, positions_m).zip(ahead_mps.zip(speeds_mps)).fold(f64::INFINITY, |min, (gap, (ahead, own))| {
        let closing = own - ahead;
        if gap.is_nan() || closing.is_nan() {
            f64::NAN
        } else if closing > 0.0 {
            min_nan(min, ((gap - road.vehicle_length_m) / closing).max(0.0))
        } else {
            min
        }
    })
}

/// Each vehicle's change from one step to the next over `dt_s`, kept by the later step,
/// where both steps are there.
fn differences(by_step: &std::collections::BTreeMap<u64, Vec<f64>>, dt_s: f64) -> std::collections::BTreeMap<u64, Vec<f64>> {
    by_step
        .iter()
        .zip(by_step.iter().skip(1))
        .filter(|((k, a), (k1, b))| **k1 == **k + 1 && a.len() == b.len())
        .map(|((_, a), (k1, b))| (*k1, a.iter().zip(b).map(|(a, b)| (b - a) / dt_s).collect()))
        .collect()
}

/// The root mean square of every value; 0 when there is none.
fn rms(by_step: &std::collections::BTreeMap<u64, Vec<f64>>) -> f64 {
    let (sum, n) = by_step.values().flatten().fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    if n == 0 {
        0.0
    } else {
        (sum / n as f64).sqrt()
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
        assert!(m.string_stability.spacing_l2.iter().all(|l2| l2.is_nan()), "both gaps involve the NaN: {:?}", m.string_stability);
        assert!(m.min_time_to_collision_s.is_some_and(f64::is_nan));
    }

    /// Followers whose position errors are 1, 3 and 6 times one sinusoid: their spacing
    /// errors are 1, 2 and 3 times it (each the difference of its own and its predecessor's
    /// error), so the L2 gains are 2 and 1.5, head to tail 3; over whole periods sampled
    /// N times a period, the sum of sin^2 is N/2 a period, so the first's L2 norm is
    /// sqrt(T/2).
    #[test]
    fn spacing_errors_growing_along_the_platoon_give_their_l2_gains() {
        use crate::scenario::Track;
        use platoon_msgs::VehicleState;
        let (dt_s, steps, period_s) = (0.1, 100, 2.0);
        let wave = |k: usize| (2.0 * std::f64::consts::PI * k as f64 * dt_s / period_s).sin();
        let track = |gap_m: f64| Track {
            position_m: (0..steps).map(|k| 15.0 * k as f64 * dt_s - gap_m).collect(),
            speed_mps: vec![15.0; steps],
            acceleration_mps2: vec![0.0; steps],
        };
        let amplitudes = [1.0, 3.0, 6.0];
        let scenario =
            Scenario { source: "test".into(), dt_s, leader: track(0.0), followers: (1..=3).map(|i| track(20.0 * i as f64)).collect(), road: Road::default() };
        let states: Vec<PlatoonState> = (0..steps)
            .map(|k| PlatoonState {
                step: k as u64,
                vehicles: (0..3)
                    .map(|i| VehicleState {
                        id: i as u32 + 1,
                        position_m: scenario.followers[i].position_m[k] + amplitudes[i] * wave(k),
                        speed_mps: 15.0,
                        ..Default::default()
                    })
                    .collect(),
                ..Default::default()
            })
            .collect();
        let m = evaluate(&states, &scenario, MetricWindow { first_step: 0, ..Default::default() });
        let s = &m.string_stability;
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert!(close(s.spacing_l2[0], (steps as f64 * dt_s / 2.0).sqrt()), "{s:?}");
        assert!(s.spacing_l2.iter().zip([1.0, 2.0, 3.0]).all(|(l2, n)| close(*l2, n * s.spacing_l2[0])), "{s:?}");
        assert!(s.spacing_max_m.iter().zip([1.0, 2.0, 3.0]).all(|(max, n)| close(*max, n)), "{s:?}");
        assert!(close(s.gains_l2[0].unwrap(), 2.0) && close(s.gains_l2[1].unwrap(), 1.5), "{s:?}");
        assert!(close(s.head_to_tail_l2.unwrap(), 3.0), "{s:?}");
        assert_eq!((s.gains_text(), s.head_to_tail_text()), ("2.00 / 1.50".to_owned(), "3.00".to_owned()));
        // Every vehicle at 15 m/s: nobody closes in, no acceleration.
        assert_eq!((m.min_time_to_collision_s, m.rms_acceleration_mps2, m.rms_jerk_mps3), (None, 0.0, 0.0));

        // On their references exactly: no spacing error, and no gain to speak of.
        let exact: Vec<PlatoonState> = states
            .iter()
            .map(|st| {
                let k = st.step as usize;
                let vehicles =
                    st.vehicles.iter().map(|v| VehicleState { position_m: scenario.followers[v.id as usize - 1].position_m[k], ..v.clone() }).collect();
                PlatoonState { vehicles, ..st.clone() }
            })
            .collect();
        let s = evaluate(&exact, &scenario, MetricWindow { first_step: 0, ..Default::default() }).string_stability;
        assert_eq!((s.gains_text(), s.head_to_tail_text()), ("- / -".to_owned(), "-".to_owned()));
        assert_eq!((s.spacing_l2, s.gains_l2, s.head_to_tail_l2), (vec![0.0; 3], vec![None, None], None));
    }

    #[test]
    fn time_to_collision_is_the_gap_over_the_closing_speed() {
        // The first follower 20 m behind the leader, closing at 2 m/s: 10 s; the second
        // 10 m behind it, closing at 3 m/s: 3.33 s; a third falling back does not count.
        let open = Road::default();
        let ttc = time_to_collision_s(&open, 10.0, &[12.0, 15.0, 11.0], &[80.0, 70.0, 50.0], 100.0);
        assert!((ttc - 10.0 / 3.0).abs() < 1e-12, "{ttc}");
        // With a length, the time until the vehicles touch.
        let long = Road { ring_length_m: None, vehicle_length_m: 4.0 };
        assert!((time_to_collision_s(&long, 10.0, &[12.0], &[80.0], 100.0) - 8.0).abs() < 1e-12);
        // On a ring the first follower closes on the last, a lap on (9.4 m at 1 m/s).
        let ring = Road { ring_length_m: Some(10.0), vehicle_length_m: 0.0 };
        assert!((time_to_collision_s(&ring, 0.0, &[1.5, 0.5, 0.5], &[5.0, 4.7, 4.4], 4.0) - 9.4).abs() < 1e-9);
        assert_eq!(time_to_collision_s(&open, 10.0, &[10.0, 9.0], &[80.0, 70.0], 100.0), f64::INFINITY);
    }

    #[test]
    fn acceleration_and_jerk_are_taken_from_consecutive_steps() {
        // v = c t^2: a = c dt (2k + 1) between steps k and k + 1, a jerk of 2c throughout.
        let (c, dt_s) = (0.5, 0.1);
        let speeds: std::collections::BTreeMap<u64, Vec<f64>> = (0..50u64).map(|k| (k, vec![c * (k as f64 * dt_s).powi(2); 2])).collect();
        let jerk = differences(&differences(&speeds, dt_s), dt_s);
        assert_eq!(jerk.len(), 48);
        assert!((rms(&jerk) - 2.0 * c).abs() < 1e-9, "{}", rms(&jerk));
        let a = differences(&speeds, dt_s);
        let expected = ((0..49).map(|k| (c * dt_s * (2 * k + 1) as f64).powi(2)).sum::<f64>() / 49.0).sqrt();
        assert!((rms(&a) - expected).abs() < 1e-9);
        // A missing step breaks the chain there: no difference across it.
        let mut gappy = speeds.clone();
        gappy.remove(&10);
        assert_eq!(differences(&gappy, dt_s).len(), 47);
        assert_eq!(rms(&Default::default()), 0.0);
    }
}
