//! `zumo_emulator [CONFIG.yaml]`: serves emulated Zumo 32U4 robots over TCP, one port per
//! robot on the configured address (loopback by default), speaking PROTOCOL.md. The physics
//! advances in real time; each robot sends HELLO on connection and TELEMETRY every period,
//! and runs the firmware watchdog. A robot with a `key_file` speaks the authenticated
//! version 2 of the link, one without it version 1. Ctrl-C or SIGTERM stops it with its
//! counters printed.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context as _;
use clap::Parser;
use node_runtime::log::LogLevel;
use param_schema::docs::NodeParams;
use platoon_plant::robots::emulator::{Emulator, EmulatorConfig};
use platoon_plant::robots::link::{LinkCounters, LinkEnd, LinkKey, Security};
use platoon_plant::robots::protocol::{status, DecodeCounters, Decoder, Frame, VERSION_2};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Notify;

type Shared = Arc<Mutex<Emulator>>;

/// Handshakes under way per robot beyond which a new connection is closed at once (the
/// ESP8266's AT firmware serves at most five links).
const PENDING_MAX: usize = 4;

/// Longest wait for a version 2 PC's AUTH after the HELLO.
const AUTH_TIMEOUT: Duration = Duration::from_secs(1);

#[derive(Parser)]
#[command(
    name = "zumo_emulator",
    about = "Serves emulated Pololu Zumo 32U4 robots over TCP (one port per robot, PROTOCOL.md) in real time.",
    after_help = after_help()
)]
struct Cli {
    /// The emulator's configuration (YAML, the fields below); default: every field at its default.
    config: Option<PathBuf>,
}

fn after_help() -> String {
    format!("Configuration fields:\n{}", NodeParams::of::<EmulatorConfig>("zumo_emulator").help())
}

fn log(level: LogLevel, message: &str) {
    node_runtime::log::console(level, "zumo_emulator", message);
}

/// The connection that drives a robot, and how to make it let go.
struct Holder {
    peer: SocketAddr,
    connection: u64,
    release: Arc<Notify>,
}

/// One robot's port: how it speaks, who drives it, and the handshakes under way.
struct Port {
    id: u8,
    security: Security,
    holder: Mutex<Option<Holder>>,
    pending: AtomicUsize,
    totals: Mutex<(DecodeCounters, LinkCounters)>,
}

/// Serves one PC connection to the robot of `port` until it closes or is let go. A
/// version 1 robot is driven by the newest connection; a version 2 robot only by one that
/// authenticated, and never taken from one whose commands keep its watchdog fed.
async fn serve(emulator: Shared, port: Arc<Port>, stream: TcpStream, peer: SocketAddr, connection: u64, period: Duration) -> anyhow::Result<()> {
    let id = port.id;
    stream.set_nodelay(true)?;
    let (mut rx, mut tx) = stream.into_split();
    let hello = emulator.lock().expect("emulator lock").hello(id);
    let (mut link, hello) = LinkEnd::robot(port.security.clone(), hello);
    let mut decoder = Decoder::default();
    let mut buf = [0u8; 512];
    let handshake = async {
        tx.write_all(&hello).await?;
        while !link.authenticated() {
            let n = rx.read(&mut buf).await?;
            if n == 0 {
                anyhow::bail!("closed before it authenticated");
            }
            decoder.push(&buf[..n]);
            for packet in decoder.by_ref().flatten() {
                // Anything before a valid AUTH is refused and counted by the link.
                link.open(packet).ok();
            }
        }
        anyhow::Ok(())
    };
    let handshake = tokio::time::timeout(AUTH_TIMEOUT, handshake).await;
    port.pending.fetch_sub(1, Ordering::SeqCst);
    let release = Arc::new(Notify::new());
    let outcome = match handshake {
        Err(_) => Err(format!("no valid AUTH within {} s", AUTH_TIMEOUT.as_secs_f64())),
        Ok(Err(e)) => Err(e.to_string()),
        Ok(Ok(())) => {
            let mut holder = port.holder.lock().expect("holder lock");
            let mut e = emulator.lock().expect("emulator lock");
            match holder.take() {
                Some(h) if link.version() == VERSION_2 && e.fed(id) => {
                    let refused = format!("authenticated, but {} drives the robot (its commands keep coming)", h.peer);
                    *holder = Some(h);
                    Err(refused)
                }
                old => {
                    if let Some(h) = old {
                        h.release.notify_one();
                        e.set_connected(id, false);
                        log(LogLevel::Info, &format!("robot {id}: connection from {peer} takes over from {}, which is closed", h.peer));
                    } else {
                        log(LogLevel::Info, &format!("robot {id}: connection from {peer} (link version {})", link.version()));
                    }
                    e.set_connected(id, true);
                    *holder = Some(Holder { peer, connection, release: release.clone() });
                    Ok(())
                }
            }
        }
    };
    let result = match outcome {
        Err(reason) => {
            log(LogLevel::Warn, &format!("robot {id}: connection from {peer} closed: {reason}; {}", link.counters));
            Ok(())
        }
        Ok(()) => drive(&emulator, id, &mut link, &mut decoder, &mut rx, &mut tx, period, &release).await,
    };
    decoder.finish();
    {
        let mut holder = port.holder.lock().expect("holder lock");
        if holder.as_ref().is_some_and(|h| h.connection == connection) {
            *holder = None;
            emulator.lock().expect("emulator lock").set_connected(id, false);
            log(LogLevel::Info, &format!("robot {id}: connection from {peer} closed; {}; {}", decoder.counters, link.counters));
        }
    }
    let mut totals = port.totals.lock().expect("counter lock");
    totals.0 += decoder.counters;
    totals.1 += link.counters;
    result
}

