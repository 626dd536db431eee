//! The classic per-vehicle car-following laws, beside the MPC: each follower's command from
//! its own sensors (the gap to the vehicle ahead, its own position, speed and acceleration,
//! the speed of the vehicle ahead as a radar measures it) and, for the cooperative laws, the
//! [`Beacon`] one other vehicle broadcasts over V2V: the vehicle ahead's for CACC and PATH's
//! CACC, the leader's for the consensus law. One law per follower; no follower sees more.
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
    /// PATH's CACC (Milanés and Shladover, Transportation Research Part C 48, 2014): the
    /// speed command `v + kp e + kd e'`, with `e = gap - d0 - h v`, `e' = v_ahead - v - h a`,
    /// `v_ahead` the predecessor's speed over V2V and `a` the acceleration it commanded a
    /// step ago (as `cacc`, without the actuator's noise).
    PathCacc,
    /// The consensus law of Santini et al. (INFOCOM 2015) as Plexe runs it:
    /// `a = -b (v - v_0) + mean over {leader, predecessor} of k_j (x_j - x - d_j)`, the
    /// leader's position and speed `x_0`, `v_0` over V2V, the predecessor's by radar, and
    /// `d_j` as many gaps `d0 + h v_0` as lie between.
    Consensus,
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
    /// The V2V link of every cooperative law (`cacc`, `path_cacc`, `consensus`) over which
    /// each follower hears the beacon of the vehicle ahead (`consensus`: of the leader),
    /// ideal by default: sent every step, the newest arrived by then used, the last one held
    /// while none comes (before any: no feedforward for `cacc`, the radar's speed for
    /// `path_cacc`, no control for `consensus`).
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

/// PATH's CACC's parameters (Milanés and Shladover 2014; its V2V link is `cacc.v2v`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct PathCaccParams {
    /// Time gap h of the spacing policy `d0 + h v` (the paper's 0.6 s).
    #[schemars(range(min = 0.05, max = 10.0), extend("x-unit" = "s"))]
    pub time_gap_s: f64,
    /// Gap d0 at a standstill (the published law counts the vehicle length there).
    #[schemars(range(min = 0.0, max = 1000.0), extend("x-unit" = "m"))]
    pub standstill_m: f64,
    /// kp, from the gap error to the speed command (the paper's 0.45).
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "1/s"))]
    pub kp_per_s: f64,
    /// kd, from the gap error's rate to the speed command (the paper's 0.25).
    #[schemars(range(min = 0.0, max = 100.0))]
    pub kd: f64,
}

impl Default for PathCaccParams {
    fn default() -> Self {
        Self { time_gap_s: 0.6, standstill_m: 5.0, kp_per_s: 0.45, kd: 0.25 }
    }
}

/// The consensus law's parameters, Plexe's defaults for Santini et al.'s law (b = 1800 kg/s,
/// k = 460 N/m to the leader for the first follower, 80 N/m to the leader and 860 N/m to the
/// predecessor for the others, over a mass of 1000 kg; h = 0.8 s, 15 m at a standstill). Its
/// V2V link (the leader's beacons to every follower) is `cacc.v2v`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ConsensusParams {
    /// Time gap h of the spacing policy `d0 + h v_0`, on the leader's speed.
    #[schemars(range(min = 0.0, max = 10.0), extend("x-unit" = "s"))]
    pub time_gap_s: f64,
    /// Gap d0 at a standstill.
    #[schemars(range(min = 0.0, max = 1000.0), extend("x-unit" = "m"))]
    pub standstill_m: f64,
    /// b per unit mass: the gain on the speed difference to the leader.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "1/s"))]
    pub speed_gain_per_s: f64,
    /// k per unit mass from the first follower to the leader.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "1/s^2"))]
    pub first_follower_gain_per_s2: f64,
    /// k per unit mass from the other followers to the leader.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "1/s^2"))]
    pub leader_gain_per_s2: f64,
    /// k per unit mass from the other followers to their predecessor.
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "1/s^2"))]
    pub predecessor_gain_per_s2: f64,
}

