//! `residual_learner_node`: learns online from the platoon state and the physics command,
//! publishes a residual correction for every step and a learner status after each retrain.
//! Retraining runs on a blocking thread, off the step loop; its model is used from the
//! step `swap_delay_steps` after the one that started it (the node waits for it there).

use futures::StreamExt;
use node_runtime::node::LogLevel;
use node_runtime::pairing::StepPairs;
use node_runtime::writers::WriterPin;
use node_runtime::{diagnostics, NodeArgs, RosNode, TopicKind};
use platoon_control::learner::{LearnerParams, ResidualLearner, TrainOutcome};
use platoon_msgs::{DiagnosticArray, DiagnosticStatus, LearnerStatus, PlatoonCommand, PlatoonState, ResidualCorrection};
use tokio::task::JoinHandle;

/// States and commands are kept for this many recent steps while their partner arrives.
const PENDING_STEPS: usize = 64;
/// At most one log line per this period of the node's time says a retrain was rejected [s].
const REJECTED_LOG_PERIOD_S: f64 = 10.0;
/// What `--help` says the node does.
const ABOUT: &str = "online residual learning (PERL). From platoon/state and platoon/physics_command it publishes\nplatoon/residual for every step, retrains every retrain_every_steps and reports each retrain on\nplatoon/learner_status.";

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().collect();
    let (args, set, params) = NodeArgs::load::<LearnerParams>("residual_learner_node", ABOUT, &argv)?;
    let mut learner = ResidualLearner::new(params.clone()).map_err(|e| set.blame(e.key(), &e))?;
    // A change is checked as `set_params` will take it (`output` never changes, so the
    // start's parameters stand for the current ones).
    let initial = params.clone();
    let (mut node, mut live) = RosNode::start_live(args, set, &params, move |next: &LearnerParams| initial.check_change(next).map_err(|e| e.to_string()))?;
    let states = node.subscription::<PlatoonState>("platoon/state", TopicKind::Data)?;
    let commands = node.subscription::<PlatoonCommand>("platoon/physics_command", TopicKind::Data)?;
    let residuals = node.publisher::<ResidualCorrection>("platoon/residual", TopicKind::Data)?;
    let status = node.publisher::<LearnerStatus>("platoon/learner_status", TopicKind::Latched)?;
    let diag = node.publisher::<DiagnosticArray>("/diagnostics", TopicKind::Diagnostics)?;
    let name = node.args.fully_qualified_name();
    node.announce_sources(&["platoon/state", "platoon/physics_command"]);
    node.log(LogLevel::Info, &format!("retraining every {} steps on {}", params.retrain_every_steps, params.window.describe(params.window_samples)));

    let mut pending: StepPairs<PlatoonState, PlatoonCommand> = StepPairs::new(PENDING_STEPS);
    let mut last: Option<ResidualCorrection> = None;
    let mut job: Option<JoinHandle<TrainOutcome>> = None;
    // Ctrl-C and SIGTERM end the loop, also where a shell started the node in the
    // background with SIGINT ignored.
    let mut stop = node_runtime::stop::StopSignals::new()?;
    let mut state_stream = std::pin::pin!(states.async_stream());
    let mut command_stream = std::pin::pin!(commands.async_stream());
    // Another run's states and commands in this domain and namespace are refused.
    let (mut states_from, mut commands_from) = (WriterPin::new("platoon/state"), WriterPin::new("platoon/physics_command"));
    'serve: loop {
        tokio::select! {
            Some(msg) = state_stream.next() => match msg {
                Ok((_, info)) if !states_from.admit(&node, &info) => {}
                Ok((s, _)) => pending.insert_a(s.step, s),
                Err(e) => node.log(LogLevel::Warn, &format!("undecodable state: {e}")),
            },
            Some(msg) = command_stream.next() => match msg {
                Ok((_, info)) if !commands_from.admit(&node, &info) => {}
                Ok((c, _)) => pending.insert_b(c.step, c),
                Err(e) => node.log(LogLevel::Warn, &format!("undecodable command: {e}")),
            },
            _ = stop.recv() => break,
            e = node.dds_lost() => return Err(e),
            else => break,
        }
        for (step, state, command) in pending.take_ready() {
            if let Some(r) = last.as_ref().filter(|r| r.step == step) {
                residuals.async_publish(r.clone()).await.ok();
                continue;
            }
            if let Some(p) = live.changed() {
                let text = match learner.set_params(p) {
                    Ok(()) => format!("new parameters from step {step}"),
                    Err(e) => format!("parameters not applied: {e}"),
                };
                node.log(LogLevel::Info, &text);
            }
            if command.speed_command_mps.len() != state.vehicles.len() || command.speed_command_mps.iter().any(|c| !c.is_finite()) {
                let msg = format!(
                    "step {step}: physics command does not fit the state ({} values for {} vehicles)",
                    command.speed_command_mps.len(),
                    state.vehicles.len()
                );
                node.log(LogLevel::Warn, &msg);
                diag.async_publish(diagnostics::status(&name, state.header.stamp.clone(), DiagnosticStatus::LEVEL_WARN, msg, &[])).await.ok();
                continue;
            }
            // The model of a running retrain applies from a defined step: wait for it there.
            if learner.must_install_before(step) {
                if let Some(handle) = job.take() {
                    learner.install(handle.await?);
                }
            }
            if let Some(j) = learner.observe(&state) {
                job = Some(tokio::task::spawn_blocking(move || j.run()));
            }
            if learner.must_install_before(step) {
                // A swap delay of 0: the model is needed for this very step.
                if let Some(handle) = job.take() {
                    learner.install(handle.await?);
                }
            }
            let (residual, report) = learner.residual(&state, &command.speed_command_mps);
            let msg = ResidualCorrection { header: state.header.clone(), step, residual_mps: residual, model_version: learner.model_version() };
            // Ctrl-C still ends the node while a subscriber holds the residual back.
            tokio::select! {
                published = node.publish_reliably(&residuals, "platoon/residual", msg.clone()) => published?,
                _ = stop.recv() => break 'serve,
            }
            last = Some(msg);
            if let Some(mut r) = report {
                r.header.stamp = state.header.stamp.clone();
                status.async_publish(r.clone()).await.ok();
                let c = learner.counters;
                let values = [
                    ("model_version", learner.model_version().to_string()),
                    ("retrains", c.retrains.to_string()),
                    ("rejected", c.rejected.to_string()),
                    ("clamped_residuals", c.clamped.to_string()),
                ];
                let level = if r.accepted { DiagnosticStatus::LEVEL_OK } else { DiagnosticStatus::LEVEL_WARN };
                let text = if r.accepted { format!("model {} from step {}", r.model_version, r.step) } else { r.reason.clone() };
                diag.async_publish(diagnostics::status(&name, state.header.stamp.clone(), level, text, &values)).await.ok();
                if !r.accepted {
                    // Each rejection is on platoon/learner_status; the log says one per period.
                    node.log_throttled(LogLevel::Warn, "rejected", REJECTED_LOG_PERIOD_S, &format!("retrain of step {} rejected: {}", r.step, r.reason));
                }
            }
        }
    }
    Ok(())
}
