//! The classic per-vehicle car-following laws, beside the MPC: each follower's command from
//! its own sensors (the gap to the vehicle ahead, its own speed and acceleration, the speed
//! of the vehicle ahead as a radar measures it) and, for CACC, what the vehicle ahead sends
//! over V2V (its desired acceleration). One law per follower, no follower sees another's
//! state beyond its predecessor's.
//!
//! Each law gives a desired acceleration `a`, clamped to [a_min, a_max] of the MPC's
//! parameters (the comfort limits) except in an emergency, where braking at a_min could not
//! keep the standstill gap d0 behind a vehicle ahead that brakes at a_min too: then the
//! follower brakes as hard as that takes, up to the emergency deceleration. It turns `a` into
//! the speed command `u = v + a tau / dt`: the plant's lag model
//! `a' = (dt/tau)(u - v)` then accelerates at `a` from the next step on. [`string_gain`] is
//! each law's analytic transfer function from the predecessor's motion to the follower's on
//! that plant; `docs/string_stability.md` derives it.

use nalgebra::Complex;
use platoon_plant::channel::{steps_late, whole_nanoseconds, Link, LinkParams, Outages};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// What computes the followers' commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Law {
    /// The centralized MPC of the paper: one QP plans every follower.
    #[default]
    Mpc,
    /// Constant-time-gap ACC, radar only (Rajamani, Vehicle Dynamics and Control, 2nd ed.,
    /// section 5.3): `a = (v_ahead - v + lambda (gap - d0 - h v)) / h`.
    Acc,
    /// Ploeg et al.'s CACC (ITSC 2011): `h u' = -u + kp e + kd e' + u_ahead`, with
    /// `e = gap - d0 - h v` and `u_ahead` the predecessor's desired acceleration over V2V.
    Cacc,
}

/// The constant-time-gap ACC's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct AccParams {
    /// Time gap h of the spacing policy `d0 + h v`.
    #[schemars(range(min = 0.05, max = 10.0), extend("x-unit" = "s"))]
    pub time_gap_s: f64,
    /// Gap d0 at a standstill.
    #[schemars(range(min = 0.0, max = 1000.0), extend("x-unit" = "m"))]
    pub standstill_m: f64,
    /// lambda: how fast the gap error is closed, relative to the speed difference.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "1/s"))]
    pub lambda_per_s: f64,
}

impl Default for AccParams {
    fn default() -> Self {
        Self { time_gap_s: 1.2, standstill_m: 5.0, lambda_per_s: 0.1 }
    }
}

/// Ploeg's CACC's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CaccParams {
    /// Time gap h of the spacing policy `d0 + h v`, also the law's filter time constant.
    /// Above dt/2: the discrete filter diverges below.
    #[schemars(range(min = 0.05, max = 10.0), extend("x-unit" = "s"))]
    pub time_gap_s: f64,
    /// Gap d0 at a standstill.
    #[schemars(range(min = 0.0, max = 1000.0), extend("x-unit" = "m"))]
    pub standstill_m: f64,
    /// kp, on the gap error.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "1/s^2"))]
    pub kp_per_s2: f64,
    /// kd, on the gap error's rate.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "1/s"))]
    pub kd_per_s: f64,
    /// The V2V link over which each follower hears the desired acceleration of the vehicle
    /// ahead (the first follower the leader's), ideal by default: sent every step, the
    /// newest arrived by then used, the last one held while none comes (0 before any).
    pub v2v: LinkParams,
    /// Seed of the V2V links' draws (a stream per follower); `platoon run` copies
    /// `sim.seed` here unless it is given.
    pub v2v_seed: u32,
    /// Followers whose V2V links are down for a while (what they send is lost, and what is
    /// sent to them); `platoon run` copies `sim.channel.outages` here unless given.
    pub v2v_outages: Outages,
}

impl Default for CaccParams {
    fn default() -> Self {
        Self { time_gap_s: 0.5, standstill_m: 5.0, kp_per_s2: 0.2, kd_per_s: 0.7, v2v: LinkParams::default(), v2v_seed: 1, v2v_outages: Outages::default() }
    }
}

impl CaccParams {
    /// The steps the V2V link delays what a follower hears: its latency's, rounded up (a
    /// message is used from the first step it has arrived by).
    pub fn v2v_delay_steps(&self, dt_s: f64) -> u32 {
        steps_late(self.v2v.latency_s, dt_s)
    }
}