impl Default for ConsensusParams {
    fn default() -> Self {
        Self {
            time_gap_s: 0.8,
            standstill_m: 15.0,
            speed_gain_per_s: 1.8,
            first_follower_gain_per_s2: 0.46,
            leader_gain_per_s2: 0.08,
            predecessor_gain_per_s2: 0.86,
        }
    }
}

/// A law and the parameters of every law.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LawParams {
    pub law: Law,
    pub acc: AccParams,
    pub cacc: CaccParams,
    pub path_cacc: PathCaccParams,
    pub consensus: ConsensusParams,
}

impl LawParams {
    /// The gap d0 the law keeps at a standstill [m] (the MPC: none).
    fn standstill_m(&self) -> f64 {
        match self.law {
            Law::Mpc => 0.0,
            Law::Acc => self.acc.standstill_m,
            Law::Cacc => self.cacc.standstill_m,
            Law::PathCacc => self.path_cacc.standstill_m,
            Law::Consensus => self.consensus.standstill_m,
        }
    }

    /// These parameters with the law's time gap `h` [s].
    pub fn with_time_gap(&self, h: f64) -> Self {
        let mut p = self.clone();
        match p.law {
            Law::Mpc => {}
            Law::Acc => p.acc.time_gap_s = h,
            Law::Cacc => p.cacc.time_gap_s = h,
            Law::PathCacc => p.path_cacc.time_gap_s = h,
            Law::Consensus => p.consensus.time_gap_s = h,
        }
        p
    }

    /// Whether the law listens to V2V (and so to `cacc.v2v`).
    fn cooperative(&self) -> bool {
        matches!(self.law, Law::Cacc | Law::PathCacc | Law::Consensus)
    }
}

/// What a vehicle broadcasts over V2V every step, as a CAM or BSM beacon does.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Beacon {
    /// Where it is [m] and how fast it goes [m/s].
    pub position_m: f64,
    pub speed_mps: f64,
    /// The acceleration it has commanded [m/s^2] (a leader's: the one it will have).
    pub desired_mps2: f64,
}

/// A beacon as a follower heard it: the newest arrived, and when it was sent [s].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heard {
    pub beacon: Beacon,
    pub sent_s: f64,
}

/// What one follower measures at a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensed {
    /// Gap to the vehicle ahead, front to front [m].
    pub gap_m: f64,
    /// The vehicle ahead's speed [m/s].
    pub ahead_speed_mps: f64,
    /// Own position [m], speed [m/s] and acceleration [m/s^2].
    pub position_m: f64,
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
        self.needed_deceleration_behind(s, d0_m, dt_s, -self.comfort_min_mps2)
    }

    /// [`Limits::needed_deceleration`] behind a vehicle ahead that brakes at
    /// `ahead_decel_mps2` (positive) from now.
    pub fn needed_deceleration_behind(&self, s: &Sensed, d0_m: f64, dt_s: f64, ahead_decel_mps2: f64) -> f64 {
        let (v, ahead) = (s.speed_mps.max(0.0), s.ahead_speed_mps.max(0.0));
        let room = s.gap_m - d0_m - v * dt_s + ahead * ahead / (2.0 * ahead_decel_mps2);
        if v == 0.0 {
            0.0
        } else if room > 0.0 {
            v * v / (2.0 * room)
        } else {
            f64::INFINITY
        }
    }
}

/// A law with its per-follower state (the CACCs' last desired acceleration, the V2V links),
/// kept between steps.
#[derive(Debug, Clone)]
pub struct LawCore {
    params: LawParams,
    /// The desired acceleration per follower at the last step [m/s^2] (CACC's filter state,
    /// and the own acceleration of both CACCs); empty before the first step of a run.
    desired_mps2: Vec<f64>,
    /// A cooperative law over a V2V link that is not ideal: each follower's link from the
    /// vehicle it listens to (the one ahead; the consensus law's leader), and the newest
    /// beacon it heard.
    v2v: Vec<(Link<Beacon>, Option<Heard>)>,
}

impl LawCore {
    pub fn new(params: LawParams) -> Self {
        Self { params, desired_mps2: Vec::new(), v2v: Vec::new() }
    }

    /// Forgets the per-follower state: a new run starts.
    pub fn reset(&mut self) {
        self.desired_mps2.clear();
        self.v2v.clear();
    }

