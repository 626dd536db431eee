//! `sim_node`: publishes `/clock`, the platoon state and reference, applies the speed
//! commands it receives (physics command plus, when enabled, the learned residual). What
//! each step applies is decided by the plant's step arbiter; this node does the I/O.
//! Run as `sim_node --ros-args --params-file FILE -p key:=value`.

use std::time::{Duration, Instant};

use anyhow::bail;
use node_runtime::node::LogLevel;
use node_runtime::writers::WriterPin;
use node_runtime::{diagnostics, NodeArgs, RosNode, TopicKind};
use platoon_msgs::{Clock, DiagnosticArray, DiagnosticStatus, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection};
use platoon_plant::arbiter::{peers_ready, startup_failure, Decision, Peers, StepArbiter, TimingMode};
use platoon_plant::scenario::GapWarning;
use platoon_plant::{SimCore, SimNodeParams, RECEIVED_STATE};
use ros2_client::{MessageInfo, Publisher, Subscription};

/// What `--help` says the node does.
const ABOUT: &str = "the platoon simulator. Publishes /clock, platoon/state and platoon/reference each step (and, where\nsim.channel.state delays or loses states, the controllers' view on platoon/state_received); applies\nplatoon/physics_command plus, with residual.enabled, platoon/residual; reports on /diagnostics.";

struct Io {
    clock: Publisher<Clock>,
    state: Publisher<PlatoonState>,
    /// The state as the controller has it, where the state links delay or lose it.
    received: Option<Publisher<PlatoonState>>,
    reference: Publisher<PlatoonReference>,
    diagnostics: Publisher<DiagnosticArray>,
    command: Subscription<PlatoonCommand>,
    /// Only when `residual.enabled`.
    residual: Option<Subscription<ResidualCorrection>>,
}

impl Io {
    async fn next_residual(&self) -> Option<Result<(ResidualCorrection, MessageInfo), String>> {
        match &self.residual {
            Some(sub) => Some(sub.async_take().await.map_err(|e| format!("{e}"))),
            None => std::future::pending().await,
        }
    }
}

async fn publish_step(node: &RosNode, io: &Io, sim: &SimCore) -> anyhow::Result<()> {
    let stamp = sim.stamp(sim.step_index());
    node.set_sim_time(&stamp);
    io.clock.async_publish(Clock { clock: stamp }).await.ok();
    // The reference goes first so a controller holding a state always has its reference.
    node.publish_reliably(&io.reference, "platoon/reference", sim.reference()).await?;
    node.publish_reliably(&io.state, "platoon/state", sim.state()).await?;
    if let (Some(publisher), Some(received)) = (&io.received, sim.received_state()) {
        node.publish_reliably(publisher, RECEIVED_STATE, received).await?;
    }
    Ok(())
}

/// Logs the arbiter's notices and reports each on `/diagnostics` with the counters so far.
async fn report_notices(node: &RosNode, io: &Io, sim: &SimCore, arbiter: &mut StepArbiter) {
    for n in arbiter.take_notices() {
        let message = format!("step {}: {}", n.step, n.text);
        node.log(if n.warning { LogLevel::Warn } else { LogLevel::Info }, &message);
        let level = if n.warning { DiagnosticStatus::LEVEL_WARN } else { DiagnosticStatus::LEVEL_OK };
        let d = diagnostics::status(&node.args.fully_qualified_name(), sim.stamp(n.step), level, message, &arbiter.counters.values());
        io.diagnostics.async_publish(d).await.ok();
    }
}