/// What one follower measures and hears at a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensed {
    /// Gap to the vehicle ahead, front to front [m].
    pub gap_m: f64,
    /// The vehicle ahead's speed [m/s].
    pub ahead_speed_mps: f64,
    /// The vehicle ahead's desired acceleration, over V2V [m/s^2] (CACC only).
    pub ahead_desired_mps2: f64,
    /// Own speed [m/s] and acceleration [m/s^2].
    pub speed_mps: f64,
    pub acceleration_mps2: f64,
}

/// The accelerations a law may command [m/s^2].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// The comfort limits a_min (negative) and a_max.
    pub comfort_min_mps2: f64,
    pub max_mps2: f64,
    /// The hardest braking, in an emergency only (negative, at most a_min; a_min itself
    /// turns the emergency braking off).
    pub emergency_min_mps2: f64,
}

impl Limits {
    /// The constant deceleration [m/s^2, positive] from the next step on that stops the
    /// follower `d0` behind where the vehicle ahead stops braking at the comfort limit
    /// from now (the follower moves a step at its speed first); infinite where that room
    /// is gone already.
    pub fn needed_deceleration(&self, s: &Sensed, d0_m: f64, dt_s: f64) -> f64 {
        let comfort = -self.comfort_min_mps2;
        let (v, ahead) = (s.speed_mps.max(0.0), s.ahead_speed_mps.max(0.0));
        let room = s.gap_m - d0_m - v * dt_s + ahead * ahead / (2.0 * comfort);
        if v == 0.0 {
            0.0
        } else if room > 0.0 {
            v * v / (2.0 * room)
        } else {
            f64::INFINITY
        }
    }
}

/// A law with its per-follower state (CACC's filtered input, its V2V links), kept between
/// steps.
#[derive(Debug, Clone)]
pub struct LawCore {
    law: Law,
    acc: AccParams,
    cacc: CaccParams,
    /// CACC's desired acceleration per follower at the last step [m/s^2]; empty before the
    /// first step of a run.
    desired_mps2: Vec<f64>,
    /// CACC over a V2V link that is not ideal: each follower's link from the vehicle ahead,
    /// and the newest desired acceleration it heard [m/s^2].
    v2v: Vec<(Link<f64>, f64)>,
}

impl LawCore {
    pub fn new(law: Law, acc: AccParams, cacc: CaccParams) -> Self {
        Self { law, acc, cacc, desired_mps2: Vec::new(), v2v: Vec::new() }
    }

    /// Forgets the per-follower state: a new run starts.
    pub fn reset(&mut self) {
        self.desired_mps2.clear();
        self.v2v.clear();
    }

    /// What follower `i` hears at `now_s` [s] of the vehicle ahead, which sends `sent_mps2`.
    fn hear(&mut self, i: usize, followers: usize, now_s: f64, sent_mps2: f64) -> f64 {
        let outages = &self.cacc.v2v_outages;
        if self.law != Law::Cacc || (self.cacc.v2v.is_ideal() && outages.vehicle.is_empty()) {
            return sent_mps2;
        }
        if self.v2v.len() != followers {
            let (params, seed) = (self.cacc.v2v, u64::from(self.cacc.v2v_seed));
            self.v2v = (0..followers as u64).map(|k| (Link::new(params, seed, k), 0.0)).collect();
        }
        let now_s = whole_nanoseconds(now_s);
        // Follower i + 1 hears vehicle i (the leader, 0, has no outages).
        let down = outages.is_out(i as u32 + 1, now_s) || (i > 0 && outages.is_out(i as u32, now_s));
        let (link, heard) = &mut self.v2v[i];
        link.send(now_s, down, sent_mps2);
        if let Some(d) = link.deliver_by(now_s).pop() {
            *heard = d.content;
        }
        *heard
    }

