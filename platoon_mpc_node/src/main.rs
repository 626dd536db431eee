//! `platoon_mpc_node`: turns each platoon state (with the reference of the same step) into
//! a physics speed command. Run as `platoon_mpc_node --ros-args --params-file FILE`.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use futures::StreamExt;
use node_runtime::node::LogLevel;
use node_runtime::pairing::StepPairs;
use node_runtime::writers::WriterPin;
use node_runtime::{diagnostics, NodeArgs, RosNode, TopicKind};
use platoon_control::mpc::{MpcCore, MpcInput, MpcParams, SolveStatus};
use platoon_msgs::{DiagnosticArray, DiagnosticStatus, PlatoonCommand, PlatoonReference, PlatoonState};

/// References and states are kept for this many recent steps while their partner arrives.
const PENDING_STEPS: usize = 64;

/// What `--help` says the node does.
const ABOUT: &str = "the centralized platoon MPC. For every platoon/state (with platoon/reference of its step) it\npublishes platoon/physics_command; reports fallbacks, refused input and the age of late states on /diagnostics.";

#[derive(Default)]
struct Counters {
    solved: u64,
    /// Solved by the relaxed problem (counted in `solved` too).
    relaxed: u64,
    fallbacks: u64,
    invalid_inputs: u64,
    undecodable: u64,
    repeats: u64,
    out_of_order: u64,
    /// States and references of another publisher than the node's plant, refused.
    foreign: u64,
    /// The oldest state a solve took (over a delaying state link) [s].
    oldest_state_s: f64,
}

impl Counters {
    /// The counters as the final log line says them.
    fn summary(&self) -> String {
        format!(
            "{} solved ({} relaxed), {} fallbacks, {} invalid inputs, {} undecodable, {} repeats, {} out of order, {} from another publisher, states up to {:.3} s old",
            self.solved,
            self.relaxed,
            self.fallbacks,
            self.invalid_inputs,
            self.undecodable,
            self.repeats,
            self.out_of_order,
            self.foreign,
            self.oldest_state_s
        )
    }
}

