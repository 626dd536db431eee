//! Which publisher of a topic a node takes messages from, so that a second run in the same
//! domain and namespace (or a node started by hand, or a bag played) cannot feed it: in a
//! run, the run's participants alone ([`crate::peers`]); started alone, the first publisher
//! heard ([`WriterPin`]).

use std::time::{Duration, Instant};

use ros2_client::{Gid, MessageInfo};

use crate::peers::Participant;
use crate::RosNode;

/// After this long without a message of the publisher taken, the next one heard takes over:
/// a node restarted after a fault publishes anew, under a new GID.
pub const TAKE_OVER_AFTER: Duration = Duration::from_secs(1);

/// For a node started alone, the first publisher heard on a topic is the node's; while it is
/// heard from within [`TAKE_OVER_AFTER`], messages of any other are refused, counted and
/// warned of (once per publisher). For a node of a run, a message is taken where its
/// publisher is a participant of the run, and refused (counted, warned of once per
/// publisher) where not.
#[derive(Debug)]
pub struct WriterPin {
    topic: &'static str,
    current: Option<(Gid, Instant)>,
    warned: Vec<Gid>,
    /// Messages refused.
    pub refused: u64,
}

/// What to do with a message.
#[derive(Debug, PartialEq, Eq)]
pub enum Admit {
    Take,
    /// Take it: its publisher replaces one silent for longer than [`TAKE_OVER_AFTER`].
    TakeOver(String),
    /// Refuse it, with a warning the first time its publisher is refused.
    Refuse(Option<String>),
}

impl WriterPin {
    pub fn new(topic: &'static str) -> Self {
        Self { topic, current: None, warned: Vec::new(), refused: 0 }
    }

    /// The verdict on a message of `writer` arriving at `now`.
    pub fn admit_at(&mut self, writer: Gid, now: Instant) -> Admit {
        match self.current {
            Some((gid, _)) if gid == writer => {
                self.current = Some((writer, now));
                Admit::Take
            }
            Some((_, last)) if now.duration_since(last) <= TAKE_OVER_AFTER => {
                self.refused += 1;
                if self.warned.contains(&writer) {
                    return Admit::Refuse(None);
                }
                self.warned.push(writer);
                Admit::Refuse(Some(format!(
                    "{}: a second publisher while the first publishes: its messages are refused (another run in this domain and namespace?)",
                    self.topic
                )))
            }
            previous => {
                self.current = Some((writer, now));
                match previous {
                    None => Admit::Take,
                    Some((_, last)) => Admit::TakeOver(format!(
                        "{}: a new publisher, {:.1} s after the last message of the previous one: taken",
                        self.topic,
                        now.duration_since(last).as_secs_f64()
                    )),
                }
            }
        }
    }

    /// Whether to take a message that `info` describes, logging what a user should know.
    pub fn admit(&mut self, node: &RosNode, info: &MessageInfo) -> bool {
        let writer = info.publisher_gid();
        if let Some(ours) = node.peers().admits(Participant::of_gid(&writer)) {
            if !ours {
                self.refused += 1;
                if !self.warned.contains(&writer) {
                    self.warned.push(writer);
                    node.log(
                        crate::node::LogLevel::Warn,
                        &format!(
                            "{}: refused the messages of participant {}, which is not part of this run (a node started by hand, a bag played, another run?)",
                            self.topic,
                            Participant::of_gid(&writer)
                        ),
                    );
                }
            }
            return ours;
        }
        match self.admit_at(writer, Instant::now()) {
            Admit::Take => true,
            Admit::TakeOver(text) => {
                node.log(crate::node::LogLevel::Info, &text);
                true
            }
            Admit::Refuse(warning) => {
                if let Some(text) = warning {
                    node.log(crate::node::LogLevel::Warn, &text);
                }
                false
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gid(n: u8) -> Gid {
        let mut bytes = [0u8; 16];
        bytes[0] = n;
        Gid::from(bytes)
    }

    #[test]
    fn the_first_publisher_is_kept_and_another_takes_over_only_after_its_silence() {
        let mut pin = WriterPin::new("platoon/state");
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        assert_eq!(pin.admit_at(gid(1), at(0)), Admit::Take);
        assert!(matches!(pin.admit_at(gid(2), at(100)), Admit::Refuse(Some(w)) if w.contains("platoon/state: a second publisher")));
        assert_eq!(pin.admit_at(gid(2), at(200)), Admit::Refuse(None));
        assert_eq!(pin.admit_at(gid(1), at(900)), Admit::Take);
        assert_eq!(pin.admit_at(gid(2), at(1800)), Admit::Refuse(None));
        // The first silent for 2.4 s: a restarted node.
        assert!(matches!(pin.admit_at(gid(3), at(3300)), Admit::TakeOver(t) if t.contains("2.4 s")));
        assert!(matches!(pin.admit_at(gid(1), at(3400)), Admit::Refuse(Some(_))));
        assert_eq!(pin.refused, 4);
    }
}
