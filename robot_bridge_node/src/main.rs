//! `robot_bridge_node`: the platoon's plant is a set of Zumo robots on a ring. Every control
//! period it publishes the platoon state (odometry from each robot's telemetry, the IR gap,
//! stale flags) and the reference; the plant's step arbiter, as in `sim_node`, decides what
//! the period applies (the physics command plus the residual when enabled; without a
//! command the last one held, then ramped down), the braking rule lowers what would close
//! a gap, and the bridge turns each speed into a motor duty with equation (29) and sends
//! it. Each robot has its own connection task, so a slow or lost robot never holds up the
//! others; a lost robot is reconnected with backoff and marked stale meanwhile. The links
//! speak PROTOCOL.md's version 2, authenticated with each robot's key, unless
//! `link.allow_version_1` allows the unauthenticated version 1.
//! Run as `robot_bridge_node --ros-args --params-file FILE`.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use futures::StreamExt;
use node_runtime::node::LogLevel;
use node_runtime::writers::WriterPin;
use node_runtime::{diagnostics, NodeArgs, RosNode, TopicKind};
use platoon_msgs::{DiagnosticArray, DiagnosticStatus, Header, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection, Time};
use platoon_plant::arbiter::{peers_ready, startup_failure, Decision, Peers, StepArbiter, StepCounters};
use platoon_plant::robots::bridge::{duty, BridgeCore, BridgeParams, CommandTiming, LinkSetupError, Odometry};
use platoon_plant::robots::link::{LinkCounters, LinkEnd, LinkError, Opened, Security};
use platoon_plant::robots::protocol::{Command, DecodeCounters, Decoder, Frame, Hello, MotorMode};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::mpsc;

/// What the connection task of one robot knows, shared with the control loop.
#[derive(Debug, Default)]
struct RobotStatus {
    connected: bool,
    odometry: Option<Odometry>,
    telemetry_at: Option<Instant>,
    connections: u64,
    last_error: String,
    decode: DecodeCounters,
    /// Authenticated and refused frames of the current connection.
    link: LinkCounters,
    /// Commands not sent because the link was busy or down.
    dropped_commands: u64,
}

type Shared = Arc<Mutex<RobotStatus>>;

/// Commands queued per robot before newer ones are dropped: a slow link must not build a
/// backlog of stale commands.
const COMMAND_QUEUE: usize = 4;

/// Serves one connection until it fails; the reason is returned. A robot counts as
/// connected once its HELLO and a first telemetry came (in version 2 authenticated, which
/// shows it holds the session keys of this very handshake).
async fn run_connection(
    stream: TcpStream,
    status: &Shared,
    start_m: f64,
    params: &BridgeParams,
    security: &Security,
    commands: &mut mpsc::Receiver<Frame>,
) -> String {
    stream.set_nodelay(true).ok();
    let (mut rx, mut tx) = stream.into_split();
    let mut decoder = Decoder::default();
    let mut session = Session { link: LinkEnd::pc(security.clone()), security, hello: None, ready: false, start_m, params };
    let mut buf = [0u8; 1024];
    let ready_within = Duration::from_secs_f64(params.reconnect.connect_timeout_s);
    let ready_deadline = tokio::time::sleep(ready_within);
    tokio::pin!(ready_deadline);
    let reason = 'serve: loop {
        tokio::select! {
            _ = &mut ready_deadline, if !session.ready => {
                let s = ready_within.as_secs_f64();
                break match session.hello {
                    None => format!("connected, but no HELLO within {s} s (reconnect.connect_timeout_s): not a robot, or another client holds it"),
                    Some(_) => format!("HELLO, but no telemetry within {s} s (reconnect.connect_timeout_s): the robot refused this PC's AUTH, or another client drives it"),
                };
            }
            n = rx.read(&mut buf) => match n {
                Ok(0) => break "the robot closed the connection".to_owned(),
                Err(e) => break e.to_string(),
                Ok(n) => {
                    decoder.push(&buf[..n]);
                    let replies = match session.take(&mut decoder, status) {
                        Ok(replies) => replies,
                        Err(reason) => break reason,
                    };
                    for reply in replies {
                        if let Err(e) = tx.write_all(&reply).await {
                            break 'serve e.to_string();
                        }
                    }
                }
            },
            Some(frame) = commands.recv() => match session.link.seal(&frame) {
                Ok(bytes) => if let Err(e) = tx.write_all(&bytes).await {
                    break e.to_string();
                },
                Err(e @ LinkError::CounterExhausted) => break e.to_string(),
                // Not yet authenticated: nothing the robot would take.
                Err(_) => status.lock().expect("status lock").dropped_commands += 1,
            }
        }
    };
    reason
}