    /// Desired accelerations [m/s^2] of the followers, front to back, within
    /// `limits` ([`Limits`]), at `now_s` [s] with the leader's desired acceleration
    /// `leader_desired_mps2`. `sensed(i, ahead_desired)` is follower i's measurement, given
    /// the desired acceleration it heard of the vehicle ahead over V2V (`cacc.v2v`); what
    /// CACC's vehicle ahead sends is the value commanded, limits applied, as a vehicle sends
    /// what it commands.
    pub fn desired(
        &mut self,
        followers: usize,
        dt_s: f64,
        now_s: f64,
        leader_desired_mps2: f64,
        limits: Limits,
        mut sensed: impl FnMut(usize, f64) -> Sensed,
    ) -> Vec<f64> {
        if self.desired_mps2.len() != followers {
            self.desired_mps2.clear();
        }
        let mut out: Vec<f64> = Vec::with_capacity(followers);
        for i in 0..followers {
            let sent = if i == 0 { leader_desired_mps2 } else { out[i - 1] };
            let ahead = self.hear(i, followers, now_s, sent);
            let s = sensed(i, ahead);
            let a = match self.law {
                Law::Mpc => unreachable!("the MPC is not a per-vehicle law"),
                Law::Acc => {
                    let p = &self.acc;
                    (s.ahead_speed_mps - s.speed_mps + p.lambda_per_s * (s.gap_m - p.standstill_m - p.time_gap_s * s.speed_mps)) / p.time_gap_s
                }
                Law::Cacc => {
                    let p = &self.cacc;
                    let e = s.gap_m - p.standstill_m - p.time_gap_s * s.speed_mps;
                    // Before the first step the filter holds what the vehicle does.
                    let last = self.desired_mps2.get(i).copied().unwrap_or(s.acceleration_mps2);
                    // The own acceleration in the spacing error's rate is the one the law
                    // commanded a step ago, which the lag plant has now: the same as the
                    // measured one on the model, without the actuator's noise, which a
                    // measured acceleration passes on amplified (1 m/s of speed noise is
                    // several m/s^2).
                    let de = s.ahead_speed_mps - s.speed_mps - p.time_gap_s * last;
                    let beta = dt_s / p.time_gap_s;
                    (1.0 - beta) * last + beta * (p.kp_per_s2 * e + p.kd_per_s * de + s.ahead_desired_mps2)
                }
            };
            let standstill_m = match self.law {
                Law::Acc => self.acc.standstill_m,
                _ => self.cacc.standstill_m,
            };
            let needed = limits.needed_deceleration(&s, standstill_m, dt_s);
            let a = if limits.emergency_min_mps2 < limits.comfort_min_mps2 && needed > -limits.comfort_min_mps2 {
                a.min(-needed).max(limits.emergency_min_mps2)
            } else {
                a.clamp(limits.comfort_min_mps2, limits.max_mps2)
            };
            // Brakes stop a vehicle, they do not reverse it: no deceleration beyond what
            // brings the speed of the step after next (the next is the current
            // acceleration's) to zero.
            let next_speed_mps = s.speed_mps + dt_s * s.acceleration_mps2;
            out.push(a.max(-next_speed_mps.max(0.0) / dt_s));
        }
        if self.law == Law::Cacc {
            self.desired_mps2.clone_from(&out);
        }
        out
    }
}

/// The analytic string-stability gain `|Gamma(e^{j w dt})|` of `law` on the plant of
/// equation (1) commanded by `u = v + a tau / dt`: the transfer function from the
/// predecessor's position (equally its speed, acceleration or spacing error) to the
/// follower's, for followers of one law with the predecessor a follower too, without
/// saturation. `None` for the MPC, which is not one law per vehicle.
///
/// The plant from desired to actual acceleration is one step's delay, `A = U / z`; the
/// trapezoid position update makes `X = G U` with `G = dt^2 (z + 1) / (2 z (z - 1)^2)`,
/// speeds `V = S X` with `S = 2 (z - 1) / (dt (z + 1))`, and the acceleration `A = D V`
/// with `D = (z - 1) / dt`.
pub fn string_gain(law: Law, acc: &AccParams, cacc: &CaccParams, dt_s: f64, frequency_hz: f64) -> Option<f64> {
    let z = Complex::from_polar(1.0, 2.0 * std::f64::consts::PI * frequency_hz * dt_s);
    let one = Complex::new(1.0, 0.0);
    let g = dt_s * dt_s * (z + one) / (2.0 * z * (z - one) * (z - one));
    let s = 2.0 * (z - one) / (dt_s * (z + one));
    let d = (z - one) / dt_s;
    let gamma = match law {
        Law::Mpc => return None,
        // h U_i = (S + l) X_{i-1} - (S + l + l h S) X_i.
        Law::Acc => {
            let (h, l) = (acc.time_gap_s, acc.lambda_per_s);
            g * (s + l) / (h + g * (s + l + l * h * s))
        }
        // U_i = F (kp E_i + kd E'_i + z^-m U_{i-1}), F = beta z / (z - 1 + beta), with
        // E_i = X_{i-1} - (1 + h S) X_i, E'_i = S X_{i-1} - S (1 + h D) X_i, U_{i-1} = X_{i-1} / G,
        // and m the steps the V2V link delays U_{i-1}.
        Law::Cacc => {
            let (h, kp, kd) = (cacc.time_gap_s, cacc.kp_per_s2, cacc.kd_per_s);
            let beta = dt_s / h;
            let f = beta * z / (z - one + beta);
            let gi = one / g;
            let heard = z.powi(-(cacc.v2v_delay_steps(dt_s) as i32));
            f * (kp + kd * s + heard * gi) / (gi + f * (kp * (one + h * s) + kd * s * (one + h * d)))
        }
    };
    Some(gamma.norm())
}

