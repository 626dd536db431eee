//! `robot_bridge_node`: the platoon's plant is a set of Zumo robots on a ring. Every control
//! period it publishes the platoon state (odometry from each robot's telemetry, the IR gap,
//! stale flags) and the reference, takes the physics command (plus the residual when
//! enabled) of that step, turns each speed into a motor duty with equation (29) and sends
//! it. Each robot has its own connection task, so a slow or lost robot never holds up the
//! others; a lost robot is reconnected with backoff and marked stale meanwhile.
//! Run as `robot_bridge_node --ros-args --params-file FILE`.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use futures::StreamExt;
use node_runtime::node::LogLevel;
use node_runtime::{diagnostics, NodeArgs, RosNode, TopicKind};
use platoon_msgs::{DiagnosticArray, DiagnosticStatus, Header, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection};
use platoon_plant::robots::bridge::{duty, sound_speeds, BridgeCore, BridgeParams, Odometry};
use platoon_plant::robots::protocol::{Command, DecodeCounters, Decoder, Frame, MotorMode};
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
    /// Commands not sent because the link was busy or down.
    dropped_commands: u64,
}

type Shared = Arc<Mutex<RobotStatus>>;

/// Commands queued per robot before newer ones are dropped: a slow link must not build a
/// backlog of stale commands.
const COMMAND_QUEUE: usize = 4;

/// Serves one connection until it fails; the reason is returned.
async fn run_connection(stream: TcpStream, status: &Shared, start_m: f64, params: &BridgeParams, commands: &mut mpsc::Receiver<Frame>) -> String {
    stream.set_nodelay(true).ok();
    let (mut rx, mut tx) = stream.into_split();
    let mut decoder = Decoder::default();
    let mut buf = [0u8; 1024];
    let reason = loop {
        tokio::select! {
            n = rx.read(&mut buf) => match n {
                Ok(0) => break "the robot closed the connection".to_owned(),
                Err(e) => break e.to_string(),
                Ok(n) => {
                    decoder.push(&buf[..n]);
                    let mut s = status.lock().expect("status lock");
                    while let Some(frame) = decoder.next() {
                        match frame {
                            Ok(Frame::Hello(h)) => {
                                // A robot that rebooted counts from zero where it stands.
                                let here = s.odometry.as_ref().map_or(start_m, |o| o.position_m);
                                s.odometry = Some(Odometry::new(&h, here, params.speed_window_frames, params.settled_speed_frames));
                                s.connected = true;
                            }
                            Ok(Frame::Telemetry(t)) => {
                                if let Some(o) = s.odometry.as_mut() {
                                    o.update(&t);
                                    s.telemetry_at = Some(Instant::now());
                                }
                            }
                            // PC-to-robot kinds coming back, and bad input: counted only.
                            Ok(_) | Err(_) => {}
                        }
                    }
                    s.decode = decoder.counters;
                }
            },
            Some(frame) = commands.recv() => {
                if let Err(e) = tx.write_all(&frame.encode()).await {
                    break e.to_string();
                }
            }
        }
    };
    reason
}

