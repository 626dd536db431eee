//! `sim_node`: publishes `/clock`, the platoon state and reference, applies the speed
//! commands it receives. Run as `sim_node --ros-args --params-file FILE -p key:=value`.

use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use node_runtime::node::{LogLevel, RUNTIME_KEYS};
use node_runtime::{diagnostics, NodeArgs, RosNode, TopicKind};
use platoon_msgs::{Clock, DiagnosticArray, DiagnosticStatus, PlatoonCommand, PlatoonReference, PlatoonState};
use ros2_client::{Publisher, Subscription};
use sim_node::config::TimingMode;
use sim_node::scenario::GapWarning;
use sim_node::{SimCore, SimNodeParams};

struct Io {
    clock: Publisher<Clock>,
    state: Publisher<PlatoonState>,
    reference: Publisher<PlatoonReference>,
    diagnostics: Publisher<DiagnosticArray>,
    command: Subscription<PlatoonCommand>,
}

/// Counters reported on `/diagnostics`.
#[derive(Debug, Default)]
struct Counters {
    commands_received: u64,
    commands_rejected: u64,
    commands_other_step: u64,
    commands_late: u64,
    commands_missing: u64,
    resends: u64,
    fallback_commands: u64,
}

impl Counters {
    fn values(&self) -> Vec<(&'static str, String)> {
        vec![
            ("commands_received", self.commands_received.to_string()),
            ("commands_rejected", self.commands_rejected.to_string()),
            ("commands_other_step", self.commands_other_step.to_string()),
            ("commands_late", self.commands_late.to_string()),
            ("commands_missing", self.commands_missing.to_string()),
            ("state_resends", self.resends.to_string()),
            ("fallback_commands", self.fallback_commands.to_string()),
        ]
    }
}

async fn publish_step(node: &RosNode, io: &Io, sim: &SimCore) -> anyhow::Result<()> {
    let stamp = sim.stamp(sim.step_index());
    node.set_sim_time(&stamp);
    io.clock.async_publish(Clock { clock: stamp }).await.ok();
    // The reference goes first so a controller holding a state always has its reference.
    io.reference.async_publish(sim.reference()).await.map_err(|e| anyhow::anyhow!("publish reference: {e:?}"))?;
    io.state.async_publish(sim.state()).await.map_err(|e| anyhow::anyhow!("publish state: {e:?}"))?;
    Ok(())
}

/// Applies a received command if it is for the current step; returns whether it was used.
fn try_apply(node: &RosNode, sim: &mut SimCore, cmd: &PlatoonCommand, counters: &mut Counters) -> bool {
    counters.commands_received += 1;
    if cmd.step != sim.step_index() {
        counters.commands_other_step += 1;
        return false;
    }
    match sim.apply(&cmd.speed_command_mps, None) {
        Ok(()) => {
            counters.fallback_commands += u64::from(cmd.fallback);
            true
        }
        Err(e) => {
            counters.commands_rejected += 1;
            node.log(LogLevel::Warn, &format!("rejected command: {e}"));
            false
        }
    }
}

async fn run_lockstep(node: &RosNode, io: &Io, sim: &mut SimCore, p: &SimNodeParams, counters: &mut Counters) -> anyhow::Result<()> {
    let resend = Duration::from_secs_f64(p.timing.resend_period_s);
    let give_up = Duration::from_secs_f64(p.timing.command_timeout_s);
    while !sim.is_finished() {
        publish_step(node, io, sim).await?;
        let started = Instant::now();
        let mut last_send = started;
        loop {
            let waited = started.elapsed();
            if waited >= give_up {
                bail!("no valid command for step {} within {:.1} s (timing.command_timeout_s)", sim.step_index(), give_up.as_secs_f64());
            }
            let until_resend = resend.saturating_sub(last_send.elapsed());
            match tokio::time::timeout(until_resend, io.command.async_take()).await {
                Ok(Ok((cmd, _))) => {
                    if try_apply(node, sim, &cmd, counters) {
                        break;
                    }
                }
                Ok(Err(e)) => {
                    counters.commands_rejected += 1;
                    node.log(LogLevel::Warn, &format!("undecodable command: {e:?}"));
                }
                Err(_) => {
                    counters.resends += 1;
                    publish_step(node, io, sim).await?;
                    last_send = Instant::now();
                }
            }
        }
    }
    Ok(())
}

