//! `sim_node`: publishes `/clock`, the platoon state and reference, applies the speed
//! commands it receives (physics command plus, when enabled, the learned residual).
//! Run as `sim_node --ros-args --params-file FILE -p key:=value`.

use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use node_runtime::node::LogLevel;
use node_runtime::{diagnostics, NodeArgs, RosNode, TopicKind};
use platoon_msgs::{Clock, DiagnosticArray, DiagnosticStatus, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection};
use ros2_client::{Publisher, Subscription};
use platoon_plant::config::TimingMode;
use platoon_plant::scenario::GapWarning;
use platoon_plant::{SimCore, SimNodeParams};

struct Io {
    clock: Publisher<Clock>,
    state: Publisher<PlatoonState>,
    reference: Publisher<PlatoonReference>,
    diagnostics: Publisher<DiagnosticArray>,
    command: Subscription<PlatoonCommand>,
    /// Only when `residual.enabled`.
    residual: Option<Subscription<ResidualCorrection>>,
}

impl Io {
    async fn next_residual(&self) -> Option<Result<ResidualCorrection, String>> {
        match &self.residual {
            Some(sub) => Some(sub.async_take().await.map(|(r, _)| r).map_err(|e| format!("{e:?}"))),
            None => std::future::pending().await,
        }
    }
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
    residuals_received: u64,
    residuals_rejected: u64,
    residuals_missing: u64,
    slowing_steps: u64,
    /// Lockstep: wall time of each step, from publishing the state to applying the command [s].
    step_times_s: Vec<f64>,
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
            ("residuals_received", self.residuals_received.to_string()),
            ("residuals_rejected", self.residuals_rejected.to_string()),
            ("residuals_missing", self.residuals_missing.to_string()),
            ("slowing_steps", self.slowing_steps.to_string()),
        ]
    }

    /// Percentiles of the step times, for the final report.
    fn step_time_values(&self) -> Vec<(&'static str, String)> {
        if self.step_times_s.is_empty() {
            return Vec::new();
        }
        let mut t = self.step_times_s.clone();
        t.sort_by(f64::total_cmp);
        let at = |q: f64| platoon_plant::metrics::percentile(&t, q) * 1e3;
        vec![
            ("step_time_p50_ms", format!("{:.3}", at(0.5))),
            ("step_time_p99_ms", format!("{:.3}", at(0.99))),
            ("step_time_max_ms", format!("{:.3}", at(1.0))),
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

/// The inputs of the current step as they arrive: the physics command, and the residual.
#[derive(Default)]
struct StepInputs {
    command: Option<PlatoonCommand>,
    command_at: Option<Instant>,
    residual: Option<Vec<f64>>,
    /// A residual message (of any step) came since this was last cleared.
    residual_seen: bool,
}

impl StepInputs {
    /// Waits for the next command or residual and takes it in.
    async fn receive(&mut self, node: &RosNode, io: &Io, sim: &SimCore, counters: &mut Counters) {
        tokio::select! {
            msg = io.command.async_take() => match msg {
                Ok((cmd, _)) => self.offer_command(node, sim, cmd, counters),
                Err(e) => {
                    counters.commands_rejected += 1;
                    node.log(LogLevel::Warn, &format!("undecodable command: {e:?}"));
                }
            },
            Some(msg) = io.next_residual() => match msg {
                Ok(r) => self.offer_residual(node, sim, r, counters),
                Err(e) => {
                    counters.residuals_rejected += 1;
                    node.log(LogLevel::Warn, &format!("undecodable residual: {e}"));
                }
            },
        }
    }

    /// Takes a command if it is a valid one for the current step.
    fn offer_command(&mut self, node: &RosNode, sim: &SimCore, cmd: PlatoonCommand, counters: &mut Counters) {
        counters.commands_received += 1;
        if cmd.step < sim.step_index() {
            counters.commands_late += 1;
        }
        if cmd.step != sim.step_index() {
            counters.commands_other_step += 1;
            return;
        }
        if self.command.is_some() {
            return;
        }
        match sim.check_speeds(&cmd.speed_command_mps) {
            Ok(()) => {
                self.command = Some(cmd);
                self.command_at = Some(Instant::now());
            }
            Err(e) => {
                counters.commands_rejected += 1;
                node.log(LogLevel::Warn, &format!("rejected command: {e}"));
            }
        }
    }

    fn offer_residual(&mut self, node: &RosNode, sim: &SimCore, r: ResidualCorrection, counters: &mut Counters) {
        counters.residuals_received += 1;
        self.residual_seen = true;
        if r.step != sim.step_index() || self.residual.is_some() {
            return;
        }
        match sim.check_speeds(&r.residual_mps) {
            Ok(()) => self.residual = Some(r.residual_mps),
            Err(e) => {
                counters.residuals_rejected += 1;
                node.log(LogLevel::Warn, &format!("rejected residual: {e}"));
            }
        }
    }

    /// Applies the command with the residual if one came, and resets for the next step.
    fn apply(&mut self, sim: &mut SimCore, residual_wanted: bool, counters: &mut Counters) -> anyhow::Result<()> {
        let cmd = self.command.take().context("no command to apply")?;
        if residual_wanted && self.residual.is_none() {
            counters.residuals_missing += 1;
        }
        counters.fallback_commands += u64::from(cmd.fallback);
        sim.apply(&cmd.speed_command_mps, self.residual.take().as_deref())?;
        self.command_at = None;
        Ok(())
    }
}

async fn run_lockstep(node: &RosNode, io: &Io, sim: &mut SimCore, p: &SimNodeParams, counters: &mut Counters) -> anyhow::Result<()> {
    let resend = Duration::from_secs_f64(p.timing.resend_period_s);
    let give_up = Duration::from_secs_f64(p.timing.command_timeout_s);
    let residual_wait = Duration::from_secs_f64(p.residual.timeout_s);
    let mut inputs = StepInputs::default();
    // Whether the learner answers: after a residual fails to come within
    // `residual.timeout_s`, the steps go on with physics alone and without waiting, until a
    // residual message (a restarted learner's) shows it is back.
    let mut learner_answers = io.residual.is_some();
    while !sim.is_finished() {
        publish_step(node, io, sim).await?;
        let started = Instant::now();
        let mut last_send = started;
        if io.residual.is_some() && !learner_answers && std::mem::take(&mut inputs.residual_seen) {
            learner_answers = true;
            warn(node, io, sim, DiagnosticStatus::LEVEL_OK, "residuals are back: physics plus residual again", counters).await;
        }
        loop {
            let wait = match inputs.command_at {
                // Without a residual after `residual.timeout_s`, the physics command alone.
                Some(at) if !learner_answers || inputs.residual.is_some() || at.elapsed() >= residual_wait => {
                    if learner_answers && inputs.residual.is_none() {
                        learner_answers = false;
                        inputs.residual_seen = false;
                        let text = format!("no residual within {:.2} s (residual.timeout_s): physics commands alone until the learner answers again", residual_wait.as_secs_f64());
                        warn(node, io, sim, DiagnosticStatus::LEVEL_WARN, &text, counters).await;
                    }
                    inputs.apply(sim, io.residual.is_some(), counters)?;
                    counters.step_times_s.push(started.elapsed().as_secs_f64());
                    break;
                }
                Some(at) => residual_wait.saturating_sub(at.elapsed()).min(resend.saturating_sub(last_send.elapsed())),
                None => {
                    if started.elapsed() >= give_up {
                        bail!("no valid command for step {} within {:.1} s (timing.command_timeout_s)", sim.step_index(), give_up.as_secs_f64());
                    }
                    resend.saturating_sub(last_send.elapsed())
                }
            };
            tokio::select! {
                () = inputs.receive(node, io, sim, counters) => {}
                _ = tokio::time::sleep(wait) => {
                    // Whatever is missing (command or residual), the state of the step again:
                    // the controllers answer a repeated state with their cached reply.
                    if last_send.elapsed() >= resend {
                        counters.resends += 1;
                        publish_step(node, io, sim).await?;
                        last_send = Instant::now();
                    }
                }
            }
        }
    }
    Ok(())
}

/// Logs `text` and reports it on `/diagnostics` with the counters so far.
async fn warn(node: &RosNode, io: &Io, sim: &SimCore, level: u8, text: &str, counters: &Counters) {
    let message = format!("step {}: {text}", sim.step_index());
    node.log(if level == DiagnosticStatus::LEVEL_OK { LogLevel::Info } else { LogLevel::Warn }, &message);
    let d = diagnostics::status(&node.args.fully_qualified_name(), sim.stamp(sim.step_index()), level, message, &counters.values());
    io.diagnostics.async_publish(d).await.ok();
}

async fn run_real_time(node: &RosNode, io: &Io, sim: &mut SimCore, p: &SimNodeParams, counters: &mut Counters) -> anyhow::Result<()> {
    let dt_s = sim.scenario().dt_s;
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(dt_s));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let wants_residual = io.residual.is_some();
    let mut latest: Option<PlatoonCommand> = None;
    // Steps in a row without a command.
    let mut missing = 0u64;
    let mut inputs = StepInputs::default();
    ticker.tick().await;
    while !sim.is_finished() {
        publish_step(node, io, sim).await?;
        let deadline = ticker.tick();
        tokio::pin!(deadline);
        // Collect until the tick: the step is applied at the tick with what has come.
        loop {
            tokio::select! {
                _ = &mut deadline => break,
                () = inputs.receive(node, io, sim, counters) => {}
            }
        }
        if inputs.command.is_some() {
            if missing > 0 {
                warn(node, io, sim, DiagnosticStatus::LEVEL_OK, &format!("commands are back after {missing} steps without one"), counters).await;
            }
            missing = 0;
            latest.clone_from(&inputs.command);
        } else {
            counters.commands_missing += 1;
            missing += 1;
            let missing_s = missing as f64 * dt_s;
            let speeds: Vec<f64> = sim.state().vehicles.iter().map(|v| v.speed_mps).collect();
            let command = platoon_plant::config::command_without_controller(&p.timing, missing_s, latest.as_ref().map(|c| c.speed_command_mps.as_slice()), &speeds);
            if missing == 1 {
                warn(node, io, sim, DiagnosticStatus::LEVEL_WARN, &format!("no command: holding the last one for {} s (timing.command_hold_s)", p.timing.command_hold_s), counters).await;
            }
            if missing_s > p.timing.command_hold_s {
                counters.slowing_steps += 1;
                if (missing - 1) as f64 * dt_s <= p.timing.command_hold_s {
                    let text = format!("no command for {missing_s:.2} s: ramping every follower's command down at {} m/s^2 (timing.stop_decel_mps2)", p.timing.stop_decel_mps2);
                    warn(node, io, sim, DiagnosticStatus::LEVEL_WARN, &text, counters).await;
                }
            }
            // Not `latest`: a returning controller's first command replaces this one. A
            // residual belongs to a physics command, so none goes with this one.
            inputs.residual = None;
            inputs.command = Some(PlatoonCommand { step: sim.step_index(), speed_command_mps: command, ..Default::default() });
        }
        inputs.apply(sim, wants_residual, counters)?;
    }
    Ok(())
}

async fn wait_for_peers(io: &Io, node: &RosNode, p: &SimNodeParams) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs_f64(p.timing.startup_timeout_s);
    let wanted = p.timing.wait_for_subscribers as usize;
    loop {
        let subs = io.state.get_subscription_count(&node.node);
        let cmd_pubs = io.command.get_publisher_count(&node.node);
        let residual_pubs = io.residual.as_ref().map_or(1, |r| r.get_publisher_count(&node.node));
        if subs >= wanted && (wanted == 0 || (cmd_pubs >= 1 && residual_pubs >= 1)) {
            return Ok(());
        }
        if Instant::now() >= deadline {
            bail!("startup: {subs} of {wanted} state subscribers, {cmd_pubs} command and {residual_pubs} residual publishers after {:.0} s (timing.startup_timeout_s)", p.timing.startup_timeout_s);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

type Loaded = (NodeArgs, node_runtime::ParamSet, SimNodeParams, SimCore, Vec<GapWarning>);

fn load(argv: &[String]) -> anyhow::Result<Loaded> {
    let (args, set, p) = NodeArgs::load::<SimNodeParams>("sim_node", argv)?;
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
        residual: if p.residual.enabled { Some(node.subscription("platoon/residual", TopicKind::Data)?) } else { None },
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
        TimingMode::RealTime => run_real_time(&node, &io, &mut sim, &p, &mut counters).await,
    };
    let (level, message) = match &result {
        Ok(()) => (DiagnosticStatus::LEVEL_OK, format!("run complete: {} steps", sim.steps())),
        Err(e) => (DiagnosticStatus::LEVEL_ERROR, format!("run stopped at step {}: {e}", sim.step_index())),
    };
    let mut values = counters.values();
    values.extend(counters.step_time_values());
    values.push(("wall_time_s", format!("{:.3}", started.elapsed().as_secs_f64())));
    node.log(if result.is_ok() { LogLevel::Info } else { LogLevel::Error }, &message);
    let diag = diagnostics::status(&node.args.fully_qualified_name(), sim.stamp(sim.step_index()), level, message, &values);
    io.diagnostics.async_publish(diag).await.ok();
    // Let reliable writers deliver (and resend) the last messages before the participant goes away.
    tokio::time::sleep(Duration::from_secs_f64(p.timing.linger_s)).await;
    result
}