/// One connection's link and handshake.
struct Session<'a> {
    link: LinkEnd,
    security: &'a Security,
    hello: Option<Hello>,
    /// HELLO and a first telemetry came.
    ready: bool,
    start_m: f64,
    params: &'a BridgeParams,
}

impl Session<'_> {
    /// Takes the frames decoded so far into the robot's status; returns the handshake's
    /// answers to send, or why the connection fails.
    fn take(&mut self, decoder: &mut Decoder, status: &Shared) -> Result<Vec<Vec<u8>>, String> {
        let mut s = status.lock().expect("status lock");
        let mut replies = Vec::new();
        let mut failed = None;
        for packet in decoder.by_ref().flatten() {
            match self.link.open(packet) {
                Ok(Opened { frame, reply }) => {
                    replies.extend(reply);
                    match frame {
                        Some(Frame::Hello(h)) => self.hello = Some(h),
                        Some(Frame::Telemetry(t)) => {
                            if let (false, Some(h)) = (self.ready, &self.hello) {
                                // A robot that rebooted counts from zero where it stands.
                                let here = s.odometry.as_ref().map_or(self.start_m, |o| o.position_m);
                                s.odometry = Some(Odometry::new(h, here, self.params.speed_window_frames, self.params.settled_speed_frames));
                                s.connected = true;
                                self.ready = true;
                            }
                            if let Some(o) = s.odometry.as_mut().filter(|_| self.ready) {
                                o.update(&t);
                                s.telemetry_at = Some(Instant::now());
                            }
                        }
                        // PC-to-robot kinds coming back: counted only.
                        _ => {}
                    }
                }
                // The handshake itself failing ends the connection with the reason.
                Err(e @ (LinkError::WrongVersion { .. } | LinkError::BadTag { kind: "HELLO" })) => failed = Some(handshake_failure(&e, self.security)),
                // Refused frames mid-session: counted, never acted on.
                Err(_) => {}
            }
        }
        s.decode = decoder.counters;
        s.link = self.link.counters;
        failed.map_or(Ok(replies), Err)
    }
}

/// What a failed handshake means for the user, in the parameters' terms.
fn handshake_failure(e: &LinkError, security: &Security) -> String {
    match (e, security) {
        (LinkError::WrongVersion { got: 1, .. }, _) => {
            "the robot speaks the unauthenticated link version 1, and link.key_files ask for version 2 (version 1 only with link.allow_version_1: true and no key files)".into()
        }
        (LinkError::WrongVersion { .. }, _) => "the robot speaks the authenticated link version 2: give its key in link.key_files".into(),
        _ => format!("{e}: the robot's key is not the one in link.key_files"),
    }
}

/// Keeps robot `address` connected, with doubling backoff after each failure.
async fn connection_task(address: String, status: Shared, start_m: f64, params: BridgeParams, security: Security, mut commands: mpsc::Receiver<Frame>) {
    let r = &params.reconnect;
    let mut backoff = Duration::from_secs_f64(r.initial_backoff_s);
    loop {
        match tokio::time::timeout(Duration::from_secs_f64(r.connect_timeout_s), TcpStream::connect(&address)).await {
            Ok(Ok(stream)) => {
                status.lock().expect("status lock").connections += 1;
                backoff = Duration::from_secs_f64(r.initial_backoff_s);
                let reason = run_connection(stream, &status, start_m, &params, &security, &mut commands).await;
                let mut s = status.lock().expect("status lock");
                s.connected = false;
                s.last_error = reason;
            }
            Ok(Err(e)) => status.lock().expect("status lock").last_error = format!("connect: {e}"),
            Err(_) => status.lock().expect("status lock").last_error = "connect: timed out".into(),
        }
        // Commands queued while down are stale by the time a link is back.
        while commands.try_recv().is_ok() {}
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs_f64(r.max_backoff_s));
    }
}

