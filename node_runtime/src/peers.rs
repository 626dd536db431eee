//! Which DDS participants a node takes messages from.
//!
//! A node that `platoon run` starts hears the run's own participants alone: over its
//! standard output it tells the launcher its participant's GUID prefix, and over its
//! standard input the launcher answers with the prefixes of every participant of the run
//! (and again whenever the list changes). A node started alone has no such list and says so
//! (see [`crate::RosNode::announce_sources`]).
//!
//! Without DDS Security a GUID prefix is a claim, not a proof: this keeps out what merely
//! shares the domain (a bag played, a node started by hand, another run), not a forger.

use std::fmt;
use std::io::{BufRead, Write};
use std::sync::{Arc, RwLock};

use anyhow::{bail, Context as _};
use ros2_client::Gid;

/// Set (to any value) by the launcher in the environment of the nodes it starts: the node
/// then speaks the link on its standard input and output.
pub const LINK_ENV: &str = "PLATOON_LAUNCH_LINK";
/// The node's first line on standard output: `platoon-participant <24 hex digits>`.
const HELLO: &str = "platoon-participant";
/// Each line of the launcher: `platoon-peers <24 hex digits>[,<24 hex digits>]...`.
const PEERS: &str = "platoon-peers";
/// The launcher's line to the plant once the run's observers have its first step: the plant
/// holds that step until then (see [`Peers::cleared`]).
pub const GO: &str = "platoon-go";
/// How often a plant sends its held first step again [s] (see [`Peers::cleared_resending`]).
pub const HELD_RESEND_S: f64 = 0.5;

/// A participant's GUID prefix: the first 12 bytes of the GID of each of its writers.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Participant(pub [u8; 12]);

impl Participant {
    /// The participant of a writer (a message's publisher).
    pub fn of_gid(gid: &Gid) -> Self {
        Self::of_prefix(&gid.as_bytes()[..12])
    }

    pub fn of_guid(guid: rustdds::GUID) -> Self {
        Self::of_prefix(guid.prefix.as_ref())
    }

    /// The participant of a GUID prefix's 12 bytes.
    pub fn of_prefix(bytes: &[u8]) -> Self {
        let mut prefix = [0; 12];
        prefix.copy_from_slice(bytes);
        Self(prefix)
    }

    fn parse(text: &str) -> Option<Self> {
        let text = text.trim();
        if text.len() != 24 || !text.is_ascii() {
            return None;
        }
        let mut prefix = [0; 12];
        for (i, byte) in prefix.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).ok()?;
        }
        Some(Self(prefix))
    }
}

impl fmt::Display for Participant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.iter().try_for_each(|b| write!(f, "{b:02x}"))
    }
}

impl fmt::Debug for Participant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

/// The line a node announces itself with.
pub fn hello_line(me: Participant) -> String {
    format!("{HELLO} {me}")
}

/// The participant a node's first line names.
pub fn parse_hello(line: &str) -> Option<Participant> {
    Participant::parse(line.strip_prefix(HELLO)?.strip_prefix(' ')?)
}

/// The line that hands a node the run's participants.
pub fn peers_line(peers: &[Participant]) -> String {
    let list: Vec<String> = peers.iter().map(Participant::to_string).collect();
    format!("{PEERS} {}", list.join(","))
}

fn parse_peers(line: &str) -> Option<Vec<Participant>> {
    line.trim_end().strip_prefix(PEERS)?.strip_prefix(' ')?.split(',').map(Participant::parse).collect()
}

/// The participants a node takes messages from: `None` for a node started alone.
#[derive(Clone)]
pub struct Peers {
    list: Arc<RwLock<Option<Vec<Participant>>>>,
    /// Whether the launcher said [`GO`]; true from the start for a node started alone.
    cleared: tokio::sync::watch::Sender<bool>,
}

impl Peers {
    /// A node started without a launcher.
    pub fn alone() -> Self {
        Self { list: Arc::default(), cleared: tokio::sync::watch::Sender::new(true) }
    }

    pub fn set(&self, peers: Vec<Participant>) {
        *self.list.write().expect("peers lock") = Some(peers);
    }

    /// Whether the run includes `p`; `None` when there is no run (a node started alone).
    pub fn admits(&self, p: Participant) -> Option<bool> {
        self.list.read().expect("peers lock").as_ref().map(|list| list.contains(&p))
    }

    /// How many participants the run has, when there is one.
    pub fn count(&self) -> Option<usize> {
        self.list.read().expect("peers lock").as_ref().map(Vec::len)
    }

