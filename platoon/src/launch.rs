//! Running the nodes as separate processes in one DDS domain, as `ros2 launch` would, and
//! observing the run from a node of the launcher's own.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use anyhow::{bail, Context as _};
use futures::StreamExt;
use ros2_client::Log;
use node_runtime::{NodeArgs, ParamSet, RosNode, TopicKind};
use platoon_bag::{BagWriter, RecordedQos};
use platoon_msgs::{Clock, DiagnosticArray, DiagnosticStatus, LearnerStatus, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection, RosMessage, Time};
use tokio::process::{Child, Command};

use crate::config::{RunConfig, LEARNER_NODE, MPC_NODE, SIM_NODE};
use crate::pipeline::RunRecord;

/// Where the node binaries are: next to this executable (cargo puts them together).
fn node_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot locate the platoon executable")?;
    let path = exe.parent().context("executable has no folder")?.join(name);
    if !path.exists() {
        bail!("node binary {} not found; build the workspace first (cargo build --release)", path.display());
    }
    Ok(path)
}

fn spawn(name: &str, args: Vec<String>) -> anyhow::Result<Child> {
    Command::new(node_binary(name)?)
        .args(args)
        .stdin(Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .with_context(|| format!("cannot start {name}"))
}

/// What the launcher saw besides the run record.
#[derive(Debug, Clone, Default)]
pub struct Observations {
    /// The simulator's last `/diagnostics` status (its counters).
    pub sim_status: Option<DiagnosticStatus>,
    /// `/clock` messages received [ns of sim time], in arrival order.
    pub clock_ns: Vec<i64>,
    /// `/rosout` records of the nodes: stamp [ns], logger name, message.
    pub rosout: Vec<(i64, String, String)>,
    /// Messages written per topic, when recording.
    pub recorded: Option<std::collections::BTreeMap<String, u64>>,
}

/// Chunk size of recordings [bytes]: a recorder killed mid-run loses at most this much.
const RECORD_CHUNK_BYTES: u64 = 256 * 1024;

/// The bag of a run, if one is recorded; a write error stops the recording (reported
/// once), not the run.
struct Recorder {
    bag: Option<BagWriter>,
    error: Option<String>,
}

impl Recorder {
    fn write<M: RosMessage>(&mut self, topic: &str, kind: TopicKind, msg: &M, stamp: &Time) {
        let Some(bag) = self.bag.as_mut() else { return };
        let qos = kind.qos();
        let recorded = RecordedQos {
            reliable: matches!(qos.reliability, ros2_client::qos::Reliability::Reliable { .. }),
            transient_local: matches!(qos.durability, ros2_client::qos::Durability::TransientLocal),
            depth: match qos.history {
                ros2_client::qos::History::KeepLast { depth } => depth,
                ros2_client::qos::History::KeepAll => 0,
            },
        };
        let t = stamp.to_nanos().max(0) as u64;
        if let Err(e) = bag.write(topic, recorded, msg, t, t) {
            eprintln!("recording stopped: {e}");
            self.error = Some(e.to_string());
            self.bag = None;
        }
    }

    /// Counts per topic when recording.
    fn finish(self) -> anyhow::Result<Option<std::collections::BTreeMap<String, u64>>> {
        match (self.bag, self.error) {
            (Some(bag), _) => Ok(Some(bag.finish()?)),
            (None, Some(e)) => bail!("the recording failed: {e}"),
            (None, None) => Ok(None),
        }
    }
}

/// Runs the configured scenario over DDS and returns what the launcher saw. All nodes,
/// the launcher's own included, run in `namespace`.
/// With `with_learner` (PERL or NN), `residual_learner_node` runs too and the simulator
/// applies its residual.
/// With `record`, every message the launcher receives (states, references, commands,
/// residuals, learner status, `/clock`, `/diagnostics`) is written to that MCAP bag.
pub async fn run_dds(config: &RunConfig, steps: u64, namespace: &str, with_learner: bool, record: Option<&Path>) -> anyhow::Result<(RunRecord, Observations)> {
    let mut bag = Recorder { bag: record.map(|path| BagWriter::create(path, RECORD_CHUNK_BYTES)).transpose()?, error: None };
    let ns_remap = format!("__ns:={namespace}");
    let argv: Vec<String> = ["platoon", "--ros-args", "-r", "__node:=platoon_launcher", "-r", &ns_remap].map(String::from).into();
    let mut node = RosNode::start(NodeArgs::parse("platoon_launcher", &argv)?, ParamSet::default(), &())?;
    let states = node.subscription::<PlatoonState>("platoon/state", TopicKind::Data)?;
    let references = node.subscription::<PlatoonReference>("platoon/reference", TopicKind::Data)?;
    let topic = |name: &str| node.args.resolve_topic(name);
    let names = [topic("platoon/state"), topic("platoon/reference"), topic("platoon/physics_command"), topic("platoon/residual"), topic("platoon/learner_status")];
    let commands = node.subscription::<PlatoonCommand>("platoon/physics_command", TopicKind::Data)?;
    let diagnostics = node.subscription::<DiagnosticArray>("/diagnostics", TopicKind::Diagnostics)?;
    let clock = node.subscription::<Clock>("/clock", TopicKind::Clock)?;
    let residuals = node.subscription::<ResidualCorrection>("platoon/residual", TopicKind::Data)?;
    let statuses = node.subscription::<LearnerStatus>("platoon/learner_status", TopicKind::Latched)?;
    let rosout = node.node.create_subscription::<Log>(&node.context.get_rosout_topic(), None)?;

    let node_args = |name: &str, cfg: &RunConfig| {
        let mut args = cfg.node_args(name);
        args.extend(["-r".to_owned(), ns_remap.clone()]);
        args
    };
    let mut mpc = spawn(MPC_NODE, node_args(MPC_NODE, config))?;
    let mut learner = if with_learner { Some(spawn(LEARNER_NODE, node_args(LEARNER_NODE, config))?) } else { None };
    let mut sim_config = config.clone();
    // The sim starts once the controllers and this launcher subscribe to the state.
    sim_config.set(SIM_NODE, "timing.wait_for_subscribers", if with_learner { "3" } else { "2" });
    if with_learner {
        sim_config.set(SIM_NODE, "residual.enabled", "true");
    }
    let mut sim = spawn(SIM_NODE, node_args(SIM_NODE, &sim_config))?;
    let sim_name = format!("{}/{SIM_NODE}", namespace.trim_end_matches('/'));

    let mut record = RunRecord::default();
    let mut seen = Observations::default();
    let mut state_stream = std::pin::pin!(states.async_stream());
    let mut command_stream = std::pin::pin!(commands.async_stream());
    let mut diag_stream = std::pin::pin!(diagnostics.async_stream());
    let mut clock_stream = std::pin::pin!(clock.async_stream());
    let mut rosout_stream = std::pin::pin!(rosout.async_stream());
    let mut residual_stream = std::pin::pin!(residuals.async_stream());
    let mut reference_stream = std::pin::pin!(references.async_stream());
    let mut status_stream = std::pin::pin!(statuses.async_stream());
    let mut residual_msgs = Vec::new();
    let mut solutions = Vec::new();
    let mut sim_exit = None;
    // Until the simulator exits, then a short drain of messages still in flight.
    let drain = tokio::time::sleep(Duration::from_secs(3600));
    tokio::pin!(drain);
    loop {
        tokio::select! {
            Some(Ok((s, _))) = state_stream.next() => {
                bag.write(&names[0], TopicKind::Data, &s, &s.header.stamp);
                record.states.push(s);
            }
            Some(Ok((r, _))) = reference_stream.next() => {
                bag.write(&names[1], TopicKind::Data, &r, &r.header.stamp);
            }
            Some(Ok((c, _))) = command_stream.next() => {
                bag.write(&names[2], TopicKind::Data, &c, &c.header.stamp);
                solutions.push(c);
            }
            Some(Ok((d, _))) = diag_stream.next() => {
                bag.write("/diagnostics", TopicKind::Diagnostics, &d, &d.header.stamp);
                if let Some(s) = d.status.into_iter().find(|s| s.name == sim_name) {
                    seen.sim_status = Some(s);
                }
            }
            Some(Ok((c, _))) = clock_stream.next() => {
                bag.write("/clock", TopicKind::Clock, &c, &c.clock);
                seen.clock_ns.push(c.clock.to_nanos());
            }
            Some(Ok((l, _))) = rosout_stream.next() => seen.rosout.push((l.stamp.to_nanos(), l.name, l.msg)),
            Some(Ok((r, _))) = residual_stream.next() => {
                bag.write(&names[3], TopicKind::Data, &r, &r.header.stamp);
                residual_msgs.push(r);
            }
            Some(Ok((st, _))) = status_stream.next() => {
                bag.write(&names[4], TopicKind::Latched, &st, &st.header.stamp);
                record.retrains.push(st);
            }
            status = sim.wait(), if sim_exit.is_none() => {
                sim_exit = Some(status?);
                drain.as_mut().reset(tokio::time::Instant::now() + Duration::from_millis(300));
            }
            status = mpc.wait() => bail!("{MPC_NODE} exited during the run ({})", status?),
            Some(status) = async { match learner.as_mut() { Some(l) => Some(l.wait().await), None => std::future::pending().await } } => {
                bail!("{LEARNER_NODE} exited during the run ({})", status?)
            }
            _ = &mut drain => break,
        }
    }
    let status = sim_exit.expect("drain starts at the simulator's exit");
    seen.recorded = bag.finish()?;
    for child in std::iter::once(&mut mpc).chain(learner.as_mut()) {
        child.start_kill().ok();
        child.wait().await.ok();
    }
    if !status.success() {
        bail!("{SIM_NODE} failed ({status})");
    }
    record.states.sort_by_key(|s| s.step);
    record.states.dedup_by_key(|s| s.step);
    if record.states.len() as u64 != steps {
        bail!("the launcher saw {} of {steps} states", record.states.len());
    }
    solutions.sort_by_key(|c| c.step);
    solutions.dedup_by_key(|c| c.step);
    record.solutions = solutions.iter().map(platoon_mpc_node::MpcSolution::from_msg).collect();
    residual_msgs.sort_by_key(|r| r.step);
    residual_msgs.dedup_by_key(|r| r.step);
    record.residuals = residual_msgs.into_iter().map(|r| r.residual_mps).collect();
    Ok((record, seen))
}