/// Telemetry every `period` and the PC's commands, until the connection ends or `release`.
#[allow(clippy::too_many_arguments)]
async fn drive(
    emulator: &Shared,
    id: u8,
    link: &mut LinkEnd,
    decoder: &mut Decoder,
    rx: &mut OwnedReadHalf,
    tx: &mut OwnedWriteHalf,
    period: Duration,
    release: &Notify,
) -> anyhow::Result<()> {
    let mut buf = [0u8; 512];
    let mut ticker = tokio::time::interval(period);
    let mut watchdog_reported = false;
    loop {
        tokio::select! {
            n = rx.read(&mut buf) => {
                let n = n?;
                if n == 0 {
                    return Ok(());
                }
                decoder.push(&buf[..n]);
                for packet in decoder.by_ref().flatten() {
                    let mut e = emulator.lock().expect("emulator lock");
                    match link.open(packet).map(|o| o.frame) {
                        Ok(Some(Frame::Command(c))) => e.command(id, c),
                        Ok(Some(Frame::Heartbeat { .. })) => e.heartbeat(id),
                        // Robot-to-PC kinds coming the wrong way, and refused frames: counted, ignored.
                        _ => {}
                    }
                }
            }
            _ = ticker.tick() => {
                let t = emulator.lock().expect("emulator lock").telemetry(id);
                if let Some(t) = t {
                    let stopped = t.status & status::WATCHDOG_STOPPED != 0;
                    if stopped && !watchdog_reported {
                        log(LogLevel::Warn, &format!("robot {id}: no command for the watchdog time: motors stopped"));
                    }
                    watchdog_reported = stopped;
                    tx.write_all(&link.seal(&Frame::Telemetry(t))?).await?;
                }
            }
            _ = release.notified() => return Ok(()),
        }
    }
}

/// The link of each robot of `config`, its key read where it has one.
fn securities(config: &EmulatorConfig) -> anyhow::Result<Vec<Security>> {
    config
        .robots
        .iter()
        .map(|r| match &r.key_file {
            Some(file) => Ok(Security::Version2(LinkKey::load(file).with_context(|| format!("robot {}", r.id))?)),
            None => {
                log(LogLevel::Warn, &format!("robot {}: no key_file, so link version 1: whoever reaches its port can drive it", r.id));
                Ok(Security::Version1)
            }
        })
        .collect()
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let config = cli.config.as_deref().map_or_else(|| Ok(EmulatorConfig::default()), EmulatorConfig::load)?;
    let source = cli.config.as_ref().map_or_else(|| "the default configuration".into(), |p| p.display().to_string());
    let emulator = Emulator::new(config.clone()).map_err(|e| anyhow::anyhow!("{source}: {e}"))?;
    let securities = securities(&config).with_context(|| source.clone())?;
    let shared: Shared = Arc::new(Mutex::new(emulator));
    let period = Duration::from_secs_f64(config.telemetry_period_s);
    let mut ports = Vec::new();
    for (robot, security) in config.robots.iter().zip(securities) {
        let address = format!("{}:{}", config.listen_address, robot.port);
        let listener = TcpListener::bind(&address).await.with_context(|| format!("robot {}: cannot listen on {address}", robot.id))?;
        // Port 0 takes a free port; the line below says which.
        log(LogLevel::Info, &format!("robot {} listening on {}", robot.id, listener.local_addr()?));
        let port = Arc::new(Port { id: robot.id, security, holder: Mutex::new(None), pending: AtomicUsize::new(0), totals: Mutex::default() });
        ports.push(port.clone());
        let shared = shared.clone();
        tokio::spawn(async move {
            let mut connections = 0u64;
            while let Ok((stream, peer)) = listener.accept().await {
                if port.pending.fetch_add(1, Ordering::SeqCst) >= PENDING_MAX {
                    port.pending.fetch_sub(1, Ordering::SeqCst);
                    log(LogLevel::Warn, &format!("robot {}: {PENDING_MAX} connections are still in their handshake: {peer} closed at once", port.id));
                    continue;
                }
                connections += 1;
                let (shared, port) = (shared.clone(), port.clone());
                tokio::spawn(async move {
                    let id = port.id;
                    if let Err(e) = serve(shared, port, stream, peer, connections, period).await {
                        log(LogLevel::Error, &format!("robot {id}: {peer}: {e}"));
                    }
                });
            }
        });
    }
    // Real time: the physics catches up with the wall clock in fixed steps.
    let started = tokio::time::Instant::now();
    let mut physics = tokio::time::interval(Duration::from_millis(1));
    let mut stop = node_runtime::stop::StopSignals::new()?;
    loop {
        tokio::select! {
            _ = physics.tick() => {
                let mut e = shared.lock().expect("emulator lock");
                let behind = started.elapsed().as_secs_f64() - e.time_s();
                if behind > 0.0 {
                    e.advance(behind);
                }
            }
            _ = stop.recv() => break,
        }
    }
    let (mut frames, mut links) = (DecodeCounters::default(), LinkCounters::default());
    for p in &ports {
        let t = p.totals.lock().expect("counter lock");
        frames += t.0;
        links += t.1;
    }
    log(LogLevel::Info, &format!("stopped after {:.3} s; input {frames}; {links}", shared.lock().expect("emulator lock").time_s()));
    Ok(())
}
