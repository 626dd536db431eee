//! A minimal reproduction, for a report to RustDDS, of authentication handshakes that stall
//! when a participant has several going at once (RustDDS 0.15.1).
//!
//! The participants of a run (the enclaves `platoon security create-enclaves` makes, one
//! participant each, all in this process, on loopback only) are created together, with no
//! endpoint of their own; with a STRANGER keystore, a participant of that keystore's CA joins
//! too, whose handshakes fail as they should. Every participant's status events say when
//! each other participant of the run is authenticated; the program prints, per run, when
//! the last pair was (or how many pairs were not within the limit).
//!
//! ```sh
//! target/release/platoon security create-keystore /tmp/ks && target/release/platoon security create-enclaves /tmp/ks
//! target/release/platoon security create-keystore /tmp/other && target/release/platoon security create-enclaves /tmp/other
//! cargo run --release -p node_runtime --example secured_handshakes -- 150 5 /tmp/ks
//! cargo run --release -p node_runtime --example secured_handshakes -- 150 5 /tmp/ks /tmp/other
//! ```
//!
//! Run it where the network is loopback only or in a namespace of its own (`unshare -n`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use rustdds::dds::statusevents::{DomainParticipantStatusEvent, StatusEvented};
use rustdds::{DomainParticipant, DomainParticipantBuilder, DomainParticipantSecurityConfigFiles, RTPSEntity};

/// The enclaves of a run's participants, the launcher's first.
const ENCLAVES: [&str; 5] = ["platoon_launcher", "platoon_recorder", "platoon_mpc_node", "residual_learner_node", "sim_node"];
/// How long a run's pairs have to authenticate.
const LIMIT: Duration = Duration::from_secs(30);

fn participant(domain: u16, keystore: &Path, node: &str) -> anyhow::Result<DomainParticipant> {
    let files = DomainParticipantSecurityConfigFiles::with_ros_default_names(keystore.join("enclaves").join("platoon").join(node), String::new());
    DomainParticipantBuilder::new(domain)
        .with_only_networks([std::net::Ipv4Addr::LOCALHOST])
        .builtin_security(files)
        .build()
        .with_context(|| format!("participant of enclave /platoon/{node} in {}", keystore.display()))
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: secured_handshakes DOMAIN RUNS KEYSTORE [STRANGER_KEYSTORE]";
    let domain: u16 = args.next().context(usage)?.parse().context("DOMAIN: a number")?;
    let runs: u32 = args.next().context(usage)?.parse().context("RUNS: a number")?;
    let keystore = PathBuf::from(args.next().context(usage)?);
    let stranger = args.next().map(PathBuf::from);
    // The stranger stays for every run, as a recorder left running would.
    let _stranger = stranger.as_deref().map(|ks| participant(domain, ks, "platoon_recorder")).transpose()?;
    for run in 1..=runs {
        let started = Instant::now();
        let participants = ENCLAVES.iter().map(|node| participant(domain, &keystore, node)).collect::<anyhow::Result<Vec<_>>>()?;
        let prefixes: Vec<_> = participants.iter().map(|p| p.guid().prefix).collect();
        let listeners: Vec<_> = participants.iter().map(DomainParticipant::status_listener).collect();
        // (participant, peer) -> when the participant had the peer authenticated.
        let mut done: HashMap<(usize, usize), Duration> = HashMap::new();
        let pairs = ENCLAVES.len() * (ENCLAVES.len() - 1);
        while done.len() < pairs && started.elapsed() < LIMIT {
            for (i, listener) in listeners.iter().enumerate() {
                while let Some(event) = listener.try_recv_status() {
                    // RustDDS exports the status's type under no name.
                    if let DomainParticipantStatusEvent::Authentication { participant, status } = event {
                        if let Some(j) = prefixes.iter().position(|p| *p == participant).filter(|_| format!("{status:?}") == "Authenticated") {
                            done.entry((i, j)).or_insert_with(|| started.elapsed());
                        }
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let last = done.values().max().copied().unwrap_or_default();
        let missing: Vec<String> = (0..ENCLAVES.len())
            .flat_map(|i| (0..ENCLAVES.len()).filter(move |&j| j != i).map(move |j| (i, j)))
            .filter(|pair| !done.contains_key(pair))
            .map(|(i, j)| format!("{}->{}", ENCLAVES[i], ENCLAVES[j]))
            .collect();
        if missing.is_empty() {
            println!("run {run}: all {pairs} authenticated after {:.2} s", last.as_secs_f64());
        } else {
            println!("run {run}: {} of {pairs} not authenticated within {} s: {}", missing.len(), LIMIT.as_secs(), missing.join(" "));
        }
        drop(participants);
        // Until the others have forgotten this run's participants.
        std::thread::sleep(Duration::from_secs(2));
    }
    Ok(())
}
