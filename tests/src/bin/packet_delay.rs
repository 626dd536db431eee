//! Holds every packet that netfilter queues to NFQUEUE 0 for a fixed delay, then lets it
//! through: delay for the tests, in a network namespace of their own, on a kernel without
//! netem. Written here because no packaged tool does it (`tc netem` is the usual one).
//!
//!     packet_delay DELAY_MS    (with `iptables -A INPUT -i lo -p udp -j NFQUEUE --queue-num 0`)

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use nfq::{Queue, Verdict};

const USAGE: &str = "Usage: packet_delay DELAY_MS

Holds every packet netfilter queues to NFQUEUE 0 for DELAY_MS milliseconds, then lets it
through (with `iptables -A INPUT -i lo -p udp -j NFQUEUE --queue-num 0`, in a network
namespace of its own). Needs CAP_NET_ADMIN.";

fn main() -> std::io::Result<()> {
    let arg = std::env::args().nth(1).unwrap_or_default();
    if arg == "--help" || arg == "-h" {
        println!("{USAGE}");
        return Ok(());
    }
    let Ok(delay_ms) = arg.parse::<u64>() else {
        eprintln!("packet_delay: `{arg}` is not a delay in whole milliseconds\n\n{USAGE}");
        std::process::exit(2);
    };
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
