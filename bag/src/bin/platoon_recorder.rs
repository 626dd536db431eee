//! `platoon_recorder`: records topics to a rosbag2-compatible MCAP bag, as
//! `ros2 bag record` does, storing the bytes it receives. Run as
//! `platoon_recorder --ros-args -p output:=bags/run.mcap [-p topics:="[platoon/state]"]`;
//! SIGINT or SIGTERM ends the recording and writes the summary. With `reliability:
//! best_effort` (as `platoon run` starts it) it reads volatile topics best effort, so that
//! it never sets the pace of a run (a recorder killed or stalled cannot hold the writers
//! back), and counts what never arrived; a recording with such gaps ends with an error.

use std::collections::BTreeSet;
use std::time::{Duration, SystemTime};

use futures::StreamExt;
use node_runtime::node::LogLevel;
use node_runtime::peers::Participant;
use node_runtime::qos::PLATOON_TOPICS;
use node_runtime::raw::{self, RawMessage};
use node_runtime::{diagnostics, NodeArgs, RosNode, TopicKind};
use platoon_bag::recorder::{ReadReliability, RecorderParams, SplitWriter};
use platoon_bag::RecordedQos;
use platoon_msgs::{DiagnosticArray, DiagnosticStatus};
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::QosProfile;

/// A recorded topic and its counters.
struct Channel {
    topic: String,
    type_name: String,
    qos: RecordedQos,
    received: u64,
    written: u64,
    /// Messages of participants outside the run, not written.
    refused: u64,
    /// Messages of the run's writers that never arrived (the recorder reads best effort).
    missed: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl Channel {
    fn missed(&self) -> u64 {
        self.missed.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// The QoS a discovered topic is offered with.
fn discovered_qos(t: &rustdds::discovery::TopicBuiltinTopicData) -> QosProfile {
    use rustdds::policy;
    QosProfile {
        reliability: match t.reliability {
            Some(policy::Reliability::Reliable { .. }) => Reliability::Reliable { when_full: WhenFull::DEFAULT },
            _ => Reliability::BestEffort,
        },
        durability: match t.durability {
            Some(policy::Durability::Volatile) | None => Durability::Volatile,
            Some(_) => Durability::TransientLocal,
        },
        history: match t.history {
            Some(policy::History::KeepLast { depth }) => History::KeepLast { depth: depth.max(1) as usize },
            Some(policy::History::KeepAll) => History::KeepAll,
            None => History::KeepLast { depth: 10 },
        },
        ..QosProfile::publisher_default()
    }
}

struct Recorder {
    node: RosNode,
    channels: Vec<Channel>,
    /// A received message by channel index; the publisher's participant where the run
    /// does not include it.
    tx: tokio::sync::mpsc::UnboundedSender<(usize, Result<RawMessage, Participant>)>,
    /// Turns true when the recording ends; each reader task then drains its reader.
    stop: tokio::sync::watch::Receiver<bool>,
    readers: Vec<tokio::task::JoinHandle<()>>,
    bag: SplitWriter,
    /// Why the bag stopped being written; messages are still counted.
    failure: Option<String>,
    reliability: ReadReliability,
}

impl Recorder {
    /// Subscribes to `topic` and forwards what arrives, tagged with the channel index.
    fn subscribe(&mut self, topic: &str, type_name: &str, offered: &QosProfile) -> anyhow::Result<()> {
        if topic == "/clock" && node_runtime::security::enabled() {
            // ros2-client's spinner reads `/clock` in every participant already; under DDS
            // Security a second reader never gets its keys, and the clock's writer then
            // reaches no one (RustDDS 0.15.1, RELIABILITY.md): the bag would lose the
            // clock, and every node its time.
            self.node.log(LogLevel::Info, "not recording /clock under DDS Security: a second /clock reader in one participant would keep the clock from every node (RustDDS 0.15.1); log times are still /clock times under use_sim_time");
            return Ok(());
        }
        let qos = match self.reliability {
            ReadReliability::BestEffort => raw::passive_qos(offered),
            ReadReliability::Offered => raw::observer_qos(offered),
        };
        let reader = self.node.raw_subscription(topic, type_name, &qos)?;
        // Only where this reader gave up the reliability the writer offers: a best-effort
        // writer's losses are its own choice.
        let counts_gaps = matches!((offered.reliability, qos.reliability), (Reliability::Reliable { .. }, Reliability::BestEffort));
        let index = self.channels.len();
        let missed = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        self.channels.push(Channel {
            topic: topic.to_owned(),
            type_name: type_name.to_owned(),
            qos: RecordedQos::of(offered),
            received: 0,
            written: 0,
            refused: 0,
            missed: missed.clone(),
        });
        let tx = self.tx.clone();
        let peers = self.node.peers().clone();
        let (name, logger) = (topic.to_owned(), self.node.logger().to_owned());
        let mut stop = self.stop.clone();
        self.readers.push(tokio::spawn(async move {
            let mut gaps = raw::SequenceGaps::default();
            let mut forward = |sample: rustdds::dds::ReadResult<rustdds::no_key::DeserializedCacheChange<RawMessage>>| match sample {
                Ok(s) => {
                    let writer = Participant::of_guid(s.writer_guid);
                    let sample = match peers.admits(writer) {
                        Some(false) => Err(writer),
                        _ => {
                            let lost = if counts_gaps { gaps.note(s.writer_guid, s.sequence_number.into()) } else { 0 };
                            if lost > 0 && missed.fetch_add(lost, std::sync::atomic::Ordering::Relaxed) == 0 {
                                let text =
                                    format!("{name}: {lost} messages of a writer never arrived (best effort, so that the recorder never holds the run back)");
                                node_runtime::log::console(LogLevel::Warn, &logger, &text);
                            }
                            Ok(rustdds::no_key::DeserializedCacheChange::into_value(s))
                        }
                    };
                    tx.send((index, sample)).is_ok()
                }
                Err(e) => {
                    node_runtime::log::console(LogLevel::Warn, &logger, &format!("{name}: receive error: {e}"));
                    true
                }
            };
            let mut stream = std::pin::pin!(reader.as_async_stream());
            loop {
                tokio::select! {
                    Some(sample) = stream.next() => if !forward(sample) { return },
                    _ = stop.changed() => break,
                }
            }
            // At the end, what DDS has already received and acknowledged is still taken:
            // a reliable writer counts it as delivered.
            // An error ends the drain: it could repeat for ever.
            while let Ok(Some(sample)) = reader.try_take_one() {
                if !forward(Ok(sample)) {
                    return;
                }
            }
        }));
        self.node.log(LogLevel::Debug, &format!("recording {topic} ({type_name})"));
        Ok(())
    }

    fn fail(&mut self, e: impl std::fmt::Display) {
        self.node.log(LogLevel::Error, &format!("recording stopped: {e}; messages are still counted"));
        self.failure = Some(e.to_string());
    }

    /// Writes one received message: logged at the node's clock (`/clock` under
    /// `use_sim_time`, as `ros2 bag record --use-sim-time`), published at its header stamp
    /// (or the log time for a message without one). A message of a participant outside the
    /// run is counted, not written.
    /// Records one message; true when it is the first of its topic.
    fn write(&mut self, index: usize, msg: Result<RawMessage, Participant>) -> bool {
        let c = &mut self.channels[index];
        let msg = match msg {
            Ok(msg) => msg,
            Err(writer) => {
                c.refused += 1;
                if c.refused == 1 {
                    let text = format!("{}: not recording the messages of participant {writer}, which is not part of this run", c.topic);
                    self.node.log(LogLevel::Warn, &text);
                }
                return false;
            }
        };
        c.received += 1;
        let first = c.received == 1;
        if self.failure.is_some() {
            return first;
        }
        let received = self.node.now().to_nanos().max(0) as u64;
        let stamp = platoon_bag::stamp_ns(&c.type_name, &msg.0).unwrap_or(received);
        match self.bag.write_raw(&c.topic, &c.type_name, c.qos, &msg.0, received, stamp) {
            Ok(()) => c.written += 1,
            Err(e) => self.fail(e),
        }
        first
    }

    fn flush(&mut self) {
        if self.failure.is_none() {
            if let Err(e) = self.bag.flush() {
                self.fail(e);
            }
        }
    }

    /// Messages of the run's writers that never arrived, on every topic.
    fn missed(&self) -> u64 {
        self.channels.iter().map(Channel::missed).sum()
    }

    fn status(&self) -> DiagnosticArray {
        let received: u64 = self.channels.iter().map(|c| c.received).sum();
        let written: u64 = self.channels.iter().map(|c| c.written).sum();
        let refused: u64 = self.channels.iter().map(|c| c.refused).sum();
        let missed = self.missed();
        let mut values =
            vec![("received", received.to_string()), ("written", written.to_string()), ("refused", refused.to_string()), ("missed", missed.to_string())];
        values.extend(self.channels.iter().map(|c| (c.topic.as_str(), format!("{} of {} written, {} missed", c.written, c.received, c.missed()))));
        let (level, message) = match &self.failure {
            None if missed > 0 => {
                (DiagnosticStatus::LEVEL_WARN, format!("{written} of {received} messages written to {}; {missed} never arrived", self.bag.path().display()))
            }
            None => (DiagnosticStatus::LEVEL_OK, format!("{written} of {received} messages written to {}", self.bag.path().display())),
            Some(e) => (DiagnosticStatus::LEVEL_ERROR, format!("recording failed, {written} of {received} messages written: {e}")),
        };
        diagnostics::status(&self.node.args.fully_qualified_name(), self.node.now(), level, message, &values)
    }
}

/// What `--help` says the node does.
const ABOUT: &str = "records the platoon's topics (and every other discovered topic of a known type) to a\nrosbag2-compatible MCAP bag until SIGINT or SIGTERM; reports counts on /diagnostics.";

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().collect();
    let (args, set, params) = NodeArgs::load::<RecorderParams>("platoon_recorder", ABOUT, &argv)?;
    params.validate().map_err(|e| set.blame(Some(&e.key), &e))?;
    let selection = params.selection(|t| args.resolve_topic(t)).map_err(|e| set.blame(Some(&e.key), &e))?;
    // The file first: a bag that cannot be written stops the recorder before it subscribes.
    let (path, bag) = params.create_output(SystemTime::now())?;
    let mut node = RosNode::start(args, set, &params)?;
    let diag = node.publisher::<DiagnosticArray>("/diagnostics", TopicKind::Diagnostics)?;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    let (stop_tx, stop) = tokio::sync::watch::channel(false);
    let mut rec = Recorder { node, channels: Vec::new(), tx, stop, readers: Vec::new(), bag, failure: None, reliability: params.reliability };
    rec.node.log(LogLevel::Info, &format!("recording to {}", path.display()));

    // The pipeline's own topics at once, the state last: a simulator that waits for its
    // state subscribers then finds this recorder's other subscriptions in place.
    for (name, type_name, kind) in PLATOON_TOPICS.iter().rev() {
        let topic = rec.node.args.resolve_topic(name);
        if selection.matches(&topic) {
            rec.subscribe(&topic, type_name, &kind.qos())?;
        }
    }
    let mut known: BTreeSet<String> = PLATOON_TOPICS.iter().map(|(name, _, _)| rec.node.args.resolve_topic(name)).filter(|t| selection.matches(t)).collect();

    let mut discovery = tokio::time::interval(Duration::from_secs_f64(params.discovery_period_s));
    let mut flush = tokio::time::interval(Duration::from_secs_f64(params.flush_period_s));
    let mut report = tokio::time::interval(Duration::from_secs_f64(params.diagnostics_period_s));
    let mut stop = node_runtime::stop::StopSignals::new()?;
    let mut announced = false;
    let mut dds_lost = None;
    loop {
        tokio::select! {
            // The first message of a topic reported at once: the launcher holds the plant's
            // first step until the recorder has that step's messages.
            Some((index, msg)) = rx.recv() => if rec.write(index, msg) { diag.async_publish(rec.status()).await.ok(); },
            _ = discovery.tick() => {
                // The first report as soon as someone listens (a launcher waits for it),
                // not a whole diagnostics period later.
                if !announced && diag.get_subscription_count(&rec.node.node) > 0 {
                    diag.async_publish(rec.status()).await.ok();
                    announced = true;
                }
                for d in rec.node.context.discovered_topics_raw() {
                    let (Some(topic), Some(type_name)) = (raw::ros_topic_name(d.topic_name()), raw::ros_type_name(d.type_name())) else { continue };
                    if !selection.matches(&topic) || !known.insert(topic.clone()) {
                        continue;
                    }
                    if platoon_msgs::definition_of(&type_name).is_some() {
                        rec.subscribe(&topic, &type_name, &discovered_qos(&d.topic_data))?;
                    } else {
                        rec.node.log(LogLevel::Warn, &format!("not recording {topic}: no message definition of {type_name} is known"));
                    }
                }
            }
            _ = flush.tick() => rec.flush(),
            _ = report.tick() => { diag.async_publish(rec.status()).await.ok(); }
            _ = stop.recv() => break,
            e = rec.node.dds_lost() => {
                dds_lost = Some(e);
                break;
            }
        }
    }
    stop_tx.send_replace(true);
    for task in std::mem::take(&mut rec.readers) {
        task.await.ok();
    }
    while let Ok((index, msg)) = rx.try_recv() {
        rec.write(index, msg);
    }
    diag.async_publish(rec.status()).await.ok();
    for c in &rec.channels {
        rec.node.log(LogLevel::Debug, &format!("{}: {} of {} messages written", c.topic, c.written, c.received));
    }
    let (written, received) = rec.channels.iter().fold((0, 0), |(w, r), c| (w + c.written, r + c.received));
    let topics = rec.channels.iter().filter(|c| c.received > 0).count();
    let missed = rec.missed();
    let Recorder { node, bag, failure, .. } = rec;
    let finished = match failure {
        None => bag.finish().map_err(|e| e.to_string()),
        Some(e) => Err(e),
    };
    // A bag that lacks messages the run's writers sent is complete as a file, not as a record.
    let finished = finished.and_then(|files| {
        if missed > 0 {
            Err(format!(
                "{missed} messages of the run's writers never arrived (written: {})",
                files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ")
            ))
        } else {
            Ok(files)
        }
    });
    match finished {
        Ok(files) => {
            let files: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
            node.log(LogLevel::Info, &format!("wrote {}: {written} of {received} messages on {topics} topics", files.join(", ")));
            // What came before is in the bag; what came after was not received.
            dds_lost.map_or(Ok(()), Err)
        }
        Err(e) => anyhow::bail!("the recording to {} is incomplete: {e}", path.display()),
    }
}
