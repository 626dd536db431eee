//! `platoon bag play`: republishes a bag's messages, byte for byte, on their topics with the
//! QoS stored in the bag, like `ros2 bag play`.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{bail, Context as _};
use node_runtime::raw::{RawMessage, RawWriter};
use node_runtime::{NodeArgs, ParamSet, RosNode, TopicKind};
use platoon_bag::{Bag, RecordedQos};
use platoon_msgs::{Clock, Time};
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::QosProfile;

/// How a bag is played.
#[derive(Debug, Clone)]
pub struct PlayOptions {
    /// Speed factor of the recorded timing; 0 publishes as fast as the subscribers
    /// acknowledge (reliable topics wait for every matched subscriber) [-].
    pub rate: f64,
    /// Publish `/clock` with each message's log time before it, for nodes under
    /// `use_sim_time`; the bag's own `/clock` is then left out.
    pub clock: bool,
    /// Only these topics (as recorded); empty plays all.
    pub topics: Vec<String>,
    /// `from:=to` topic renames.
    pub remaps: Vec<(String, String)>,
    /// Leave out the topics (as recorded) this regular expression matches.
    pub exclude: Option<regex::Regex>,
    /// Play again from the start until interrupted.
    pub repeat: bool,
    /// Which subscribers to wait for before the first message.
    pub wait: SubscriberWait,
    /// Start this far into the bag, from its first message [s].
    pub start_offset_s: f64,
    /// Sleep this long before playing [s].
    pub delay_s: f64,
    /// Wait for a line (Enter) on standard input before playing.
    pub start_paused: bool,
    /// Play only this much of the bag from the start offset [s]; `None`: to its end.
    pub playback_duration_s: Option<f64>,
}

/// The subscribers a player waits for before its first message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SubscriberWait {
    /// Those already running when playing starts: every reader discovered within
    /// [`DISCOVERY`] is matched before the first message, so that a recorder started just
    /// before misses nothing.
    Present,
    /// None: start at once.
    Nobody,
    /// The present ones, and on every topic at least one, for up to this long [s].
    OnEveryTopic { timeout_s: f64 },
}

/// What a play did, per topic (after remapping), summed over loops.
#[derive(Debug, Clone, Default)]
pub struct PlayCounts {
    pub published: BTreeMap<String, u64>,
    /// Messages not sent because a reliable subscriber had not acknowledged the earlier
    /// ones (its send window was full, e.g. the subscriber died).
    pub dropped: BTreeMap<String, u64>,
}

fn qos_of(q: &RecordedQos) -> QosProfile {
    QosProfile {
        // A full send window means a subscriber that does not acknowledge; waiting would
        // stall playback (RustDDS's async write waits without bound), so the message is
        // dropped and counted.
        reliability: if q.reliable { Reliability::Reliable { when_full: WhenFull::Fail } } else { Reliability::BestEffort },
        durability: if q.transient_local { Durability::TransientLocal } else { Durability::Volatile },
        // A late joiner of a transient-local topic gets what the recording's writer kept;
        // a volatile topic gets a deep history so that no sample is replaced before it is
        // sent, when messages recorded apart are played back to back.
        history: History::KeepLast { depth: if q.transient_local { q.depth.max(1) } else { q.depth.max(PLAY_DEPTH) } },
        ..QosProfile::publisher_default()
    }
}

/// History depth of the writers of volatile topics [messages].
const PLAY_DEPTH: usize = 1000;
/// How long the writers stay after the last acknowledgement. A RustDDS reader hides the
/// samples it has acknowledged but not yet handed to its application once their writer
/// leaves, so a busy subscriber needs the writer to stay until it has taken them.
const LINGER: Duration = Duration::from_secs(1);
/// The longest wait for acknowledgements of one message when playing at rate 0.
const ACK_TIMEOUT: Duration = Duration::from_secs(10);
/// The longest wait for the last messages to be acknowledged at the end.
const TAIL_TIMEOUT: Duration = Duration::from_secs(2);
/// Readers already running are discovered within this (about 200 ms here), as the
/// launcher's listening window assumes too.
pub const DISCOVERY: Duration = Duration::from_secs(1);
/// The longest wait, after [`DISCOVERY`], for the writers to match the readers discovered.
const MATCH_TIMEOUT: Duration = Duration::from_secs(3);
/// The longest --delay and --start-offset taken [s] (a day).
const MAX_WAIT_S: f64 = 86_400.0;

/// The slowest and fastest playback factors: slower, a second of the bag would outlast any
/// timer (a Duration overflows); faster, any rate is as fast as acknowledged.
const MIN_RATE: f64 = 1e-6;
const MAX_RATE: f64 = 1e6;