    /// What follower `i` hears at `now_s` [s] of the vehicle it listens to (`sender`, 0 the
    /// leader), which sends `sent`.
    fn hear(&mut self, i: usize, followers: usize, now_s: f64, sender: usize, sent: Beacon) -> Option<Heard> {
        let cacc = &self.params.cacc;
        let outages = &cacc.v2v_outages;
        if cacc.v2v.is_ideal() && outages.vehicle.is_empty() {
            return Some(Heard { beacon: sent, sent_s: now_s });
        }
        if self.v2v.len() != followers {
            let (params, seed) = (cacc.v2v, u64::from(cacc.v2v_seed));
            self.v2v = (0..followers as u64).map(|k| (Link::new(params, seed, k), None)).collect();
        }
        let now_s = whole_nanoseconds(now_s);
        // Follower i is vehicle i + 1; the leader, 0, has no outages.
        let down = outages.is_out(i as u32 + 1, now_s) || (sender > 0 && outages.is_out(sender as u32, now_s));
        let (link, heard) = &mut self.v2v[i];
        link.send(now_s, down, sent);
        if let Some(d) = link.deliver_by(now_s).pop() {
            *heard = Some(Heard { beacon: d.content, sent_s: d.measured_s });
        }
        *heard
    }

    /// Desired accelerations [m/s^2] of the followers, front to back, within
    /// `limits` ([`Limits`]), at `now_s` [s], the leader sending `leader`. `sensed(i)` is
    /// follower i's measurement; what a follower broadcasts is its position, speed and the
    /// acceleration it commands, limits applied. `tau_s` is the lag model's time constant
    /// per follower (one per follower), through which PATH's CACC's speed command becomes
    /// an acceleration.
    pub fn desired(&mut self, dt_s: f64, tau_s: &[f64], now_s: f64, leader: Beacon, limits: Limits, mut sensed: impl FnMut(usize) -> Sensed) -> Vec<f64> {
        let followers = tau_s.len();
        if self.desired_mps2.len() != followers {
            self.desired_mps2.clear();
        }
        let mut out: Vec<f64> = Vec::with_capacity(followers);
        let mut sent = leader;
        for (i, &tau) in tau_s.iter().enumerate() {
            let s = sensed(i);
            // Who follower i listens to: the vehicle ahead, or the consensus law's leader.
            let (sender, message) = if self.params.law == Law::Consensus { (0, leader) } else { (i, sent) };
            let heard = if self.params.cooperative() { self.hear(i, followers, now_s, sender, message) } else { None };
            let p = &self.params;
            let a = match p.law {
                Law::Mpc => unreachable!("the MPC is not a per-vehicle law"),
                Law::Acc => {
                    let p = &p.acc;
                    (s.ahead_speed_mps - s.speed_mps + p.lambda_per_s * (s.gap_m - p.standstill_m - p.time_gap_s * s.speed_mps)) / p.time_gap_s
                }
                Law::Cacc => {
                    let p = &p.cacc;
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
                    // Nothing heard yet: no feedforward.
                    let ahead_desired = heard.map_or(0.0, |h| h.beacon.desired_mps2);
                    (1.0 - beta) * last + beta * (p.kp_per_s2 * e + p.kd_per_s * de + ahead_desired)
                }
                Law::PathCacc => {
                    let p = &p.path_cacc;
                    // The predecessor's speed as its beacon says (the radar's until one came).
                    let ahead_mps = heard.map_or(s.ahead_speed_mps, |h| h.beacon.speed_mps);
                    let e = s.gap_m - p.standstill_m - p.time_gap_s * s.speed_mps;
                    // The own acceleration as CACC takes it: commanded a step ago.
                    let own_mps2 = self.desired_mps2.get(i).copied().unwrap_or(s.acceleration_mps2);
                    let de = ahead_mps - s.speed_mps - p.time_gap_s * own_mps2;
                    // The speed command v + kp e + kd e', as the acceleration it gives.
                    (p.kp_per_s * e + p.kd * de) * dt_s / tau
                }
                Law::Consensus => match heard {
                    // As in Plexe, no control before the leader has been heard.
                    None => 0.0,
                    Some(h) => {
                        let p = &p.consensus;
                        let v0 = h.beacon.speed_mps;
                        // Where the leader is now, from where it was and its speed then.
                        let x0 = h.beacon.position_m + v0 * (now_s - h.sent_s);
                        let spacing = p.standstill_m + p.time_gap_s * v0;
                        let to_leader = x0 - s.position_m - (i + 1) as f64 * spacing;
                        let position_term = if i == 0 {
                            p.first_follower_gain_per_s2 * to_leader
                        } else {
                            (p.leader_gain_per_s2 * to_leader + p.predecessor_gain_per_s2 * (s.gap_m - spacing)) / 2.0
                        };
                        position_term - p.speed_gain_per_s * (s.speed_mps - v0)
                    }
                },
            };
            let needed = limits.needed_deceleration(&s, p.standstill_m(), dt_s);
            let a = if limits.emergency_min_mps2 < limits.comfort_min_mps2 && needed > -limits.comfort_min_mps2 {
                a.min(-needed).max(limits.emergency_min_mps2)
            } else {
                a.clamp(limits.comfort_min_mps2, limits.max_mps2)
            };
            // Brakes stop a vehicle, they do not reverse it: no deceleration beyond what
            // brings the speed of the step after next (the next is the current
            // acceleration's) to zero.
            let next_speed_mps = s.speed_mps + dt_s * s.acceleration_mps2;
            let a = a.max(-next_speed_mps.max(0.0) / dt_s);
            sent = Beacon { position_m: s.position_m, speed_mps: s.speed_mps, desired_mps2: a };
            out.push(a);
        }
        if matches!(self.params.law, Law::Cacc | Law::PathCacc) {
            self.desired_mps2.clone_from(&out);
        }
        out
    }
}