/// How old each follower's state in `input` is [s].
fn state_ages_s(input: &MpcInput) -> Vec<f64> {
    input.measured_step.iter().map(|&m| (input.step - m) as f64 * input.dt_s).collect()
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().collect();
    let (args, set, params) = NodeArgs::load::<MpcParams>("platoon_mpc_node", ABOUT, &argv)?;
    let mut mpc = MpcCore::new(params.clone()).map_err(|e| set.blame(e.key(), &e))?;
    // Entries per vehicle of the newest reference (0: none yet). A live change that needs
    // more (a longer horizon) is refused, rather than leaving every later state unsolvable.
    let preview = Arc::new(AtomicUsize::new(0));
    let seen = preview.clone();
    // The platoon's size and step [s] of the newest state solved: a live change is set up
    // for them as a run's parameters are before it starts (a forced backend that does not
    // apply is refused then, not at every later step).
    let shape = Arc::new(std::sync::Mutex::new(None::<(usize, f64)>));
    let solved_shape = shape.clone();
    let check = move |next: &MpcParams| {
        let mut core = MpcCore::new(next.clone()).map_err(|e| e.to_string())?;
        if let Some((vehicles, dt_s)) = *solved_shape.lock().expect("shape lock") {
            core.prepare(vehicles, dt_s).map_err(|e| e.to_string())?;
        }
        let (need, have) = (next.reference_len(), seen.load(Ordering::Relaxed));
        if have > 0 && need > have {
            return Err(format!(
                "horizon = {} needs {need} reference entries per vehicle, platoon/reference carries {have} (its publisher needs a larger preview_steps, set at its start)",
                next.horizon
            ));
        }
        Ok(())
    };
    let (mut node, mut live) = RosNode::start_live(args, set, &params, check)?;
    let states = node.subscription::<PlatoonState>("platoon/state", TopicKind::Data)?;
    let references = node.subscription::<PlatoonReference>("platoon/reference", TopicKind::Data)?;
    let commands = node.publisher::<PlatoonCommand>("platoon/physics_command", TopicKind::Data)?;
    let diag = node.publisher::<DiagnosticArray>("/diagnostics", TopicKind::Diagnostics)?;
    let name = node.args.fully_qualified_name();
    node.announce_sources(&["platoon/state", "platoon/reference"]);
    node.log(
        LogLevel::Info,
        &format!("horizon {}, solver backend {}, waiting for platoon/state", params.horizon, param_schema::spelled(&params.solver.backend)),
    );
    // The backend `auto` chose, said once per problem shape.
    let mut backend_said = None;

    let mut pending: StepPairs<PlatoonState, PlatoonReference> = StepPairs::new(PENDING_STEPS);
    // The last command, republished when the same state arrives again (a resend).
    let mut last: Option<PlatoonCommand> = None;
    let mut counters = Counters::default();
    // Ctrl-C and SIGTERM end the loop, also where a shell started the node in the
    // background with SIGINT ignored.
    let mut stop = node_runtime::stop::StopSignals::new()?;
    let mut state_stream = std::pin::pin!(states.async_stream());
    let mut ref_stream = std::pin::pin!(references.async_stream());
    let (mut states_from, mut references_from) = (WriterPin::new("platoon/state"), WriterPin::new("platoon/reference"));
    'serve: loop {
        tokio::select! {
            Some(msg) = ref_stream.next() => match msg {
                Ok((_, info)) if !references_from.admit(&node, &info) => counters.foreign += 1,
                Ok((r, _)) => {
                    preview.store(r.preview_len(), Ordering::Relaxed);
                    pending.insert_b(r.step, r);
                }
                Err(e) => { counters.undecodable += 1; node.log(LogLevel::Warn, &format!("undecodable reference: {e}")); }
            },
            Some(msg) = state_stream.next() => match msg {
                Ok((_, info)) if !states_from.admit(&node, &info) => counters.foreign += 1,
                Ok((s, _)) => pending.insert_a(s.step, s),
                Err(e) => { counters.undecodable += 1; node.log(LogLevel::Warn, &format!("undecodable state: {e}")); }
            },
            _ = stop.recv() => break,
            e = node.dds_lost() => return Err(e),
            else => break,
        }
        // Solve every state whose reference is here, oldest first.
        for (step, state, reference) in pending.take_ready() {
            if let Some(cmd) = last.as_ref().filter(|c| c.step == step) {
                counters.repeats += 1;
                commands.async_publish(cmd.clone()).await.ok();
                continue;
            }
            // A step older than the last one answered is stale (reordered, or a duplicate of
            // an old one): refused. Step 0 starts a new run.
            if let Some(newest) = last.as_ref().map(|c| c.step).filter(|&n| step < n && step != 0) {
                counters.out_of_order += 1;
                let msg = format!("step {step}: refused, older than step {newest} already answered");
                node.log(LogLevel::Warn, &msg);
                let values = [("out_of_order", counters.out_of_order.to_string())];
                diag.async_publish(diagnostics::status(&name, state.header.stamp.clone(), DiagnosticStatus::LEVEL_WARN, msg, &values)).await.ok();
                continue;
            }
            // An accepted parameter change applies from the next state solved, set up for
            // its platoon first: one accepted before any state was solved could not be
            // checked against the platoon, and is not applied where it cannot solve it.
            if let Some(p) = live.changed() {
                let next = MpcCore::new(p).and_then(|mut m| {
                    let input = MpcInput::from_msgs(m.params(), &state, &reference)?;
                    m.prepare(input.state.len(), input.dt_s)?;
                    Ok(m)
                });
                match next {
                    Ok(m) => {
                        mpc = m;
                        node.log(LogLevel::Info, &format!("new parameters from step {step}"));
                    }
                    Err(e) => node.log(LogLevel::Warn, &format!("parameters not applied, the previous ones kept: {e}")),
                }
            }
            let solution = MpcInput::from_msgs(mpc.params(), &state, &reference).and_then(|input| {
                let solution = mpc.solve(&input)?;
                *shape.lock().expect("shape lock") = Some((input.state.len(), input.dt_s));
                Ok((solution, state_ages_s(&input)))
            });
            match solution {
                Ok((sol, ages_s)) => {
                    let oldest_s = ages_s.iter().copied().fold(0.0, f64::max);
                    counters.oldest_state_s = counters.oldest_state_s.max(oldest_s);
                    // About once a second, while any state is older than its step.
                    let every = (1.0 / reference.dt_s).round().max(1.0) as u64;
                    if oldest_s > 0.0 && step % every == 0 {
                        let keys: Vec<String> = (1..=ages_s.len()).map(|id| format!("state_age_s.vehicle_{id}")).collect();
                        let values: Vec<(&str, String)> = keys.iter().map(String::as_str).zip(ages_s.iter().map(|a| format!("{a:.3}"))).collect();
                        let msg = format!("step {step}: states up to {oldest_s:.3} s old (predicted to now with the lag model)");
                        diag.async_publish(diagnostics::status(&name, state.header.stamp.clone(), DiagnosticStatus::LEVEL_OK, msg, &values)).await.ok();
                    }
                    if mpc.backend() != backend_said {
                        backend_said = mpc.backend();
                        if let Some((backend, form)) = backend_said {
                            node.log(
                                LogLevel::Info,
                                &format!(
                                    "step {step}: {} vehicles, QP solved by {} in the {} form",
                                    state.vehicles.len(),
                                    param_schema::spelled(&backend),
                                    param_schema::spelled(&form)
                                ),
                            );
                        }
                    }
                    let cmd = sol.to_msg(state.header.clone());
                    if sol.fallback {
                        counters.fallbacks += 1;
                        let msg = format!("step {step}: solver status {}, fallback command applied", sol.status.name());
                        node.log(LogLevel::Warn, &msg);
                        let d = diagnostics::status(&name, state.header.stamp.clone(), DiagnosticStatus::LEVEL_WARN, msg, &[]);
                        diag.async_publish(d).await.ok();
                    } else {
                        counters.solved += 1;
                        counters.relaxed += u64::from(sol.status == SolveStatus::Relaxed);
                    }
                    // Ctrl-C still ends the node while a subscriber holds the command back.
                    tokio::select! {
                        published = node.publish_reliably(&commands, "platoon/physics_command", cmd.clone()) => published?,
                        _ = stop.recv() => break 'serve,
                    }
                    last = Some(cmd);
                }
                Err(e) => {
                    counters.invalid_inputs += 1;
                    let values = [("invalid_inputs", counters.invalid_inputs.to_string())];
                    let d = diagnostics::status(&name, state.header.stamp.clone(), DiagnosticStatus::LEVEL_WARN, format!("no command: {e}"), &values);
                    diag.async_publish(d).await.ok();
                    node.log(LogLevel::Warn, &format!("no command: {e}"));
                }
            }
        }
    }
    node.log(LogLevel::Info, &format!("stopped: {}", counters.summary()));
    Ok(())
}
