//! The links between the vehicles and what controls them: latency, jitter, independent and
//! bursty loss, outages. A link carries messages one way (a follower's state to the
//! controller, the controller's command back); each message is lost or arrives
//! `latency + jitter` after it was sent, stamped with the time its content was measured, and
//! a receiver keeps the newest content (one overtaken by a newer message is dropped, as a
//! receiver of periodic state does). Bursty loss is the Gilbert-Elliott two-state Markov
//! model, which fits measured V2V links (Blazek and Mecklenbräuker, 2017): a good and a
//! bad state, a transition drawn per message, a loss probability in each.
//!
//! Every link draws its own seeded stream, three uniforms per message whatever the
//! parameters, so the same seed gives the same losses and delays on every run, in one
//! process as over DDS, and changing one link's parameters leaves the others' draws alone.

use param_schema::RangeError;
use platoon_msgs::PlatoonCommand;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::arbiter::{SpeedsError, MAX_ABS_COMMAND_MPS};

/// The Gilbert-Elliott model of a link: the loss probability depends on a hidden state,
/// good or bad, that changes per message. The stationary share of bad messages is
/// `good_to_bad / (good_to_bad + bad_to_good)`, a burst in the bad state lasts
/// `1 / bad_to_good` messages on average. The default never leaves the good state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GilbertElliott {
    /// Probability per message of going from the good state to the bad one (0: never).
    #[schemars(range(min = 0.0, max = 1.0))]
    pub good_to_bad: f64,
    /// Probability per message of going from the bad state back to the good one.
    #[schemars(range(max = 1.0), extend("exclusiveMinimum" = 0.0))]
    pub bad_to_good: f64,
    /// Loss probability in the good state.
    #[schemars(range(min = 0.0, max = 1.0))]
    pub loss_good: f64,
    /// Loss probability in the bad state.
    #[schemars(range(min = 0.0, max = 1.0))]
    pub loss_bad: f64,
}

impl Default for GilbertElliott {
    fn default() -> Self {
        Self { good_to_bad: 0.0, bad_to_good: 1.0, loss_good: 0.0, loss_bad: 1.0 }
    }
}

/// One direction of one vehicle's link.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LinkParams {
    /// Delay of every message, any value (not only multiples of the control period).
    #[schemars(range(min = 0.0, max = 1.0), extend("x-unit" = "s"))]
    pub latency_s: f64,
    /// Extra delay per message, uniform in [0, jitter_s]; a message overtaken by a newer
    /// one is dropped on arrival.
    #[schemars(range(min = 0.0, max = 1.0), extend("x-unit" = "s"))]
    pub jitter_s: f64,
    /// Probability that a message is lost, independently of any other (on top of `burst`).
    #[schemars(range(min = 0.0, max = 1.0))]
    pub loss: f64,
    /// Bursty loss (Gilbert-Elliott).
    pub burst: GilbertElliott,
}

impl Default for LinkParams {
    fn default() -> Self {
        Self { latency_s: 0.0, jitter_s: 0.0, loss: 0.0, burst: GilbertElliott::default() }
    }
}

impl LinkParams {
    /// Every message arrives at once.
    pub fn is_ideal(&self) -> bool {
        *self == Self::default()
    }
}

/// Followers whose links are all down for a while (a tunnel, a jammed channel): follower
/// `vehicle[i]` from `start_s[i]` to `end_s[i]`, as three lists (ROS 2 parameters hold no
/// lists of structures).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Outages {
    /// The followers (1 is the first).
    #[schemars(extend("items" = {"type": "integer", "minimum": 1}))]
    pub vehicle: Vec<u32>,
    /// When each outage begins.
    #[schemars(extend("items" = {"type": "number", "minimum": 0.0, "x-unit": "s"}))]
    pub start_s: Vec<f64>,
    /// When each ends, after it began.
    #[schemars(extend("items" = {"type": "number", "minimum": 0.0, "x-unit": "s"}))]
    pub end_s: Vec<f64>,
}

/// The links of the platoon that are simulated: the same parameters for every follower's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ChannelParams {
    /// A follower's measured state to the controller, sent at the start of every step: the
    /// controller acts on the newest state it has of each follower, stamped with the time it
    /// was measured (`platoon/state_received`; `platoon/state` stays the ground truth).
    pub state: LinkParams,
    /// The controller's command to a follower: a follower executes the newest command that
    /// arrived, from the instant it arrived (within the step as well): of a plan, the entry
    /// of the current step; of a command without one, the command, held while none comes.
    pub command: LinkParams,
    /// A follower whose plan ran out (newer commands late or lost) ramps the plan's last
    /// entry down at this rate to a stop, as the step arbiter does without commands
    /// (`timing.stop_decel_mps2`); the braking rule stays above it.
    #[schemars(range(max = 10.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "m/s^2"))]
    pub stop_decel_mps2: f64,
    pub outages: Outages,
}