/// A gain up to `1 + STRING_STABLE_TOLERANCE` counts as string stable: followers that repeat
/// the motion ahead exactly (the MPC on constant-distance references) measure 1 to about
/// 1e-5, and a law's gain tends to 1 at low frequency.
pub const STRING_STABLE_TOLERANCE: f64 = 1e-3;

/// The largest analytic gain of `law` over 600 log-spaced frequencies from 1/1000 of the
/// Nyquist frequency to it, and the frequency [Hz] where it is.
pub fn peak_gain(law: Law, acc: &AccParams, cacc: &CaccParams, dt_s: f64) -> Option<(f64, f64)> {
    let nyquist_hz = 0.5 / dt_s;
    (0..600)
        .map(|k| nyquist_hz * 10f64.powf(-3.0 + 3.0 * k as f64 / 599.0))
        .map(|f| string_gain(law, acc, cacc, dt_s, f).map(|g| (g, f)))
        .try_fold((0.0, 0.0), |best: (f64, f64), g| g.map(|g| if g.0 > best.0 { g } else { best }))
}

/// The smallest time gap [s] (to 1 ms) from which `law` with its other gains is string
/// stable by [`peak_gain`] within [`STRING_STABLE_TOLERANCE`]; `None` for the MPC, or where
/// it is not even at 10 s. Longer gaps are taken to stay stable, as they do for these laws.
pub fn critical_time_gap(law: Law, acc: &AccParams, cacc: &CaccParams, dt_s: f64) -> Option<f64> {
    let stable = |h: f64| {
        let (acc, cacc) = (AccParams { time_gap_s: h, ..*acc }, CaccParams { time_gap_s: h, ..cacc.clone() });
        peak_gain(law, &acc, &cacc, dt_s).map(|(g, _)| g <= 1.0 + STRING_STABLE_TOLERANCE)
    };
    // CACC's filter needs h above dt/2.
    let (mut lo, mut hi) = (dt_s / 2.0 + 1e-9, 10.0);
    if !stable(hi)? {
        return None;
    }
    if stable(lo)? {
        return Some(lo);
    }
    while hi - lo > 1e-3 {
        let mid = (lo + hi) / 2.0;
        if stable(mid)? {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some(hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use platoon_plant::vehicle::VehicleKinematics;

    /// Two followers of `law` behind a leader driving `v(t)`, simulated on the plant of
    /// equation (1) with the law's commands, return the second follower's position per step
    /// over the first's: the transfer function measured by its definition.
    fn simulate(law: Law, cacc: CaccParams, frequency_hz: f64, dt: f64) -> f64 {
        let tau = 0.15;
        let mut core = LawCore::new(law, AccParams::default(), cacc);
        let w = 2.0 * std::f64::consts::PI * frequency_hz;
        let (v0, amp) = (20.0, 0.5);
        let leader = |k: usize| v0 + amp * (w * k as f64 * dt).sin();
        let steps = (400.0 / dt) as usize;
        // Leader first, at the gaps of the spacing policy for v0.
        let g = match law {
            Law::Acc => 5.0 + 1.2 * v0,
            _ => 5.0 + 0.5 * v0,
        };
        let at = |p: f64| VehicleKinematics { position_m: p, speed_mps: v0, acceleration_mps2: 0.0 };
        let mut x = [at(0.0), at(-g), at(-2.0 * g)];
        let mut speeds: Vec<[f64; 2]> = Vec::new();
        for k in 0..steps {
            let a_lead = (leader(k + 1) - leader(k)) / dt;
            let a_next = (leader(k + 2) - leader(k + 1)) / dt;
            let limits = Limits { comfort_min_mps2: -100.0, max_mps2: 100.0, emergency_min_mps2: -100.0 };
            let desired = core.desired(2, dt, k as f64 * dt, a_next, limits, |i, ahead| Sensed {
                gap_m: x[i].position_m - x[i + 1].position_m,
                ahead_speed_mps: x[i].speed_mps,
                ahead_desired_mps2: ahead,
                speed_mps: x[i + 1].speed_mps,
                acceleration_mps2: x[i + 1].acceleration_mps2,
            });
            // The leader follows its profile exactly; the followers by equation (1).
            x[0] = VehicleKinematics { acceleration_mps2: a_lead, ..x[0] }.step(0.0, dt, tau);
            x[0].acceleration_mps2 = a_next;
            for i in 1..3 {
                x[i] = x[i].step(x[i].speed_mps + desired[i - 1] * tau / dt, dt, tau);
            }
            speeds.push([x[1].speed_mps, x[2].speed_mps]);
        }
        // The speeds' amplitudes at w over whole periods of the run's second half.
        let period = (1.0 / (frequency_hz * dt)).round() as usize;
        let window = period * ((steps / 2) / period);
        let amp_of = |j: usize| {
            let tail = &speeds[steps - window..];
            let mean = tail.iter().map(|s| s[j]).sum::<f64>() / window as f64;
            let c: Complex<f64> = tail.iter().enumerate().map(|(k, s)| Complex::from_polar(s[j] - mean, -w * k as f64 * dt)).sum();
            c.norm()
        };
        amp_of(1) / amp_of(0)
    }

    #[test]
    fn the_analytic_gains_are_what_the_laws_do_on_the_lag_plant() {
        let dt = 0.1;
        // CACC also hearing the vehicle ahead a step late, and over 0.25 s (three steps).
        let late = |latency_s| CaccParams { v2v: LinkParams { latency_s, ..Default::default() }, ..Default::default() };
        for (law, cacc) in [(Law::Acc, CaccParams::default()), (Law::Cacc, CaccParams::default()), (Law::Cacc, late(0.1)), (Law::Cacc, late(0.25))] {
            for f in [0.05, 0.2, 0.5] {
                let analytic = string_gain(law, &AccParams::default(), &cacc, dt, f).unwrap();
                let measured = simulate(law, cacc.clone(), f, dt);
                assert!((measured / analytic - 1.0).abs() < 1e-3, "{law:?} ({} s) at {f} Hz: measured {measured}, analytic {analytic}", cacc.v2v.latency_s);
            }
        }
        // Two steps of delay and more cost string stability: CACC needs a longer time gap to
        // keep it (0.10 s at once, 0.60 s at 0.2 s, 1.17 s at 0.5 s), and the default 0.5 s
        // amplifies at 0.2 s.
        let gap = |cacc: CaccParams| critical_time_gap(Law::Cacc, &AccParams::default(), &cacc, dt).unwrap();
        let (at_once, two, five) = (gap(CaccParams::default()), gap(late(0.2)), gap(late(0.5)));
        assert!(at_once < 0.11 && (0.55..0.65).contains(&two) && (1.1..1.25).contains(&five), "{at_once} {two} {five}");
        assert!(peak_gain(Law::Cacc, &AccParams::default(), &late(0.2), dt).unwrap().0 > 1.01);
        assert_eq!(string_gain(Law::Mpc, &AccParams::default(), &CaccParams::default(), dt, 0.1), None);
    }

    #[test]
    fn a_follower_cut_off_holds_what_it_heard_last_and_the_one_behind_it_too() {
        // Follower 2's links down from 0.5 s to 1 s: it hears nothing of follower 1, and
        // follower 3 nothing of it.
        let outages = Outages { vehicle: vec![2], start_s: vec![0.5], end_s: vec![1.0] };
        let cacc = CaccParams { v2v_outages: outages, ..Default::default() };
        let mut core = LawCore::new(Law::Cacc, AccParams::default(), cacc);
        let limits = Limits { comfort_min_mps2: -100.0, max_mps2: 100.0, emergency_min_mps2: -100.0 };
        let (mut heard, mut sent) = (Vec::new(), Vec::new());
        for k in 0..15 {
            let mut step_heard = [0.0; 3];
            let out = core.desired(3, 0.1, k as f64 * 0.1, 0.1 * k as f64, limits, |i, ahead| {
                step_heard[i] = ahead;
                Sensed { gap_m: 20.0, ahead_speed_mps: 20.0, ahead_desired_mps2: ahead, speed_mps: 20.0, acceleration_mps2: 0.0 }
            });
            heard.push(step_heard);
            sent.push(out);
        }
        for k in 0..15 {
            let cut = (5..10).contains(&k);
            assert_eq!(heard[k][0], 0.1 * k as f64, "the leader reaches follower 1 at {k}");
            let (expect_2, expect_3) = if cut { (sent[4][0], sent[4][1]) } else { (sent[k][0], sent[k][1]) };
            assert_eq!((heard[k][1], heard[k][2]), (expect_2, expect_3), "step {k}");
        }
    }

    #[test]
    fn the_gains_are_one_at_low_frequency() {
        for law in [Law::Acc, Law::Cacc] {
            let g = string_gain(law, &AccParams::default(), &CaccParams::default(), 0.1, 1e-6).unwrap();
            assert!((g - 1.0).abs() < 1e-6, "{law:?}: {g}");
        }
    }
}