/// The analytic string-stability gain `|Gamma(e^{j w dt})|` of the law of `p` on the plant
/// of equation (1) with time constant `tau_s` [s], commanded by `u = v + a tau / dt`: the
/// transfer function from the predecessor's position (equally its speed, acceleration or
/// spacing error) to the follower's, for followers of one law with the predecessor a follower
/// too, without saturation. `None` for the MPC, which is not one law per vehicle, and for the
/// consensus law, whose followers also follow the leader.
///
/// The plant from desired to actual acceleration is one step's delay, `A = U / z`; the
/// trapezoid position update makes `X = G U` with `G = dt^2 (z + 1) / (2 z (z - 1)^2)`,
/// speeds `V = S X` with `S = 2 (z - 1) / (dt (z + 1))`, and the acceleration `A = D V`
/// with `D = (z - 1) / dt`.
pub fn string_gain(p: &LawParams, tau_s: f64, dt_s: f64, frequency_hz: f64) -> Option<f64> {
    let z = Complex::from_polar(1.0, 2.0 * std::f64::consts::PI * frequency_hz * dt_s);
    let one = Complex::new(1.0, 0.0);
    let g = dt_s * dt_s * (z + one) / (2.0 * z * (z - one) * (z - one));
    let s = 2.0 * (z - one) / (dt_s * (z + one));
    let d = (z - one) / dt_s;
    // What the V2V link delays by m steps arrives as z^-m of what was sent.
    let heard = z.powi(-(p.cacc.v2v_delay_steps(dt_s) as i32));
    let gamma = match p.law {
        Law::Mpc | Law::Consensus => return None,
        // h U_i = (S + l) X_{i-1} - (S + l + l h S) X_i.
        Law::Acc => {
            let (h, l) = (p.acc.time_gap_s, p.acc.lambda_per_s);
            g * (s + l) / (h + g * (s + l + l * h * s))
        }
        // U_i = F (kp E_i + kd E'_i + z^-m U_{i-1}), F = beta z / (z - 1 + beta), with
        // E_i = X_{i-1} - (1 + h S) X_i, E'_i = S X_{i-1} - S (1 + h D) X_i, U_{i-1} = X_{i-1} / G.
        Law::Cacc => {
            let (h, kp, kd) = (p.cacc.time_gap_s, p.cacc.kp_per_s2, p.cacc.kd_per_s);
            let beta = dt_s / h;
            let f = beta * z / (z - one + beta);
            let gi = one / g;
            f * (kp + kd * s + heard * gi) / (gi + f * (kp * (one + h * s) + kd * s * (one + h * d)))
        }
        // U_i = c (kp E_i + kd E'_i), c = dt / tau, with E'_i = z^-m S X_{i-1} - S (1 + h D) X_i:
        // the predecessor's speed heard over V2V, the own acceleration measured.
        Law::PathCacc => {
            let (h, kp, kd) = (p.path_cacc.time_gap_s, p.path_cacc.kp_per_s, p.path_cacc.kd);
            let c = dt_s / tau_s;
            c * (kp + kd * heard * s) / (one / g + c * (kp * (one + h * s) + kd * s * (one + h * d)))
        }
    };
    Some(gamma.norm())
}

