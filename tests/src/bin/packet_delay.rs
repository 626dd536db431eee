//! Holds every packet that netfilter queues to NFQUEUE 0 for a fixed delay, then lets it
//! through: delay for the tests, in a network namespace of their own, on a kernel without
//! netem. Written here because no packaged tool does it (`tc netem` is the usual one).
//!
//!     packet_delay DELAY_MS    (with `iptables -A INPUT -i lo -p udp -j NFQUEUE --queue-num 0`)

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use nfq::{Queue, Verdict};

fn main() -> std::io::Result<()> {
    let delay_ms: u64 = std::env::args().nth(1).and_then(|a| a.parse().ok()).expect("usage: packet_delay DELAY_MS");
    let delay = Duration::from_millis(delay_ms);
    let mut queue = Queue::open()?;
    queue.bind(0)?;
    queue.set_queue_max_len(0, 65536)?;
    queue.set_nonblocking(true);
    // In arrival order, each with the time it may go.
    let mut held: VecDeque<(Instant, nfq::Message)> = VecDeque::new();
    loop {
        loop {
            match queue.recv() {
                Ok(mut msg) => {
                    msg.set_verdict(Verdict::Accept);
                    held.push_back((Instant::now() + delay, msg));
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) => return Err(e),
            }
        }
        let now = Instant::now();
        while held.front().is_some_and(|(due, _)| *due <= now) {
            let (_, msg) = held.pop_front().expect("a held packet");
            queue.verdict(msg)?;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}
