//! Whether a participant's DDS threads still run.
//!
//! RustDDS 0.15 runs each participant on two threads of its own (the event loop and
//! discovery) and ends either for good at the first error of its poll. On Linux
//! `epoll_wait` fails with EINTR when the process is stopped by a signal and resumed
//! (`kill -STOP`, a debugger, job control), even without a signal handler (signal(7)), so a
//! node paused for a moment keeps running with its DDS gone: nothing it writes goes out and
//! nothing comes in. RustDDS offers no way to see this, so the threads are watched here by
//! their names in `/proc/self/task`, and the node is told (see [`DdsHealth::lost`]).

use std::path::Path;
use std::time::Duration;

/// Thread names RustDDS gives a participant's threads, as the kernel keeps them (15 bytes).
const RUSTDDS_THREADS: [&str; 2] = ["RustDDS Partici", "RustDDS discove"];

/// How often the threads are looked at.
const PERIOD: Duration = Duration::from_millis(200);

/// Why a node's DDS ended, as a node logs it.
pub const LOST: &str = "the DDS threads of this node have ended (RustDDS ends them when its poll is interrupted, as after the process was \
                        stopped and resumed): nothing can be sent or received any more";

/// The ids of this process's threads whose name is one of `names`.
fn threads_named(names: &[&str]) -> Vec<String> {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else { return Vec::new() };
    dir.filter_map(Result::ok)
        .filter(|t| std::fs::read_to_string(t.path().join("comm")).is_ok_and(|c| names.iter().any(|n| c.trim_end() == *n)))
        .filter_map(|t| t.file_name().into_string().ok())
        .collect()
}

/// The RustDDS threads of this process now: taken before a participant is built, so that
/// [`DdsHealth::watch_new`] watches that participant's threads alone.
pub fn dds_threads() -> Vec<String> {
    threads_named(&RUSTDDS_THREADS)
}

/// A watch over the DDS threads of one participant.
#[derive(Clone)]
pub struct DdsHealth {
    lost: tokio::sync::watch::Receiver<bool>,
}

impl DdsHealth {
    /// Watches the RustDDS threads that this process has now and did not have `before`:
    /// those of the participant built in between. Where there are none to watch (no
    /// `/proc`), the watch never fires.
    pub fn watch_new(before: &[String]) -> Self {
        let threads: Vec<String> = dds_threads().into_iter().filter(|t| !before.contains(t)).collect();
        let (tx, lost) = tokio::sync::watch::channel(false);
        if !threads.is_empty() {
            // A thread of its own: a node's runtime may be busy in a step when it happens.
            std::thread::Builder::new()
                .name("dds watch".into())
                .spawn(move || loop {
                    std::thread::sleep(PERIOD);
                    if threads.iter().any(|t| !Path::new("/proc/self/task").join(t).exists()) {
                        tx.send_replace(true);
                        return;
                    }
                    if tx.is_closed() {
                        return;
                    }
                })
                .ok();
        }
        Self { lost }
    }

    /// Resolves once a watched thread has ended; pending for ever otherwise.
    pub async fn lost(&self) {
        let mut lost = self.lost.clone();
        if lost.wait_for(|l| *l).await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threads_are_found_by_name() {
        let (tx, rx) = std::sync::mpsc::channel::<()>();
        let (started_tx, started) = std::sync::mpsc::channel::<()>();
        // The thread names itself before it runs the closure.
        let t = std::thread::Builder::new()
            .name("RustDDS discovery thread".into())
            .spawn(move || {
                started_tx.send(()).unwrap();
                rx.recv().ok()
            })
            .unwrap();
        started.recv().unwrap();
        // The kernel keeps the first 15 bytes of the name. A listing of /proc/self/task can
        // miss a thread while others (the other tests') start and end: looked at again.
        assert!((0..20).any(|_| threads_named(&RUSTDDS_THREADS).len() == 1));
        tx.send(()).unwrap();
        t.join().unwrap();
        assert!(threads_named(&RUSTDDS_THREADS).is_empty());
    }
}
