//! `zumo_emulator [CONFIG.yaml]`: serves emulated Zumo 32U4 robots over TCP, one port per
//! robot on the configured address (loopback by default), speaking PROTOCOL.md. The physics
//! advances in real time; each robot sends HELLO on connection and TELEMETRY every period,
//! and runs the firmware watchdog. Ctrl-C or SIGTERM stops it with its counters printed.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context as _;
use clap::Parser;
use node_runtime::log::LogLevel;
use param_schema::docs::NodeParams;
use platoon_plant::robots::emulator::{Emulator, EmulatorConfig};
use platoon_plant::robots::protocol::{status, DecodeCounters, Decoder, Frame};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

type Shared = Arc<Mutex<Emulator>>;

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

/// Serves one PC connection to robot `id` until it closes.
async fn serve(emulator: Shared, id: u8, stream: TcpStream, period: Duration, totals: Arc<Mutex<DecodeCounters>>) -> anyhow::Result<()> {
    stream.set_nodelay(true)?;
    let (mut rx, mut tx) = stream.into_split();
    let hello = emulator.lock().expect("emulator lock").hello(id);
    tx.write_all(&Frame::Hello(hello).encode()).await?;
    emulator.lock().expect("emulator lock").set_connected(id, true);
    let mut decoder = Decoder::default();
    let mut buf = [0u8; 512];
    let mut ticker = tokio::time::interval(period);
    let mut watchdog_reported = false;
    let result = loop {
        tokio::select! {
            n = rx.read(&mut buf) => {
                let n = match n { Ok(0) => break Ok(()), Ok(n) => n, Err(e) => break Err(e.into()) };
                decoder.push(&buf[..n]);
                for frame in decoder.by_ref() {
                    let mut e = emulator.lock().expect("emulator lock");
                    match frame {
                        Ok(Frame::Command(c)) => e.command(id, c),
                        Ok(Frame::Heartbeat { .. }) => e.heartbeat(id),
                        // Robot-to-PC kinds coming the wrong way, and bad input: counted, ignored.
                        Ok(_) | Err(_) => {}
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
                    if let Err(e) = tx.write_all(&Frame::Telemetry(t).encode()).await {
                        break Err(e.into());
                    }
                }
            }
        }
    };
    decoder.finish();
    emulator.lock().expect("emulator lock").set_connected(id, false);
    let c = decoder.counters;
    *totals.lock().expect("counter lock") += c;
    log(LogLevel::Info, &format!("robot {id}: connection closed; {c}"));
    result
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let config = cli.config.as_deref().map_or_else(|| Ok(EmulatorConfig::default()), EmulatorConfig::load)?;
    let source = cli.config.as_ref().map_or_else(|| "the default configuration".into(), |p| p.display().to_string());
    let emulator = Emulator::new(config.clone()).map_err(|e| anyhow::anyhow!("{source}: {e}"))?;
    let shared: Shared = Arc::new(Mutex::new(emulator));
    let totals = Arc::new(Mutex::new(DecodeCounters::default()));
    let period = Duration::from_secs_f64(config.telemetry_period_s);
    for robot in &config.robots {
        let address = format!("{}:{}", config.listen_address, robot.port);
        let listener = TcpListener::bind(&address).await.with_context(|| format!("robot {}: cannot listen on {address}", robot.id))?;
        // Port 0 takes a free port; the line below says which.
        log(LogLevel::Info, &format!("robot {} listening on {}", robot.id, listener.local_addr()?));
        let (shared, totals, id) = (shared.clone(), totals.clone(), robot.id);
        tokio::spawn(async move {
            // One PC at a time, as the ESP8266 serves it; a newer connection takes over, so
            // that a client gone silent (or a PC that reconnects) does not hold the robot.
            let mut served: Option<(std::net::SocketAddr, tokio::task::JoinHandle<()>)> = None;
            while let Ok((stream, peer)) = listener.accept().await {
                if let Some((old, task)) = served.take().filter(|(_, task)| !task.is_finished()) {
                    task.abort();
                    shared.lock().expect("emulator lock").set_connected(id, false);
                    log(LogLevel::Info, &format!("robot {id}: connection from {peer} takes over from {old}, which is closed"));
                } else {
                    log(LogLevel::Info, &format!("robot {id}: connection from {peer}"));
                }
                let (shared, totals) = (shared.clone(), totals.clone());
                let task = tokio::spawn(async move {
                    if let Err(e) = serve(shared, id, stream, period, totals).await {
                        log(LogLevel::Error, &format!("robot {id}: {e}"));
                    }
                });
                served = Some((peer, task));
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
    log(LogLevel::Info, &format!("stopped after {:.3} s; input {}", shared.lock().expect("emulator lock").time_s(), totals.lock().expect("counter lock")));
    Ok(())
}
