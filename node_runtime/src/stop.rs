//! SIGINT and SIGTERM as one awaitable, for loops that must end on either.

use tokio::signal::unix::{signal, Signal, SignalKind};

/// Listens from its creation on, so a signal that arrives while the loop is busy is not
/// missed (a `ctrl_c()` future made afresh on each turn of a loop could miss it).
pub struct StopSignals {
    interrupt: Signal,
    terminate: Signal,
}

impl StopSignals {
    pub fn new() -> std::io::Result<Self> {
        Ok(Self { interrupt: signal(SignalKind::interrupt())?, terminate: signal(SignalKind::terminate())? })
    }

    /// The next SIGINT or SIGTERM.
    pub async fn recv(&mut self) {
        tokio::select! {
            _ = self.interrupt.recv() => {}
            _ = self.terminate.recv() => {}
        }
    }
}