impl Default for ChannelParams {
    fn default() -> Self {
        Self { state: LinkParams::default(), command: LinkParams::default(), stop_decel_mps2: 2.0, outages: Outages::default() }
    }
}

impl ChannelParams {
    /// No link delays or loses anything.
    pub fn is_ideal(&self) -> bool {
        self.state.is_ideal() && self.command.is_ideal() && self.outages.vehicle.is_empty()
    }

    /// The controller receives every state at once.
    pub fn state_is_ideal(&self) -> bool {
        self.state.is_ideal() && self.outages.vehicle.is_empty()
    }

    /// Checks the ranges (the schema's) and that every outage ends after it starts, with
    /// the parameter's key.
    pub fn check(&self) -> Result<(), RangeError> {
        param_schema::check(self)?;
        self.outages.check().map_err(|e| RangeError { key: format!("outages.{}", e.key), ..e })
    }

    /// Whether vehicle `vehicle`'s links are down at `t_s`.
    pub fn is_out(&self, vehicle: u32, t_s: f64) -> bool {
        self.outages.is_out(vehicle, t_s)
    }
}

impl Outages {
    /// Checks that the lists line up and every outage ends after it starts, with the key
    /// within them.
    pub fn check(&self) -> Result<(), RangeError> {
        let n = self.vehicle.len();
        for (key, len) in [("start_s", self.start_s.len()), ("end_s", self.end_s.len())] {
            if len != n {
                return Err(RangeError { key: key.into(), value: format!("{len} values"), allowed: format!("one per entry of outages.vehicle ({n})") });
            }
        }
        if let Some(i) = (0..n).find(|&i| self.end_s[i] <= self.start_s[i]) {
            return Err(RangeError {
                key: format!("end_s[{i}]"),
                value: self.end_s[i].to_string(),
                allowed: format!("after start_s[{i}] = {} s", self.start_s[i]),
            });
        }
        Ok(())
    }

    /// Whether vehicle `vehicle`'s links are down at `t_s` (lists that do not line up,
    /// which [`Outages::check`] refuses, count their common part).
    pub fn is_out(&self, vehicle: u32, t_s: f64) -> bool {
        let n = self.vehicle.len().min(self.start_s.len()).min(self.end_s.len());
        (0..n).any(|i| self.vehicle[i] == vehicle && (self.start_s[i]..self.end_s[i]).contains(&t_s))
    }
}

/// A controller's plan for the platoon: `speeds_mps` follower by follower, the same number
/// of entries each, the first for step `first_step` [m/s] (`PlatoonCommand.plan_mps`).
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub first_step: u64,
    pub speeds_mps: Vec<f64>,
}

impl Plan {
    /// The plan a command carries, if any.
    pub fn from_msg(command: &PlatoonCommand) -> Option<Self> {
        (!command.plan_mps.is_empty()).then(|| Self { first_step: command.plan_step, speeds_mps: command.plan_mps.clone() })
    }

    /// Whether it fits `followers` vehicles: entries for each, every value a speed.
    pub fn check(&self, followers: usize) -> Result<(), SpeedsError> {
        let len = self.speeds_mps.len();
        if followers == 0 || len == 0 || !len.is_multiple_of(followers) {
            return Err(SpeedsError::Plan { len, followers });
        }
        match self.speeds_mps.iter().copied().enumerate().find(|(_, v)| v.is_nan() || v.abs() > MAX_ABS_COMMAND_MPS) {
            Some((k, value)) => Err(SpeedsError::Value { vehicle: k / (len / followers) + 1, value }),
            None => Ok(()),
        }
    }

    /// Follower `i`'s entries, of `followers`.
    pub fn of(&self, i: usize, followers: usize) -> &[f64] {
        let m = self.speeds_mps.len() / followers;
        &self.speeds_mps[i * m..(i + 1) * m]
    }
}

/// What a follower holds from its controller: speed commands for the steps from
/// `first_step` on (a plan; one entry for a command without one) and the residual that came
/// with them [m/s].
#[derive(Debug, Clone, PartialEq)]
pub struct Order {
    pub first_step: u64,
    /// At least one entry.
    pub physics_mps: Vec<f64>,
    pub residual_mps: f64,
    /// After the last entry: hold it (a command without a plan), or ramp it down.
    pub hold: bool,
}