/// A gain up to `1 + STRING_STABLE_TOLERANCE` counts as string stable: followers that repeat
/// the motion ahead exactly (the MPC on constant-distance references) measure 1 to about
/// 1e-5, and a law's gain tends to 1 at low frequency.
pub const STRING_STABLE_TOLERANCE: f64 = 1e-3;

/// The largest analytic gain of the law of `p` over 600 log-spaced frequencies from 1/1000 of
/// the Nyquist frequency to it, and the frequency [Hz] where it is.
pub fn peak_gain(p: &LawParams, tau_s: f64, dt_s: f64) -> Option<(f64, f64)> {
    let nyquist_hz = 0.5 / dt_s;
    (0..600)
        .map(|k| nyquist_hz * 10f64.powf(-3.0 + 3.0 * k as f64 / 599.0))
        .map(|f| string_gain(p, tau_s, dt_s, f).map(|g| (g, f)))
        .try_fold((0.0, 0.0), |best: (f64, f64), g| g.map(|g| if g.0 > best.0 { g } else { best }))
}

/// The smallest time gap [s] (to 1 ms) from which the law of `p` with its other gains is
/// string stable by [`peak_gain`] within [`STRING_STABLE_TOLERANCE`]; `None` where
/// [`string_gain`] is, or where it is not even at 10 s. Longer gaps are taken to stay
/// stable, as they do for these laws.
pub fn critical_time_gap(p: &LawParams, tau_s: f64, dt_s: f64) -> Option<f64> {
    let stable = |h: f64| peak_gain(&p.with_time_gap(h), tau_s, dt_s).map(|(g, _)| g <= 1.0 + STRING_STABLE_TOLERANCE);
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
    fn simulate(params: &LawParams, frequency_hz: f64, dt: f64) -> f64 {
        let tau = 0.15;
        let mut core = LawCore::new(params.clone());
        let w = 2.0 * std::f64::consts::PI * frequency_hz;
        let (v0, amp) = (20.0, 0.5);
        let leader = |k: usize| v0 + amp * (w * k as f64 * dt).sin();
        let steps = (400.0 / dt) as usize;
        // Leader first, at the gaps of the spacing policy for v0.
        let g = match params.law {
            Law::Acc => 5.0 + 1.2 * v0,
            Law::PathCacc => 5.0 + 0.6 * v0,
            _ => 5.0 + 0.5 * v0,
        };
        let at = |p: f64| VehicleKinematics { position_m: p, speed_mps: v0, acceleration_mps2: 0.0 };
        let mut x = [at(0.0), at(-g), at(-2.0 * g)];
        let mut speeds: Vec<[f64; 2]> = Vec::new();
        for k in 0..steps {
            let a_lead = (leader(k + 1) - leader(k)) / dt;
            let a_next = (leader(k + 2) - leader(k + 1)) / dt;
            let limits = Limits { comfort_min_mps2: -100.0, max_mps2: 100.0, emergency_min_mps2: -100.0 };
            let leader = Beacon { position_m: x[0].position_m, speed_mps: x[0].speed_mps, desired_mps2: a_next };
            let desired = core.desired(dt, &[tau; 2], k as f64 * dt, leader, limits, |i| Sensed {
                gap_m: x[i].position_m - x[i + 1].position_m,
                ahead_speed_mps: x[i].speed_mps,
                position_m: x[i + 1].position_m,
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

    fn law(law: Law) -> LawParams {
        LawParams { law, ..Default::default() }
    }

    /// `law` hearing over a V2V link of `latency_s` [s].
    fn late(law: Law, latency_s: f64) -> LawParams {
        let cacc = CaccParams { v2v: LinkParams { latency_s, ..Default::default() }, ..Default::default() };
        LawParams { law, cacc, ..Default::default() }
    }

    #[test]
    fn the_analytic_gains_are_what_the_laws_do_on_the_lag_plant() {
        let dt = 0.1;
        // The cooperative laws also hearing the vehicle ahead a step late, and over 0.25 s
        // (three steps).
        let mut cases = vec![law(Law::Acc)];
        for l in [Law::Cacc, Law::PathCacc] {
            cases.extend([law(l), late(l, 0.1), late(l, 0.25)]);
        }
        for p in &cases {
            for f in [0.05, 0.2, 0.5] {
                let analytic = string_gain(p, 0.15, dt, f).unwrap();
                let measured = simulate(p, f, dt);
                assert!(
                    (measured / analytic - 1.0).abs() < 1e-3,
                    "{:?} ({} s) at {f} Hz: measured {measured}, analytic {analytic}",
                    p.law,
                    p.cacc.v2v.latency_s
                );
            }
        }
        // Two steps of delay and more cost string stability: CACC needs a longer time gap to
        // keep it (0.10 s at once, 0.60 s at 0.2 s, 1.17 s at 0.5 s), and the default 0.5 s
        // amplifies at 0.2 s.
        let gap = |p: LawParams| critical_time_gap(&p, 0.15, dt).unwrap();
        let (at_once, two, five) = (gap(law(Law::Cacc)), gap(late(Law::Cacc, 0.2)), gap(late(Law::Cacc, 0.5)));
        assert!(at_once < 0.11 && (0.55..0.65).contains(&two) && (1.1..1.25).contains(&five), "{at_once} {two} {five}");
        assert!(peak_gain(&late(Law::Cacc, 0.2), 0.15, dt).unwrap().0 > 1.01);
        for l in [Law::Mpc, Law::Consensus] {
            assert_eq!(string_gain(&law(l), 0.15, dt, 0.1), None);
        }
    }

    #[test]
    fn a_follower_cut_off_holds_what_it_heard_last_and_the_one_behind_it_too() {
        // Follower 2's links down from 0.5 s to 1 s: it hears nothing of follower 1, and
        // follower 3 nothing of it.
        let outages = Outages { vehicle: vec![2], start_s: vec![0.5], end_s: vec![1.0] };
        let cacc = CaccParams { v2v_outages: outages, ..Default::default() };
        let mut core = LawCore::new(LawParams { law: Law::Cacc, cacc, ..Default::default() });
        let limits = Limits { comfort_min_mps2: -100.0, max_mps2: 100.0, emergency_min_mps2: -100.0 };
        let (mut heard, mut sent) = (Vec::new(), Vec::new());
        for k in 0..15 {
            let mut step_heard = [0.0; 3];
            let leader = Beacon { desired_mps2: 0.1 * k as f64, ..Default::default() };
            let out = core.desired(0.1, &[0.15; 3], k as f64 * 0.1, leader, limits, |i| Sensed {
                gap_m: 20.0,
                ahead_speed_mps: 20.0,
                position_m: -20.0 * i as f64,
                speed_mps: 20.0,
                acceleration_mps2: 0.0,
            });
            for (i, heard) in step_heard.iter_mut().enumerate() {
                *heard = core.v2v[i].1.map_or(0.0, |h| h.beacon.desired_mps2);
            }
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

    /// `followers` followers of the law of `params` 20 m apart behind a leader at a steady
    /// 20 m/s, all at 20 m/s at first, on the plant of equation (1) for `seconds`: their
    /// final gaps [m] and speeds [m/s].
    fn settle(params: &LawParams, followers: usize, seconds: f64) -> (Vec<f64>, Vec<f64>) {
        let (dt, tau, v0) = (0.1, 0.15, 20.0);
        let mut core = LawCore::new(params.clone());
        let mut x: Vec<VehicleKinematics> =
            (0..=followers).map(|i| VehicleKinematics { position_m: -20.0 * i as f64, speed_mps: v0, acceleration_mps2: 0.0 }).collect();
        let limits = Limits { comfort_min_mps2: -5.0, max_mps2: 5.0, emergency_min_mps2: -5.0 };
        for k in 0..(seconds / dt) as usize {
            let leader = Beacon { position_m: x[0].position_m, speed_mps: v0, desired_mps2: 0.0 };
            let desired = core.desired(dt, &vec![tau; followers], k as f64 * dt, leader, limits, |i| Sensed {
                gap_m: x[i].position_m - x[i + 1].position_m,
                ahead_speed_mps: x[i].speed_mps,
                position_m: x[i + 1].position_m,
                speed_mps: x[i + 1].speed_mps,
                acceleration_mps2: x[i + 1].acceleration_mps2,
            });
            x[0] = x[0].step(v0, dt, tau);
            for i in 1..=followers {
                x[i] = x[i].step(x[i].speed_mps + desired[i - 1] * tau / dt, dt, tau);
            }
        }
        ((0..followers).map(|i| x[i].position_m - x[i + 1].position_m).collect(), x[1..].iter().map(|v| v.speed_mps).collect())
    }

    #[test]
    fn the_consensus_law_takes_its_spacing_behind_a_steady_leader_heard_at_once_or_late() {
        // d0 + h v_0 = 15 m + 0.8 s x 20 m/s. Over a late link a follower places the leader
        // where it is now, from where it was and its speed then: without that it would keep
        // v_0 x latency (6 m) too far back.
        let want = 15.0 + 0.8 * 20.0;
        for p in [law(Law::Consensus), late(Law::Consensus, 0.3)] {
            let (gaps, speeds) = settle(&p, 5, 300.0);
            for (i, (gap, speed)) in gaps.iter().zip(&speeds).enumerate() {
                assert!(
                    (gap - want).abs() < 1e-3 && (speed - 20.0).abs() < 1e-4,
                    "latency {} s, follower {}: gap {gap} m, speed {speed} m/s",
                    p.cacc.v2v.latency_s,
                    i + 1
                );
            }
        }
    }

    #[test]
    fn the_path_cacc_takes_its_spacing_and_hears_the_predecessors_speed() {
        let (gaps, _) = settle(&law(Law::PathCacc), 3, 300.0);
        for gap in gaps {
            assert!((gap - (5.0 + 0.6 * 20.0)).abs() < 1e-3, "{gap}");
        }
        // What it hears is the speed the vehicle ahead sends: 0.5 s late, follower 1 still
        // uses the leader's speed of before a step change for the first steps.
        let mut core = LawCore::new(late(Law::PathCacc, 0.5));
        let limits = Limits { comfort_min_mps2: -100.0, max_mps2: 100.0, emergency_min_mps2: -100.0 };
        let sensed = |_| Sensed { gap_m: 17.0, ahead_speed_mps: 20.0, position_m: 0.0, speed_mps: 20.0, acceleration_mps2: 0.0 };
        let mut first = Vec::new();
        for k in 0..10 {
            let leader = Beacon { speed_mps: if k < 3 { 20.0 } else { 25.0 }, ..Default::default() };
            first.push(core.desired(0.1, &[0.15], k as f64 * 0.1, leader, limits, sensed)[0]);
        }
        // No beacon for 5 steps: the radar's speed, on the spacing; then the leader's 20 m/s
        // of steps 0-2, then its 25 m/s: 0.25 x 5 m/s more speed command.
        assert!(first[..8].iter().all(|&a| a == first[0]), "{first:?}");
        assert!((first[8] - first[0] - 0.25 * 5.0 * 0.1 / 0.15).abs() < 1e-12, "{first:?}");
    }

    #[test]
    fn the_gains_are_one_at_low_frequency() {
        for l in [Law::Acc, Law::Cacc, Law::PathCacc] {
            let g = string_gain(&law(l), 0.15, 0.1, 1e-6).unwrap();
            assert!((g - 1.0).abs() < 1e-6, "{l:?}: {g}");
        }
    }
}