    /// Resolves once the launcher has said [`GO`] (at once for a node started alone). A
    /// subscriber that has matched a writer may still lack its keys under DDS Security, and
    /// takes none of its messages until they come: the launcher says go once its own
    /// observer and the recorder have the first step's messages.
    pub async fn cleared(&self) {
        // The sender lives in `self`: the wait ends with the go alone.
        self.cleared.subscribe().wait_for(|go| *go).await.ok();
    }

    /// [`Peers::cleared`], under DDS Security sending the held step `again` every
    /// [`HELD_RESEND_S`] meanwhile: there a subscriber that reads best effort (the
    /// launcher's recorder, which no writer waits for) loses for good what went out before
    /// it had the writer's keys, and takes the next copy. The controllers answer a repeated
    /// state with their cached reply, so the step's commands come again too (and a bag of
    /// the run may hold the first step more than once).
    pub async fn cleared_resending<F: std::future::Future<Output = anyhow::Result<()>>>(&self, mut again: impl FnMut() -> F) -> anyhow::Result<()> {
        if !crate::security::enabled() {
            self.cleared().await;
            return Ok(());
        }
        let mut every = tokio::time::interval(std::time::Duration::from_secs_f64(HELD_RESEND_S));
        // An interval's first tick is at once: the step has just gone out.
        every.tick().await;
        loop {
            tokio::select! {
                () = self.cleared() => return Ok(()),
                _ = every.tick() => again().await?,
            }
        }
    }

    /// The launcher's side of the link of a node started with [`LINK_ENV`]: announces `me`
    /// on standard output, waits for the first list on standard input, and keeps taking the
    /// lists that follow (a node of the run restarted under a new participant).
    pub fn from_launcher(me: Participant) -> anyhow::Result<Self> {
        let mut out = std::io::stdout().lock();
        writeln!(out, "{}", hello_line(me)).and_then(|()| out.flush()).context("the launcher link: cannot write to standard output")?;
        let mut stdin = std::io::stdin().lock();
        let mut line = String::new();
        if stdin.read_line(&mut line).context("the launcher link: cannot read standard input")? == 0 {
            bail!("the launcher link: standard input closed before the run's participants came ({LINK_ENV} is for nodes that `platoon run` starts)");
        }
        let Some(first) = parse_peers(&line) else {
            bail!("the launcher link: expected `{PEERS} <participants>` on standard input, got `{}`", param_schema::shown(line.trim_end()))
        };
        let peers = Self { list: Arc::default(), cleared: tokio::sync::watch::Sender::new(false) };
        peers.set(first);
        let updated = peers.clone();
        std::thread::Builder::new()
            .name("launcher link".into())
            .spawn(move || {
                // The launcher's end closes when it ends: nothing more can come.
                for line in std::io::stdin().lock().lines().map_while(Result::ok) {
                    if let Some(list) = parse_peers(&line) {
                        updated.set(list);
                    } else if line.trim_end() == GO {
                        updated.cleared.send_replace(true);
                    }
                }
            })
            .context("the launcher link: cannot start its reader")?;
        Ok(peers)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_round_trip_and_refuse_what_is_not_theirs() {
        let a = Participant([0x01, 0x0f, 0, 1, 2, 3, 4, 5, 6, 7, 0xab, 0xff]);
        let b = Participant([9; 12]);
        assert_eq!(hello_line(a), "platoon-participant 010f0001020304050607abff");
        assert_eq!(parse_hello(&hello_line(a)), Some(a));
        assert_eq!(parse_peers(&format!("{}\n", peers_line(&[a, b]))), Some(vec![a, b]));
        assert_eq!(parse_hello("platoon-participant 010f"), None);
        assert_eq!(parse_hello("[INFO] [1] [sim_node]: hello"), None);
        assert_eq!(parse_peers("platoon-peers 010f0001020304050607abff,zz"), None);
        assert_eq!(parse_peers("platoon-peers é10f0001020304050607abf"), None);
    }

    #[test]
    fn a_run_admits_its_participants_alone() {
        let (a, b) = (Participant([1; 12]), Participant([2; 12]));
        let peers = Peers::alone();
        assert_eq!(peers.admits(a), None);
        peers.set(vec![a]);
        assert_eq!((peers.admits(a), peers.admits(b)), (Some(true), Some(false)));
        let mut gid = [0u8; 16];
        gid[..12].copy_from_slice(&b.0);
        gid[12..].copy_from_slice(&[0, 0, 0x10, 0x03]);
        assert_eq!(Participant::of_gid(&Gid::from(gid)), b);
    }
}