impl Order {
    /// The physics command for `step` [m/s]: the plan's entry, the first one before it
    /// starts; after its end the last entry, held or ramped down at `stop_decel_mps2` from
    /// the step after it ([`crate::arbiter::ramped_down`]).
    pub fn physics_at(&self, step: u64, dt_s: f64, stop_decel_mps2: f64) -> f64 {
        let n = step.saturating_sub(self.first_step) as usize;
        let last = self.physics_mps.len() - 1;
        match self.physics_mps.get(n) {
            Some(&u) => u,
            None if self.hold => self.physics_mps[last],
            None => crate::arbiter::ramped_down(self.physics_mps[last], stop_decel_mps2, (n - last) as f64 * dt_s),
        }
    }
}

/// The orders a follower holds, newest last: it executes the newest one that has begun.
#[derive(Debug, Clone)]
pub struct Orders(Vec<Order>);

impl Orders {
    /// Before anything arrives a follower holds `speed_mps`.
    pub fn new(speed_mps: f64) -> Self {
        Self(vec![Order { first_step: 0, physics_mps: vec![speed_mps], residual_mps: 0.0, hold: true }])
    }

    /// Takes `order`, newer than any held.
    pub fn push(&mut self, order: Order) {
        self.0.push(order);
    }

    /// (physics, residual) for `step` [m/s] from the newest order begun by then (the
    /// oldest held if none has), and forgets those older than it.
    pub fn at(&mut self, step: u64, dt_s: f64, stop_decel_mps2: f64) -> (f64, f64) {
        let current = self.0.iter().rposition(|o| o.first_step <= step).unwrap_or(0);
        self.0.drain(..current);
        let o = &self.0[0];
        (o.physics_at(step, dt_s, stop_decel_mps2), o.residual_mps)
    }
}

/// `t_s` [s] rounded to whole nanoseconds (the resolution of a ROS 2 stamp): the times of
/// the links, so that a latency of whole steps ends exactly at a step, not a rounding error
/// before or after it.
pub fn whole_nanoseconds(t_s: f64) -> f64 {
    (t_s * 1e9).round() / 1e9
}

/// The steps of `dt_s` [s] after which a message sent at the start of a step over a link of
/// `latency_s` [s] has arrived: the latency's, rounded up (a latency a rounding error above
/// whole steps is those steps).
pub fn steps_late(latency_s: f64, dt_s: f64) -> u32 {
    (latency_s / dt_s - 1e-9).ceil().max(0.0) as u32
}

/// A message that arrived: its content, when it was measured, when it arrived [s].
#[derive(Debug, Clone, PartialEq)]
pub struct Delivery<T> {
    pub content: T,
    pub measured_s: f64,
    pub arrival_s: f64,
}

/// One direction of one link with the messages in flight on it.
#[derive(Debug, Clone)]
pub struct Link<T> {
    params: LinkParams,
    rng: ChaCha8Rng,
    bad: bool,
    in_flight: Vec<Delivery<T>>,
    /// The measurement time of the newest content delivered [s].
    newest_s: f64,
    /// Messages sent, lost (by the loss models or an outage), and dropped on arrival as
    /// overtaken.
    pub sent: u64,
    pub lost: u64,
    pub overtaken: u64,
}

impl<T> Link<T> {
    /// A link drawing from stream `stream` of `seed` (one stream per link of a run).
    pub fn new(params: LinkParams, seed: u64, stream: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        Self { params, rng, bad: false, in_flight: Vec::new(), newest_s: f64::NEG_INFINITY, sent: 0, lost: 0, overtaken: 0 }
    }

    /// The messages `links` sent in all, and those they lost.
    pub fn sent_lost(links: &[Self]) -> (u64, u64) {
        links.iter().fold((0, 0), |(sent, lost), l| (sent + l.sent, lost + l.lost))
    }

    /// Sends `content`, measured at `now_s`, unless the link is `down` (an outage): lost, or
    /// in flight until `now_s + latency + jitter`.
    pub fn send(&mut self, now_s: f64, down: bool, content: T) {
        let [transition, loss, jitter]: [f64; 3] = [self.rng.gen(), self.rng.gen(), self.rng.gen()];
        let burst = &self.params.burst;
        self.bad = if self.bad { transition >= burst.bad_to_good } else { transition < burst.good_to_bad };
        let burst_loss = if self.bad { burst.loss_bad } else { burst.loss_good };
        // One draw for both loss models: lost with 1 - (1 - p)(1 - q), each independent.
        let kept = (1.0 - self.params.loss) * (1.0 - burst_loss);
        self.sent += 1;
        if down || loss >= kept {
            self.lost += 1;
            return;
        }
        let arrival_s = whole_nanoseconds(now_s + self.params.latency_s + jitter * self.params.jitter_s);
        self.in_flight.push(Delivery { content, measured_s: now_s, arrival_s });
    }

