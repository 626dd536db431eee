//! Running the nodes as separate processes in one DDS domain, as `ros2 launch` would, and
//! observing the run from a node of the launcher's own.

use std::path::PathBuf;
use std::process::Stdio;
use std::time::Duration;

use anyhow::{bail, Context as _};
use futures::StreamExt;
use node_runtime::{NodeArgs, ParamSet, RosNode, TopicKind};
use platoon_msgs::{PlatoonCommand, PlatoonState};
use tokio::process::{Child, Command};

use crate::config::{RunConfig, MPC_NODE, SIM_NODE};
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

/// Runs the configured scenario over DDS in lockstep and returns what the launcher saw.
pub async fn run_dds(config: &RunConfig, steps: u64) -> anyhow::Result<RunRecord> {
    let argv = vec!["platoon".to_owned(), "--ros-args".to_owned(), "-r".to_owned(), "__node:=platoon_launcher".to_owned()];
    let mut node = RosNode::start(NodeArgs::parse("platoon_launcher", &argv)?, ParamSet::default(), &())?;
    let states = node.subscription::<PlatoonState>("platoon/state", TopicKind::Data)?;
    let commands = node.subscription::<PlatoonCommand>("platoon/physics_command", TopicKind::Data)?;

    let mut mpc = spawn(MPC_NODE, config.node_args(MPC_NODE))?;
    let mut sim_config = config.clone();
    // The sim starts once the MPC and this launcher subscribe to the state.
    sim_config.set(SIM_NODE, "timing.wait_for_subscribers", "2");
    let mut sim = spawn(SIM_NODE, sim_config.node_args(SIM_NODE))?;

    let mut record = RunRecord::default();
    let mut state_stream = std::pin::pin!(states.async_stream());
    let mut command_stream = std::pin::pin!(commands.async_stream());
    let mut solutions = Vec::new();
    let status = loop {
        tokio::select! {
            Some(Ok((s, _))) = state_stream.next() => record.states.push(s),
            Some(Ok((c, _))) = command_stream.next() => solutions.push(c),
            status = sim.wait() => break status?,
            status = mpc.wait() => bail!("{MPC_NODE} exited during the run ({})", status?),
        }
    };
    // Messages still in flight when the simulator exited.
    let drain = tokio::time::sleep(Duration::from_millis(300));
    tokio::pin!(drain);
    loop {
        tokio::select! {
            Some(Ok((s, _))) = state_stream.next() => record.states.push(s),
            Some(Ok((c, _))) = command_stream.next() => solutions.push(c),
            _ = &mut drain => break,
        }
    }
    mpc.start_kill().ok();
    mpc.wait().await.ok();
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
    Ok(record)
}