/// Keeps robot `address` connected, with doubling backoff after each failure.
async fn connection_task(address: String, status: Shared, start_m: f64, params: BridgeParams, mut commands: mpsc::Receiver<Frame>) {
    let r = &params.reconnect;
    let mut backoff = Duration::from_secs_f64(r.initial_backoff_s);
    loop {
        match tokio::time::timeout(Duration::from_secs_f64(r.connect_timeout_s), TcpStream::connect(&address)).await {
            Ok(Ok(stream)) => {
                status.lock().expect("status lock").connections += 1;
                backoff = Duration::from_secs_f64(r.initial_backoff_s);
                let reason = run_connection(stream, &status, start_m, &params, &mut commands).await;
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

#[derive(Debug, Default)]
struct Counters {
    commands_applied: u64,
    periods_without_command: u64,
    residuals_missing: u64,
    holds: u64,
    stops: u64,
    stale_states: u64,
    commands_rejected: u64,
    residuals_rejected: u64,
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

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().collect();
    let (args, set, params) = NodeArgs::load::<BridgeParams>("robot_bridge_node", &argv)?;
    params.validate().map_err(|e| set.blame(Some(&e.key), &e))?;
    let scenario = params.scenario().context("the robots' reference")?;
    let steps = params.steps() as u64;
    let mut node = RosNode::start(args, set, &params)?;
    let state_pub = node.publisher::<PlatoonState>("platoon/state", TopicKind::Data)?;
    let reference_pub = node.publisher::<PlatoonReference>("platoon/reference", TopicKind::Data)?;
    let diag = node.publisher::<DiagnosticArray>("/diagnostics", TopicKind::Diagnostics)?;
    let commands = node.subscription::<PlatoonCommand>("platoon/physics_command", TopicKind::Data)?;
    let residuals = node.subscription::<ResidualCorrection>("platoon/residual", TopicKind::Data)?;
    let name = node.args.fully_qualified_name();

    let robots: Vec<Robot> = params
        .robot_addresses
        .iter()
        .zip(&params.robot_start_m)
        .map(|(address, &start)| {
            let status = Shared::default();
            let (tx, rx) = mpsc::channel(COMMAND_QUEUE);
            tokio::spawn(connection_task(address.clone(), status.clone(), start, params.clone(), rx));
            Robot { status, commands: tx }
        })
        .collect();
    node.log(LogLevel::Info, &format!("{} robots, {steps} steps of {} s ({} laps)", robots.len(), params.control_period_s, params.reference.laps));

    // Every robot connected and the controllers listening before the first step.
    let deadline = Instant::now() + Duration::from_secs_f64(params.startup_timeout_s);
    loop {
        let connected = robots.iter().filter(|r| r.status.lock().expect("status lock").odometry.is_some()).count();
        let subscribers = state_pub.get_subscription_count(&node.node);
        let publishers = commands.get_publisher_count(&node.node);
        let residual_ok = !params.residual_enabled || residuals.get_publisher_count(&node.node) > 0;
        let wanted = params.wait_for_subscribers as usize;
        if connected == robots.len() && subscribers >= wanted && (wanted == 0 || (publishers > 0 && residual_ok)) {
            break;
        }
        if Instant::now() >= deadline {
            let errors: Vec<String> = robots.iter().map(|r| r.status.lock().expect("status lock").last_error.clone()).filter(|e| !e.is_empty()).collect();
            bail!(
                "startup: {connected} of {} robots connected ({}), {subscribers} of {wanted} state subscribers, {publishers} command publishers after {} s (startup_timeout_s)",
                robots.len(),
                errors.join("; "),
                params.startup_timeout_s
            );
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let period = Duration::from_secs_f64(params.control_period_s);
    let mut command_stream = std::pin::pin!(commands.async_stream());
    let mut residual_stream = std::pin::pin!(residuals.async_stream());
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut counters = Counters::default();
    let mut core = BridgeCore::new(&params.robot_start_m);
    let mut last_command_at = Instant::now();
    let mut seq = 0u32;
    let stale_after = Duration::from_secs_f64(params.stale_after_s);
    let motor_command = |seq: u32, duty: i16| Frame::Command(Command { seq, mode: MotorMode::Duty, left: duty, right: duty, watchdog_ms: params.watchdog_ms });
    for k in 0..steps {
        ticker.tick().await;
        let stamp = node.now();
        let header = Header { stamp, frame_id: "ring".into() };
        let statuses: Vec<_> = robots.iter().map(|r| r.status.lock().expect("status lock")).collect();
        let views: Vec<(Option<&Odometry>, bool)> =
            statuses.iter().map(|s| (s.odometry.as_ref(), s.connected && s.telemetry_at.is_some_and(|t| t.elapsed() <= stale_after))).collect();
        let vehicles = core.vehicles(&views);
        drop(statuses);
        counters.stale_states += vehicles.iter().filter(|v| v.stale).count() as u64;
        reference_pub.async_publish(scenario.reference(k, params.reference.preview_steps, header.clone())).await.map_err(|e| anyhow::anyhow!("reference: {e:?}"))?;
        state_pub.async_publish(PlatoonState { header, step: k, vehicles }).await.map_err(|e| anyhow::anyhow!("state: {e:?}"))?;

        // The command of this step, until the next period begins.
        let deadline = tokio::time::Instant::now() + period.mul_f64(0.9);
        let mut physics: Option<Vec<f64>> = None;
        let mut residual: Option<Vec<f64>> = None;
        loop {
            let have_all = physics.is_some() && (!params.residual_enabled || residual.is_some());
            if have_all {
                break;
            }
            // Without a residual by its timeout, the physics command goes alone.
            let wait_until = if physics.is_some() { deadline.min(tokio::time::Instant::now() + Duration::from_secs_f64(params.residual_timeout_s)) } else { deadline };
            tokio::select! {
                Some(Ok((c, _))) = command_stream.next() => if c.step == k {
                    if sound_speeds(&c.speed_command_mps, robots.len()) { physics = Some(c.speed_command_mps) } else { counters.commands_rejected += 1 }
                },
                Some(Ok((r, _))) = residual_stream.next() => if r.step == k {
                    if sound_speeds(&r.residual_mps, robots.len()) { residual = Some(r.residual_mps) } else { counters.residuals_rejected += 1 }
                },
                _ = tokio::time::sleep_until(wait_until) => break,
            }
        }
        match physics {
            Some(p) => {
                if params.residual_enabled && residual.is_none() {
                    counters.residuals_missing += 1;
                }
                seq = seq.wrapping_add(1);
                let speeds = core.apply(&p, residual.as_deref().filter(|_| params.residual_enabled));
                for (robot, &speed) in robots.iter().zip(speeds) {
                    robot.send(motor_command(seq, duty(&params.motor, speed)));
                }
                counters.commands_applied += 1;
                last_command_at = Instant::now();
            }
            None => {
                counters.periods_without_command += 1;
                seq = seq.wrapping_add(1);
                if last_command_at.elapsed().as_secs_f64() <= params.command_hold_s {
                    // Hold the last command: feed the watchdogs.
                    counters.holds += 1;
                    robots.iter().for_each(|r| r.send(Frame::Heartbeat { seq }));
                } else {
                    counters.stops += 1;
                    core.stop();
                    robots.iter().for_each(|r| r.send(motor_command(seq, 0)));
                }
            }
        }
        if k % 25 == 0 || k + 1 == steps {
            diag.async_publish(status(&name, node.now(), &robots, &counters)).await.ok();
        }
    }
    // The run is over: stop every robot.
    seq = seq.wrapping_add(1);
    robots.iter().for_each(|r| r.send(motor_command(seq, 0)));
    tokio::time::sleep(period).await;
    diag.async_publish(status(&name, node.now(), &robots, &counters)).await.ok();
    node.log(LogLevel::Info, &format!("run complete: {steps} steps; {counters:?}"));
    if counters.commands_applied == 0 {
        bail!("no command was applied in {steps} steps: is platoon_mpc_node running?");
    }
    Ok(())
}

fn status(name: &str, stamp: platoon_msgs::Time, robots: &[Robot], c: &Counters) -> DiagnosticArray {
    let mut values: Vec<(String, String)> = vec![
        ("commands_applied".into(), c.commands_applied.to_string()),
        ("periods_without_command".into(), c.periods_without_command.to_string()),
        ("residuals_missing".into(), c.residuals_missing.to_string()),
        ("holds".into(), c.holds.to_string()),
        ("stops".into(), c.stops.to_string()),
        ("stale_states".into(), c.stale_states.to_string()),
        ("commands_rejected".into(), c.commands_rejected.to_string()),
        ("residuals_rejected".into(), c.residuals_rejected.to_string()),
    ];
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
        values.push((format!("robot{id}.bad_frames"), (s.decode.bad_checksum + s.decode.bad_length + s.decode.bad_field + s.decode.oversized + s.decode.unknown_kind + s.decode.unknown_version).to_string()));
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