struct Robot {
    status: Shared,
    commands: mpsc::Sender<Frame>,
}

impl Robot {
    fn send(&self, frame: Frame) {
        if self.commands.try_send(frame).is_err() {
            self.status.lock().expect("status lock").dropped_commands += 1;
        }
    }
}

/// The part of a period within which the step's command is decided; the rest is for
/// sending the duties.
const DECIDE_WITHIN: f64 = 0.9;

/// What `--help` says the node does.
const ABOUT: &str = "drives Pololu Zumo 32U4 robots over TCP as the platoon's plant. Publishes platoon/state (from the\nrobots' odometry) and platoon/reference in real time; sends platoon/physics_command plus\nplatoon/residual to the robots' motors; reports the links on /diagnostics.";

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().collect();
    let (args, set, params) = NodeArgs::load::<BridgeParams>("robot_bridge_node", ABOUT, &argv)?;
    params.validate().map_err(|e| set.blame(Some(&e.key), &e))?;
    let securities = params.link_securities().map_err(|e| match &e {
        LinkSetupError::Range(r) => set.blame(Some(&r.key), r),
        LinkSetupError::Key { .. } => set.blame(Some("link.key_files"), &e),
    })?;
    let scenario = params.scenario().context("the robots' reference")?;
    let mut core = BridgeCore::new(&params).map_err(|e| set.blame(Some(&e.key), &e))?;
    let steps = params.steps() as u64;
    let mut node = RosNode::start(args, set, &params)?;
    let state_pub = node.publisher::<PlatoonState>("platoon/state", TopicKind::Data)?;
    let reference_pub = node.publisher::<PlatoonReference>("platoon/reference", TopicKind::Data)?;
    let diag = node.publisher::<DiagnosticArray>("/diagnostics", TopicKind::Diagnostics)?;
    let commands = node.subscription::<PlatoonCommand>("platoon/physics_command", TopicKind::Data)?;
    let residuals = node.subscription::<ResidualCorrection>("platoon/residual", TopicKind::Data)?;
    let name = node.args.fully_qualified_name();
    node.announce_sources(&["platoon/physics_command", "platoon/residual"]);

    let robots: Vec<Robot> = params
        .robot_addresses
        .iter()
        .zip(&params.robot_start_m)
        .zip(securities)
        .map(|((address, &start), security)| {
            let status = Shared::default();
            let (tx, rx) = mpsc::channel(COMMAND_QUEUE);
            tokio::spawn(connection_task(address.clone(), status.clone(), start, params.clone(), security, rx));
            Robot { status, commands: tx }
        })
        .collect();
    node.log(LogLevel::Info, &format!("{} robots, {steps} steps of {} s ({} laps)", robots.len(), params.control_period_s, params.reference.laps));

    // Every robot connected and the controllers listening before the first step.
    let deadline = Instant::now() + Duration::from_secs_f64(params.timing.startup_timeout_s);
    loop {
        let connected = robots.iter().filter(|r| r.status.lock().expect("status lock").connected).count();
        let peers = Peers {
            state_subscribers: state_pub.get_subscription_count(&node.node),
            command_publishers: commands.get_publisher_count(&node.node),
            residual_publishers: residuals.get_publisher_count(&node.node),
        };
        if connected == robots.len() && peers_ready(&params.timing, &params.residual, &peers) {
            break;
        }
        if Instant::now() >= deadline {
            let errors: Vec<String> = robots.iter().map(|r| r.status.lock().expect("status lock").last_error.clone()).filter(|e| !e.is_empty()).collect();
            bail!(
                "startup: {connected} of {} robots connected ({}), {}",
                robots.len(),
                errors.join("; "),
                startup_failure(&params.timing, &params.residual, &peers)
            );
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let period = Duration::from_secs_f64(params.control_period_s);
    let mut command_stream = std::pin::pin!(commands.async_stream());
    let mut residual_stream = std::pin::pin!(residuals.async_stream());
    let (mut commands_from, mut residuals_from) = (WriterPin::new("platoon/physics_command"), WriterPin::new("platoon/residual"));
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut arbiter = StepArbiter::new(params.timing.clone(), params.residual.clone(), robots.len(), params.control_period_s)?;
    let mut stale_states = 0u64;
    let mut seq = 0u32;
    let stale_after = Duration::from_secs_f64(params.stale_after_s);
    let motor_command = |seq: u32, duty: i16| Frame::Command(Command { seq, mode: MotorMode::Duty, left: duty, right: duty, watchdog_ms: params.watchdog_ms });
    let origin = Instant::now();
    let now_s = || origin.elapsed().as_secs_f64();
    // Each robot from its latest telemetry, stale where that is older than stale_after_s,
    // and how old that telemetry is [s].
    let observe = |core: &BridgeCore, stamp: &Time| {
        let statuses: Vec<_> = robots.iter().map(|r| r.status.lock().expect("status lock")).collect();
        let views: Vec<(Option<&Odometry>, bool)> =
            statuses.iter().map(|s| (s.odometry.as_ref(), s.connected && s.telemetry_at.is_some_and(|t| t.elapsed() <= stale_after))).collect();
        let ages_s: Vec<f64> = statuses.iter().map(|s| s.telemetry_at.map_or(0.0, |t| t.elapsed().as_secs_f64())).collect();
        (core.vehicles(&views, stamp), ages_s)
    };
    // The robots are driven until the last step, or until the node's DDS ends.
    let drive = async {
        for k in 0..steps {
            ticker.tick().await;
            let stamp = node.now();
            let (vehicles, _) = observe(&core, &stamp);
            let header = Header { stamp, frame_id: "ring".into() };
            stale_states += vehicles.iter().filter(|v| v.stale).count() as u64;
            let speeds: Vec<f64> = vehicles.iter().map(|v| v.speed_mps).collect();
            let (reference, state) = (scenario.reference(k, params.reference.preview_steps, header.clone()), PlatoonState { header, step: k, vehicles });
            let publish = || async {
                node.publish_reliably(&reference_pub, "platoon/reference", reference.clone()).await?;
                node.publish_reliably(&state_pub, "platoon/state", state.clone()).await
            };
            publish().await?;
            if k == 0 {
                node.peers().cleared_resending(publish).await?;
            }

            // The command of this step, until the next period begins (with a tenth of it to
            // send the duties).
            let started = now_s();
            arbiter.begin(k, started, started + DECIDE_WITHIN * params.control_period_s);
            let applied = loop {
                match arbiter.poll(now_s(), &speeds) {
                    Decision::Wait { until_s } => {
                        let until = origin + Duration::from_secs_f64(until_s);
                        tokio::select! {
                            Some(msg) = command_stream.next() => match msg {
                                Ok((_, info)) if !commands_from.admit(&node, &info) => arbiter.counters.foreign_messages += 1,
                                Ok((c, _)) => if let Err(e) = arbiter.offer_command(c, now_s()) {
                                    node.log(LogLevel::Warn, &e.to_string());
                                },
                                Err(_) => arbiter.undecodable_command(),
                            },
                            Some(msg) = residual_stream.next() => match msg {
                                Ok((_, info)) if !residuals_from.admit(&node, &info) => arbiter.counters.foreign_messages += 1,
                                Ok((r, _)) => if let Err(e) = arbiter.offer_residual(r.step, r.residual_mps) {
                                    node.log(LogLevel::Warn, &e.to_string());
                                },
                                Err(_) => arbiter.undecodable_residual(),
                            },
                            _ = tokio::time::sleep_until(until.into()) => {}
                        }
                    }
                    Decision::Apply(a) => break a,
                    // Real time neither resends nor gives up (the parameters refuse lockstep).
                    Decision::Resend | Decision::GiveUp(_) => bail!("step {k}: the arbiter asked to resend or give up, which it never does in real time"),
                }
            };
            seq = seq.wrapping_add(1);
            let braked = core.safety_interventions();
            // The braking rule on the robots as they are now, the commands holding until the
            // next step's are sent at the latest.
            let (now, ages) = observe(&core, &node.now());
            let timing = CommandTiming {
                telemetry_age_s: &ages,
                period_s: started + (1.0 + DECIDE_WITHIN) * params.control_period_s - now_s(),
                link_delay_s: params.safety_link_delay_s,
            };
            let speeds = core.apply(&now, &applied.physics_mps, applied.residual_mps.as_deref(), timing);
            for (robot, &speed) in robots.iter().zip(speeds) {
                robot.send(motor_command(seq, duty(&params.motor, speed)));
            }
            if braked == 0 && core.safety_interventions() > 0 {
                let p = core.safety();
                node.log(
                    LogLevel::Warn,
                    &format!(
                        "step {k}: a command would have closed a gap below {} m: the bridge braked (up to {} m/s^2); every such step is counted as safety_braking",
                        p.gap_min_m, p.max_decel_mps2
                    ),
                );
            }
            let notices = arbiter.take_notices();
            for n in &notices {
                node.log(if n.warning { LogLevel::Warn } else { LogLevel::Info }, &format!("step {}: {}", n.step, n.text));
            }
            if !notices.is_empty() || k % 25 == 0 || k + 1 == steps {
                diag.async_publish(status(&name, node.now(), &robots, &arbiter.counters, stale_states, core.safety_interventions())).await.ok();
            }
        }
        anyhow::Ok(())
    };
    tokio::select! {
        driven = drive => driven?,
        e = node.dds_lost() => return Err(e),
    }
    // The run is over: stop every robot.
    seq = seq.wrapping_add(1);
    robots.iter().for_each(|r| r.send(motor_command(seq, 0)));
    tokio::time::sleep(period).await;
    diag.async_publish(status(&name, node.now(), &robots, &arbiter.counters, stale_states, core.safety_interventions())).await.ok();
    let counters: Vec<String> = arbiter.counters.values().iter().map(|(k, v)| format!("{k} {v}")).collect();
    node.log(
        LogLevel::Info,
        &format!("run complete: {steps} steps; {}, stale_states {stale_states}, safety_braking {}", counters.join(", "), core.safety_interventions()),
    );
    tokio::time::sleep(Duration::from_secs_f64(params.timing.linger_s)).await;
    if arbiter.counters.commands_applied == 0 {
        bail!("no command was applied in {steps} steps: is platoon_mpc_node running?");
    }
    Ok(())
}

fn status(name: &str, stamp: platoon_msgs::Time, robots: &[Robot], c: &StepCounters, stale_states: u64, safety_braking: u64) -> DiagnosticArray {
    let mut values: Vec<(String, String)> = c.values().into_iter().map(|(k, v)| (k.to_owned(), v)).collect();
    values.push(("stale_states".into(), stale_states.to_string()));
    values.push(("safety_braking".into(), safety_braking.to_string()));
    let mut down = Vec::new();
    for (i, r) in robots.iter().enumerate() {
        let s = r.status.lock().expect("status lock");
        let id = i + 1;
        if !s.connected {
            down.push(id.to_string());
        }
        values.push((format!("robot{id}.connected"), s.connected.to_string()));
        values.push((format!("robot{id}.connections"), s.connections.to_string()));
        values.push((format!("robot{id}.dropped_commands"), s.dropped_commands.to_string()));
        values.push((format!("robot{id}.frames"), s.decode.frames.to_string()));
        values.push((
            format!("robot{id}.bad_frames"),
            (s.decode.bad_checksum + s.decode.bad_length + s.decode.bad_field + s.decode.oversized + s.decode.unknown_kind + s.decode.unknown_version)
                .to_string(),
        ));
        values.push((format!("robot{id}.authenticated_frames"), s.link.authenticated.to_string()));
        values.push((format!("robot{id}.refused_frames"), s.link.refused().to_string()));
        values.push((format!("robot{id}.last_error"), s.last_error.clone()));
    }
    let (level, message) = if down.is_empty() {
        (DiagnosticStatus::LEVEL_OK, format!("{} robots connected", robots.len()))
    } else {
        (DiagnosticStatus::LEVEL_WARN, format!("robots {} disconnected (stale in the state)", down.join(", ")))
    };
    let values: Vec<(&str, String)> = values.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
    diagnostics::status(name, stamp, level, message, &values)
}