/// Runs the scenario to its end: each step publishes the state, then does what the arbiter
/// decides with the commands and residuals that come. Real time steps on a fixed schedule
/// of one tick per dt (a late step skips the ticks it missed).
async fn run(node: &RosNode, io: &Io, sim: &mut SimCore, arbiter: &mut StepArbiter) -> anyhow::Result<()> {
    let origin = Instant::now();
    let now_s = || origin.elapsed().as_secs_f64();
    let period = Duration::from_secs_f64(sim.scenario().dt_s);
    let real_time = arbiter.timing().mode == TimingMode::RealTime;
    let mut tick = tokio::time::Instant::now();
    let (mut commands_from, mut residuals_from) = (WriterPin::new("platoon/physics_command"), WriterPin::new("platoon/residual"));
    let mut first = true;
    while !sim.is_finished() {
        publish_step(node, io, sim).await?;
        if std::mem::take(&mut first) {
            node.peers().cleared_resending(|| publish_step(node, io, sim)).await?;
        }
        let deadline = if real_time {
            tick += period;
            while tick <= tokio::time::Instant::now() {
                tick += period;
            }
            (tick.into_std() - origin).as_secs_f64()
        } else {
            f64::INFINITY
        };
        arbiter.begin(sim.step_index(), now_s(), deadline);
        // What a held command starts from before any came (real time only); fixed within a step.
        let speeds: Vec<f64> = if real_time { sim.state().vehicles.iter().map(|v| v.speed_mps).collect() } else { Vec::new() };
        loop {
            report_notices(node, io, sim, arbiter).await;
            match arbiter.poll(now_s(), &speeds) {
                Decision::Wait { until_s } => {
                    let until = origin + Duration::from_secs_f64(until_s.min(now_s() + 3600.0));
                    tokio::select! {
                        msg = io.command.async_take() => match msg {
                            Ok((_, info)) if !commands_from.admit(node, &info) => arbiter.counters.foreign_messages += 1,
                            Ok((c, _)) => if let Err(e) = arbiter.offer_command(c, now_s()) {
                                node.log(LogLevel::Warn, &e.to_string());
                            },
                            Err(e) => {
                                arbiter.undecodable_command();
                                node.log(LogLevel::Warn, &format!("undecodable command: {e}"));
                            }
                        },
                        Some(msg) = io.next_residual() => match msg {
                            Ok((_, info)) if !residuals_from.admit(node, &info) => arbiter.counters.foreign_messages += 1,
                            Ok((r, _)) => if let Err(e) = arbiter.offer_residual(r.step, r.residual_mps) {
                                node.log(LogLevel::Warn, &e.to_string());
                            },
                            Err(e) => {
                                arbiter.undecodable_residual();
                                node.log(LogLevel::Warn, &format!("undecodable residual: {e}"));
                            }
                        },
                        _ = tokio::time::sleep_until(until.into()) => {}
                    }
                }
                // Whatever is missing (command or residual), the state of the step again: the
                // controllers answer a repeated state with their cached reply.
                Decision::Resend => publish_step(node, io, sim).await?,
                Decision::Apply(a) => {
                    let (before, braked, limited) = (sim.gaps().collisions, sim.safety_interventions(), sim.braking_limited());
                    sim.apply_planned(&a.physics_mps, a.residual_mps.as_deref(), a.plan.as_ref())?;
                    if braked == 0 && sim.safety_interventions() > 0 {
                        let p = sim.safety();
                        let text = format!(
                            "step {}: a command would have closed a gap below {} m: the plant braked (up to {} m/s^2); every such step is counted as safety_braking",
                            sim.step_index() - 1,
                            p.gap_min_m,
                            p.max_decel_mps2
                        );
                        node.log(LogLevel::Warn, &text);
                    }
                    if limited == 0 && sim.braking_limited() > 0 {
                        let text = format!(
                            "step {}: a follower would brake harder than the plant's limit of {} m/s^2 and brakes at it; every such step is counted as braking_limited",
                            sim.step_index() - 1,
                            sim.braking_limit_mps2()
                        );
                        node.log(LogLevel::Warn, &text);
                    }
                    if before == 0 && sim.gaps().collisions > 0 {
                        let text = format!("step {}: a follower is at or past the vehicle ahead (gap <= 0): a collision", sim.step_index());
                        node.log(LogLevel::Error, &text);
                        let d = diagnostics::status(
                            &node.args.fully_qualified_name(),
                            sim.stamp(sim.step_index()),
                            DiagnosticStatus::LEVEL_ERROR,
                            text,
                            &arbiter.counters.values(),
                        );
                        io.diagnostics.async_publish(d).await.ok();
                    }
                    break;
                }
                Decision::GiveUp(reason) => bail!(reason),
            }
        }
        report_notices(node, io, sim, arbiter).await;
        if real_time {
            tokio::time::sleep_until(tick).await;
        }
    }
    Ok(())
}