/// Every message of the types this project defines decodes as its type: a player does not
/// send bytes that its subscribers would refuse.
fn check_decodable(bag: &Bag) -> anyhow::Result<()> {
    use platoon_msgs::{LearnerStatus, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection, RosMessage};
    for c in &bag.channels {
        let t = c.type_name.as_str();
        if t == PlatoonState::TYPE_NAME {
            bag.decode::<PlatoonState>(&c.topic)?;
        } else if t == PlatoonReference::TYPE_NAME {
            bag.decode::<PlatoonReference>(&c.topic)?;
        } else if t == PlatoonCommand::TYPE_NAME {
            bag.decode::<PlatoonCommand>(&c.topic)?;
        } else if t == ResidualCorrection::TYPE_NAME {
            bag.decode::<ResidualCorrection>(&c.topic)?;
        } else if t == LearnerStatus::TYPE_NAME {
            bag.decode::<LearnerStatus>(&c.topic)?;
        }
    }
    Ok(())
}

/// Readers matched per writer, from the writers' publication-matched events (RustDDS has
/// no query of them).
struct Matched(Vec<i32>);

impl Matched {
    /// Takes in the events since the last call; whether every writer has matched each
    /// reader of its topic that discovery has found (and at least one where `one_each`).
    fn all(&mut self, node: &RosNode, writers: &[Option<(String, RawWriter, bool)>], one_each: bool) -> bool {
        use rustdds::StatusEvented as _;
        let mut all = true;
        for ((name, w, _), count) in writers.iter().flatten().zip(self.0.iter_mut()) {
            while let Some(status) = w.try_recv_status() {
                if let rustdds::dds::statusevents::DataWriterStatus::PublicationMatched { current, .. } = status {
                    *count = current.count();
                }
            }
            let discovered = node.node.subscription_count(name) as i32;
            all &= *count >= discovered && (!one_each || *count > 0);
        }
        all
    }
}

