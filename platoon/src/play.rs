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
    /// Play again from the start until interrupted.
    pub repeat: bool,
    /// Wait up to this long for every topic to have a subscriber before the first
    /// message [s]; 0 starts at once, as `ros2 bag play` does.
    pub wait_for_subscribers_s: f64,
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

/// Plays `bag` until its end (or forever with `repeat`; Ctrl-C stops).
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

pub async fn play(bag: &Bag, opts: &PlayOptions) -> anyhow::Result<PlayCounts> {
    if !(opts.rate == 0.0 || (MIN_RATE..=MAX_RATE).contains(&opts.rate)) {
        bail!("--rate {:e}: must be 0 (as fast as acknowledged) or a factor in [{MIN_RATE:e}, {MAX_RATE:e}]", opts.rate);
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
    let played = |topic: &str| (opts.topics.is_empty() || opts.topics.iter().any(|t| t == topic)) && !(opts.clock && topic == "/clock");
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
    if opts.wait_for_subscribers_s > 0.0 {
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(opts.wait_for_subscribers_s);
        while writers.iter().flatten().any(|(name, _, _)| node.node.subscription_count(name) == 0) && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    let mut counts = PlayCounts::default();
    let Some(first_ns) = bag.messages.iter().map(|m| m.log_time_ns).min() else { return Ok(counts) };
    let bar = indicatif::ProgressBar::new(bag.messages.len() as u64)
        .with_style(indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} messages, {elapsed} elapsed").expect("a valid template"));
    loop {
        bar.reset();
        let start = tokio::time::Instant::now();
        let mut last_clock = None;
        for m in &bag.messages {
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