async fn wait_for_peers(io: &Io, node: &RosNode, p: &SimNodeParams) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs_f64(p.timing.startup_timeout_s);
    loop {
        let peers = Peers {
            // The controllers subscribe to the state they receive, the others to the truth.
            state_subscribers: io.state.get_subscription_count(&node.node) + io.received.as_ref().map_or(0, |r| r.get_subscription_count(&node.node)),
            command_publishers: io.command.get_publisher_count(&node.node),
            residual_publishers: io.residual.as_ref().map_or(0, |r| r.get_publisher_count(&node.node)),
        };
        if peers_ready(&p.timing, &p.residual, &peers) {
            return Ok(());
        }
        if Instant::now() >= deadline {
            bail!("startup: {}", startup_failure(&p.timing, &p.residual, &peers));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

type Loaded = (NodeArgs, node_runtime::ParamSet, SimNodeParams, SimCore, Vec<GapWarning>);

fn load(argv: &[String]) -> anyhow::Result<Loaded> {
    let (args, set, p) = NodeArgs::load::<SimNodeParams>("sim_node", ABOUT, argv)?;
    let (sim, warnings) = p.build().map_err(|e| set.blame(e.key().as_deref(), &e))?;
    Ok((args, set, p, sim, warnings))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().collect();
    let (args, set, p, mut sim, warnings) = load(&argv)?;
    let mut arbiter = StepArbiter::new(p.timing.clone(), p.residual.clone(), sim.scenario().followers.len(), sim.scenario().dt_s)?;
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
        received: if p.sim.channel.state_is_ideal() { None } else { Some(node.publisher(RECEIVED_STATE, TopicKind::Data)?) },
        reference: node.publisher("platoon/reference", TopicKind::Data)?,
        diagnostics: node.publisher("/diagnostics", TopicKind::Diagnostics)?,
        command: node.subscription("platoon/physics_command", TopicKind::Data)?,
        residual: if p.residual.enabled { Some(node.subscription("platoon/residual", TopicKind::Data)?) } else { None },
    };
    node.announce_sources(&["platoon/physics_command", "platoon/residual"]);
    tokio::select! {
        waited = wait_for_peers(&io, &node, &p) => waited?,
        e = node.dds_lost() => return Err(e),
    }
    node.log(
        LogLevel::Info,
        &format!(
            "{} followers, {} steps of {} s from {}, {} timing",
            sim.scenario().followers.len(),
            sim.steps(),
            sim.scenario().dt_s,
            sim.scenario().source,
            param_schema::spelled(&p.timing.mode)
        ),
    );
    let started = Instant::now();
    let result = tokio::select! {
        result = run(&node, &io, &mut sim, &mut arbiter) => result,
        e = node.dds_lost() => Err(e),
    };
    let (level, message) = match &result {
        Ok(()) if sim.gaps().collisions > 0 => {
            (DiagnosticStatus::LEVEL_ERROR, format!("run complete: {} steps, {} follower-steps in collision", sim.steps(), sim.gaps().collisions))
        }
        Ok(()) => (DiagnosticStatus::LEVEL_OK, format!("run complete: {} steps", sim.steps())),
        Err(e) => (DiagnosticStatus::LEVEL_ERROR, format!("run stopped at step {}: {e}", sim.step_index())),
    };
    let mut values = arbiter.counters.values();
    values.extend(arbiter.counters.step_time_values());
    values.push(("wall_time_s", format!("{:.3}", started.elapsed().as_secs_f64())));
    let gaps = sim.gaps();
    values.push(("min_gap_m", format!("{:.3}", gaps.min_gap_m)));
    values.push(("collisions", gaps.collisions.to_string()));
    values.push(("below_gap_min", gaps.below_gap_min.to_string()));
    values.push(("safety_braking", sim.safety_interventions().to_string()));
    values.push(("braking_limited", sim.braking_limited().to_string()));
    let (sent, lost) = sim.commands_sent_lost();
    values.push(("commands_sent", sent.to_string()));
    values.push(("commands_lost", lost.to_string()));
    let (sent, lost) = sim.states_sent_lost();
    values.push(("states_sent", sent.to_string()));
    values.push(("states_lost", lost.to_string()));
    node.log(if result.is_ok() { LogLevel::Info } else { LogLevel::Error }, &message);
    let diag = diagnostics::status(&node.args.fully_qualified_name(), sim.stamp(sim.step_index()), level, message, &values);
    io.diagnostics.async_publish(diag).await.ok();
    // Let reliable writers deliver (and resend) the last messages before the participant goes away.
    tokio::time::sleep(Duration::from_secs_f64(p.timing.linger_s)).await;
    result
}