/// Waits for the subscribers `wait` names.
async fn wait_for_subscribers(node: &RosNode, writers: &[Option<(String, RawWriter, bool)>], wait: SubscriberWait) {
    if wait == SubscriberWait::Nobody {
        return;
    }
    let mut matched = Matched(vec![0; writers.iter().flatten().count()]);
    tokio::time::sleep(DISCOVERY).await;
    let deadline = tokio::time::Instant::now() + MATCH_TIMEOUT;
    while !matched.all(node, writers, false) && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    if let SubscriberWait::OnEveryTopic { timeout_s } = wait {
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(timeout_s);
        while !matched.all(node, writers, true) && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

/// Plays `bag` until its end, or its part the options give (or forever with `repeat`;
/// Ctrl-C stops).
pub async fn play(bag: &Bag, opts: &PlayOptions) -> anyhow::Result<PlayCounts> {
    if !(opts.rate == 0.0 || (MIN_RATE..=MAX_RATE).contains(&opts.rate)) {
        bail!("--rate {:e}: must be 0 (as fast as acknowledged) or a factor in [{MIN_RATE:e}, {MAX_RATE:e}]", opts.rate);
    }
    for (name, value) in [("--start-offset", opts.start_offset_s), ("--delay", opts.delay_s)] {
        if !(0.0..=MAX_WAIT_S).contains(&value) {
            bail!("{name} {value}: must be in [0, {MAX_WAIT_S}] s");
        }
    }
    if let Some(d) = opts.playback_duration_s.filter(|d| !(*d > 0.0 && *d <= MAX_WAIT_S)) {
        bail!("--playback-duration {d}: must be in (0, {MAX_WAIT_S}] s");
    }
    if let SubscriberWait::OnEveryTopic { timeout_s } = opts.wait {
        if !(timeout_s > 0.0 && timeout_s <= MAX_WAIT_S) {
            bail!("--wait-for-subscribers {timeout_s}: must be 0 (no wait) or in (0, {MAX_WAIT_S}] s");
        }
    }
    check_decodable(bag)?;
    for t in &opts.topics {
        if bag.channel_of(t).is_none() {
            let have: Vec<&str> = bag.channels.iter().map(|c| c.topic.as_str()).collect();
            bail!("--topics: {t} is not in {} (it has {})", bag.path.display(), have.join(", "));
        }
    }
    let argv: Vec<String> = ["platoon", "--ros-args", "-r", "__node:=platoon_player"].map(String::from).into();
    let mut node = RosNode::start(NodeArgs::parse("platoon_player", &argv)?, ParamSet::default(), &())?;
    let renamed = |topic: &str| opts.remaps.iter().find(|(from, _)| from == topic).map_or_else(|| topic.to_owned(), |(_, to)| to.clone());
    let played = |topic: &str| {
        (opts.topics.is_empty() || opts.topics.iter().any(|t| t == topic))
            && !(opts.clock && topic == "/clock")
            && !opts.exclude.as_ref().is_some_and(|r| r.is_match(topic))
    };
    // One writer per channel (topic, writer, whether to wait for acknowledgements); `None`
    // for a channel left out.
    let mut writers: Vec<Option<(String, RawWriter, bool)>> = Vec::new();
    for c in &bag.channels {
        if !played(&c.topic) {
            writers.push(None);
            continue;
        }
        let name = renamed(&c.topic);
        let w = node.raw_publisher(&name, &c.type_name, &qos_of(&c.qos)).with_context(|| format!("topic {} of the bag", c.topic))?;
        writers.push(Some((name, w, c.qos.reliable)));
    }
    let clock = if opts.clock { Some(node.publisher::<Clock>("/clock", TopicKind::Clock)?) } else { None };
    wait_for_subscribers(&node, &writers, opts.wait).await;
    if opts.start_paused {
        eprintln!("paused: press Enter to play");
        let mut line = String::new();
        tokio::task::spawn_blocking(move || std::io::stdin().read_line(&mut line)).await??;
    }
    tokio::time::sleep(Duration::from_secs_f64(opts.delay_s)).await;
    let mut counts = PlayCounts::default();
    let Some(bag_start_ns) = bag.messages.iter().map(|m| m.log_time_ns).min() else { return Ok(counts) };
    // The part played: from the start offset, for the playback duration.
    let first_ns = bag_start_ns.saturating_add((opts.start_offset_s * 1e9) as u64);
    let last_ns = opts.playback_duration_s.map_or(u64::MAX, |d| first_ns.saturating_add((d * 1e9) as u64));
    let part: Vec<&platoon_bag::BagMessage> = bag.messages.iter().filter(|m| (first_ns..=last_ns).contains(&m.log_time_ns)).collect();
    let bar = indicatif::ProgressBar::new(part.len() as u64)
        .with_style(indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} messages, {elapsed} elapsed").expect("a valid template"));
    loop {
        bar.reset();
        let start = tokio::time::Instant::now();
        let mut last_clock = None;
        for m in part.iter().copied() {
            bar.inc(1);
            let Some((name, writer, acknowledged)) = &mut writers[m.channel] else { continue };
            if opts.rate > 0.0 {
                let offset = Duration::from_nanos(m.log_time_ns.saturating_sub(first_ns)).div_f64(opts.rate);
                tokio::time::sleep_until(start + offset).await;
            } else {
                // Nothing else awaits at rate 0: let Ctrl-C through.
                tokio::task::yield_now().await;
            }
            if let Some(c) = clock.as_ref().filter(|_| last_clock != Some(m.log_time_ns)) {
                c.async_publish(Clock { clock: Time::from_nanos(m.log_time_ns as i64) }).await.map_err(|e| anyhow::anyhow!("/clock: {e}"))?;
                last_clock = Some(m.log_time_ns);
            }
            match writer.write(RawMessage(m.data.clone()), None) {
                Ok(()) => *counts.published.entry(name.clone()).or_default() += 1,
                Err(rustdds::dds::WriteError::WouldBlock { .. }) => {
                    let dropped = counts.dropped.entry(name.clone()).or_default();
                    if *dropped == 0 {
                        bar.suspend(|| eprintln!("warning: {name}: a subscriber does not acknowledge; messages it has no room for are dropped and counted"));
                    }
                    *dropped += 1;
                }
                Err(e) => bail!("{name}: {e}"),
            }
            if opts.rate == 0.0 && *acknowledged {
                let all = tokio::task::block_in_place(|| writer.wait_for_acknowledgments(ACK_TIMEOUT)).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
                if !all {
                    bar.suspend(|| {
                        eprintln!("warning: {name}: a subscriber stopped acknowledging for {} s; publishing on without waiting", ACK_TIMEOUT.as_secs())
                    });
                    *acknowledged = false;
                }
            }
        }
        if !opts.repeat {
            break;
        }
    }
    bar.finish_and_clear();
    // Let reliable writers deliver the tail before the participant goes, within one bound
    // for all of them (a subscriber that died never acknowledges).
    let deadline = std::time::Instant::now() + TAIL_TIMEOUT;
    for (name, w, acknowledged) in writers.iter().flatten() {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if *acknowledged && !left.is_zero() {
            tokio::task::block_in_place(|| w.wait_for_acknowledgments(left)).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        }
    }
    if writers.iter().flatten().any(|(_, _, acknowledged)| *acknowledged) {
        tokio::time::sleep(LINGER).await;
    }
    Ok(counts)
}