    /// The messages arrived before `until_s`, in arrival order, each newer than any
    /// delivered before it.
    pub fn deliver_before(&mut self, until_s: f64) -> Vec<Delivery<T>> {
        self.deliver(|arrival_s| arrival_s < until_s)
    }

    /// As [`Link::deliver_before`], with those arriving at `until_s` too.
    pub fn deliver_by(&mut self, until_s: f64) -> Vec<Delivery<T>> {
        self.deliver(|arrival_s| arrival_s <= until_s)
    }

    fn deliver(&mut self, arrived_by: impl Fn(f64) -> bool) -> Vec<Delivery<T>> {
        let (mut arrived, flying): (Vec<_>, Vec<_>) = std::mem::take(&mut self.in_flight).into_iter().partition(|d| arrived_by(d.arrival_s));
        self.in_flight = flying;
        arrived.sort_by(|a, b| a.arrival_s.total_cmp(&b.arrival_s));
        let mut out = Vec::with_capacity(arrived.len());
        for d in arrived {
            if d.measured_s > self.newest_s {
                self.newest_s = d.measured_s;
                out.push(d);
            } else {
                self.overtaken += 1;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bursts of all-lost messages (none lost between them) with the mean loss `mean_loss`
    /// and bursts of `mean_burst_messages` on average.
    fn bursts(mean_loss: f64, mean_burst_messages: f64) -> GilbertElliott {
        let bad_to_good = 1.0 / mean_burst_messages;
        GilbertElliott { good_to_bad: bad_to_good * mean_loss / (1.0 - mean_loss), bad_to_good, loss_good: 0.0, loss_bad: 1.0 }
    }

    /// The long-run share of messages the chain loses.
    fn mean_loss(b: &GilbertElliott) -> f64 {
        let bad = b.good_to_bad / (b.good_to_bad + b.bad_to_good);
        bad * b.loss_bad + (1.0 - bad) * b.loss_good
    }

    /// `n` messages every 0.1 s; which arrived, and when.
    fn run(params: LinkParams, n: usize, seed: u64) -> Vec<Option<f64>> {
        let mut link = Link::new(params, seed, 0);
        let mut arrivals = vec![None; n];
        for k in 0..n {
            link.send(k as f64 * 0.1, false, k);
            for d in link.deliver_before(k as f64 * 0.1 + 2.0) {
                arrivals[d.content] = Some(d.arrival_s);
            }
        }
        for d in link.deliver_before(f64::INFINITY) {
            arrivals[d.content] = Some(d.arrival_s);
        }
        arrivals
    }

    #[test]
    fn an_ideal_link_delivers_every_message_at_once() {
        let mut link = Link::new(LinkParams::default(), 1, 0);
        link.send(0.3, false, "a");
        assert!(link.deliver_before(0.3).is_empty());
        assert_eq!(link.deliver_before(0.4), [Delivery { content: "a", measured_s: 0.3, arrival_s: 0.3 }]);
        assert!(LinkParams::default().is_ideal() && ChannelParams::default().is_ideal());
    }

    #[test]
    fn a_latency_off_the_step_delivers_between_steps() {
        let mut link = Link::new(LinkParams { latency_s: 0.137, ..Default::default() }, 1, 0);
        link.send(1.0, false, 7);
        assert!(link.deliver_before(1.1).is_empty());
        let d = link.deliver_before(1.2);
        assert_eq!((d[0].content, d[0].measured_s), (7, 1.0));
        assert!((d[0].arrival_s - 1.137).abs() < 1e-12);
    }

    #[test]
    fn jitter_spreads_the_delays_uniformly_and_a_receiver_drops_what_was_overtaken() {
        let params = LinkParams { latency_s: 0.05, jitter_s: 0.3, ..Default::default() };
        let arrivals = run(params, 20_000, 3);
        let delays: Vec<f64> = arrivals.iter().enumerate().filter_map(|(k, a)| a.map(|a| a - k as f64 * 0.1)).collect();
        assert!(delays.iter().all(|&d| (0.05..=0.35).contains(&d)));
        // Delays 3 steps wide: a message is overtaken where a later one arrives first.
        let mut link = Link::new(params, 3, 0);
        let mut delivered = Vec::new();
        for k in 0..20_000 {
            link.send(k as f64 * 0.1, false, k);
            delivered.extend(link.deliver_before(k as f64 * 0.1).into_iter().map(|d| d.content));
        }
        delivered.extend(link.deliver_before(f64::INFINITY).into_iter().map(|d| d.content));
        assert_eq!(link.sent, 20_000);
        assert!(link.overtaken > 0 && link.overtaken + delivered.len() as u64 == 20_000, "{} {}", link.overtaken, delivered.len());
        assert!(delivered.windows(2).all(|w| w[0] < w[1]));
        // The kept ones: uniform on [0.05, 0.35] before the overtaking; the mean of all
        // delays is 0.2 within its standard error (0.3/sqrt(12 n)).
        let mut all = Link::new(params, 3, 0);
        let mut sum = 0.0;
        for k in 0..20_000 {
            all.send(k as f64 * 0.1, false, ());
            sum += all.in_flight.pop().map(|d| d.arrival_s - d.measured_s).unwrap();
        }
        let mean = sum / 20_000.0;
        assert!((mean - 0.2).abs() < 4.0 * 0.3 / (12.0f64 * 20_000.0).sqrt(), "{mean}");
    }

    #[test]
    fn independent_loss_drops_its_share() {
        let lost = run(LinkParams { loss: 0.2, ..Default::default() }, 50_000, 5).iter().filter(|a| a.is_none()).count() as f64 / 50_000.0;
        // Binomial standard error sqrt(0.2 * 0.8 / n) = 0.0018.
        assert!((lost - 0.2).abs() < 0.008, "{lost}");
    }

    #[test]
    fn bursty_loss_has_the_mean_loss_and_burst_length_of_the_markov_chain() {
        // 10 % of messages lost in bursts of 5 messages (0.5 s at 10 Hz) on average.
        let burst = bursts(0.1, 5.0);
        assert!((mean_loss(&burst) - 0.1).abs() < 1e-12);
        let arrivals = run(LinkParams { burst, ..Default::default() }, 200_000, 7);
        let lost = arrivals.iter().filter(|a| a.is_none()).count() as f64 / arrivals.len() as f64;
        let mut bursts = Vec::new();
        let mut length = 0;
        for a in &arrivals {
            match a {
                None => length += 1,
                Some(_) if length > 0 => {
                    bursts.push(length as f64);
                    length = 0;
                }
                Some(_) => {}
            }
        }
        let mean_burst = bursts.iter().sum::<f64>() / bursts.len() as f64;
        assert!((lost - 0.1).abs() < 0.01, "{lost}");
        assert!((mean_burst - 5.0).abs() < 0.25, "{mean_burst}");
        // Independent loss of the same mean has bursts of 1 / (1 - 0.1) = 1.11 messages.
        assert!(mean_burst > 4.0);
    }

    #[test]
    fn an_outage_loses_every_message_and_the_same_seed_gives_the_same_losses() {
        let params = LinkParams { loss: 0.3, jitter_s: 0.2, ..Default::default() };
        let mut link = Link::new(params, 9, 2);
        for k in 0..10 {
            link.send(k as f64, true, k);
        }
        assert!(link.deliver_before(f64::INFINITY).is_empty());
        assert_eq!((link.sent, link.lost), (10, 10));
        assert_eq!(run(params, 1000, 11), run(params, 1000, 11));
        assert_ne!(run(params, 1000, 11), run(params, 1000, 12));
        let channel = ChannelParams { outages: Outages { vehicle: vec![2], start_s: vec![1.0], end_s: vec![3.0] }, ..Default::default() };
        assert!(channel.is_out(2, 1.0) && channel.is_out(2, 2.9) && !channel.is_out(2, 3.0) && !channel.is_out(1, 2.0));
    }

    #[test]
    fn out_of_range_links_and_backward_outages_are_refused_with_their_key() {
        let bad = ChannelParams { command: LinkParams { latency_s: 1.5, ..Default::default() }, ..Default::default() };
        assert_eq!(bad.check().unwrap_err().key, "command.latency_s");
        let bad = ChannelParams { outages: Outages { vehicle: vec![1, 2], start_s: vec![1.0, 4.0], end_s: vec![2.0, 2.0] }, ..Default::default() };
        assert_eq!(bad.check().unwrap_err().key, "outages.end_s[1]");
        let bad = ChannelParams { outages: Outages { vehicle: vec![1, 2], start_s: vec![1.0], end_s: vec![2.0, 3.0] }, ..Default::default() };
        assert_eq!(bad.check().unwrap_err().key, "outages.start_s");
    }
}