async fn run_real_time(node: &RosNode, io: &Io, sim: &mut SimCore, counters: &mut Counters) -> anyhow::Result<()> {
    let period = Duration::from_secs_f64(sim.scenario().dt_s);
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut latest: Option<Vec<f64>> = None;
    ticker.tick().await;
    while !sim.is_finished() {
        publish_step(node, io, sim).await?;
        let mut applied = false;
        let deadline = ticker.tick();
        tokio::pin!(deadline);
        loop {
            tokio::select! {
                _ = &mut deadline => break,
                msg = io.command.async_take() => match msg {
                    Ok((cmd, _)) => {
                        if !applied && try_apply(node, sim, &cmd, counters) {
                            applied = true;
                            latest = Some(cmd.speed_command_mps);
                        } else if cmd.step < sim.step_index() {
                            counters.commands_late += 1;
                        }
                    }
                    Err(e) => {
                        counters.commands_rejected += 1;
                        node.log(LogLevel::Warn, &format!("undecodable command: {e:?}"));
                    }
                },
            }
        }
        if !applied {
            counters.commands_missing += 1;
            // Documented behaviour: hold the last command received; before any, hold the
            // speeds the vehicles have.
            let hold = latest.clone().unwrap_or_else(|| sim.state().vehicles.iter().map(|v| v.speed_mps).collect());
            sim.apply(&hold, None).context("holding the last command")?;
        }
    }
    Ok(())
}

async fn wait_for_peers(io: &Io, node: &RosNode, p: &SimNodeParams) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs_f64(p.timing.startup_timeout_s);
    let wanted = p.timing.wait_for_subscribers as usize;
    loop {
        let subs = io.state.get_subscription_count(&node.node);
        let cmd_pubs = io.command.get_publisher_count(&node.node);
        if subs >= wanted && (wanted == 0 || cmd_pubs >= 1) {
            return Ok(());
        }
        if Instant::now() >= deadline {
            bail!("startup: {subs} of {wanted} state subscribers and {cmd_pubs} command publishers after {:.0} s (timing.startup_timeout_s)", p.timing.startup_timeout_s);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

type Loaded = (NodeArgs, node_runtime::ParamSet, SimNodeParams, SimCore, Vec<GapWarning>);

fn load(argv: &[String]) -> anyhow::Result<Loaded> {
    let args = NodeArgs::parse("sim_node", argv)?;
    let set = args.param_set()?;
    let p: SimNodeParams = set.resolve(&args.fully_qualified_name(), RUNTIME_KEYS)?;
    let (sim, warnings) = p.build().map_err(|e| set.blame(e.key().as_deref(), &e))?;
    Ok((args, set, p, sim, warnings))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().collect();
    let (args, set, p, mut sim, warnings) = load(&argv)?;
    let mut node = RosNode::start(args, set, &p)?;
    for w in warnings.iter().take(5) {
        node.log(LogLevel::Warn, &format!("{}: {w}", sim.scenario().source));
    }
    if warnings.len() > 5 {
        node.log(LogLevel::Warn, &format!("{} more reference gaps outside the bounds", warnings.len() - 5));
    }
    let io = Io {
        clock: node.publisher("/clock", TopicKind::Clock)?,
        state: node.publisher("platoon/state", TopicKind::Data)?,
        reference: node.publisher("platoon/reference", TopicKind::Data)?,
        diagnostics: node.publisher("/diagnostics", TopicKind::Diagnostics)?,
        command: node.subscription("platoon/physics_command", TopicKind::Data)?,
    };
    wait_for_peers(&io, &node, &p).await?;
    node.log(
        LogLevel::Info,
        &format!("{} followers, {} steps of {} s from {}, {:?}", sim.scenario().followers.len(), sim.steps(), sim.scenario().dt_s, sim.scenario().source, p.timing.mode),
    );
    let mut counters = Counters::default();
    let started = Instant::now();
    let result = match p.timing.mode {
        TimingMode::Lockstep => run_lockstep(&node, &io, &mut sim, &p, &mut counters).await,
        TimingMode::RealTime => run_real_time(&node, &io, &mut sim, &mut counters).await,
    };
    let (level, message) = match &result {
        Ok(()) => (DiagnosticStatus::LEVEL_OK, format!("run complete: {} steps", sim.steps())),
        Err(e) => (DiagnosticStatus::LEVEL_ERROR, format!("run stopped at step {}: {e}", sim.step_index())),
    };
    let mut values = counters.values();
    values.push(("wall_time_s", format!("{:.3}", started.elapsed().as_secs_f64())));
    node.log(if result.is_ok() { LogLevel::Info } else { LogLevel::Error }, &message);
    let diag = diagnostics::status(&node.args.fully_qualified_name(), sim.stamp(sim.step_index()), level, message, &values);
    io.diagnostics.async_publish(diag).await.ok();
    // Let reliable writers deliver the last messages before the participant goes away.
    tokio::time::sleep(Duration::from_millis(200)).await;
    result
}
