//! A minimal reproduction, for a report to RustDDS, of a writer that sends nothing to any
//! reader under DDS Security once a participant has two readers of it (RustDDS 0.15.1).
//!
//! Two participants in one process, on loopback only: the first writes 200 samples, one
//! every 10 ms, on one reliable topic; the second has READERS readers of that topic. Each
//! reader's count is printed. Open, every reader gets every sample; secured (the built-in
//! plugins on an SROS2 keystore), one reader gets every sample, and two or more get none,
//! not even the first.
//!
//! ```sh
//! target/release/platoon security create-keystore /tmp/ks
//! target/release/platoon security create-enclaves /tmp/ks
//! cargo run --release -p node_runtime --example two_secured_readers -- 150 2          # open
//! cargo run --release -p node_runtime --example two_secured_readers -- 150 2 /tmp/ks  # secured
//! ```
//!
//! Run it where the network is loopback only or in a namespace of its own (`unshare -n`).
//! The enclaves are the project's: `/platoon/sim_node` may publish `rt/platoon/state` and
//! `/platoon/platoon_recorder` may subscribe to it.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use rustdds::policy::{Durability, History, Reliability};
use rustdds::{DomainParticipant, DomainParticipantBuilder, DomainParticipantSecurityConfigFiles, QosPolicyBuilder, TopicKind};

const SAMPLES: u32 = 200;

fn participant(domain: u16, keystore: Option<&PathBuf>, enclave: &str) -> anyhow::Result<DomainParticipant> {
    let mut builder = DomainParticipantBuilder::new(domain).with_only_networks([std::net::Ipv4Addr::LOCALHOST]);
    if let Some(keystore) = keystore {
        let files = DomainParticipantSecurityConfigFiles::with_ros_default_names(keystore.join("enclaves").join(enclave), String::new());
        builder = builder.builtin_security(files);
    }
    builder.build().with_context(|| format!("participant of enclave {enclave}"))
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: two_secured_readers DOMAIN READERS [KEYSTORE]";
    let domain: u16 = args.next().context(usage)?.parse().context("DOMAIN: a number")?;
    let count: usize = args.next().context(usage)?.parse().context("READERS: a number")?;
    let keystore = args.next().map(PathBuf::from);
    let qos = QosPolicyBuilder::new()
        .reliability(Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(100) })
        .durability(Durability::Volatile)
        .history(History::KeepAll)
        .build();
    let (name, type_name) = ("rt/platoon/state".to_owned(), "platoon_msgs::msg::dds_::PlatoonState_".to_owned());

    let writing = participant(domain, keystore.as_ref(), "platoon/sim_node")?;
    let reading = participant(domain, keystore.as_ref(), "platoon/platoon_recorder")?;
    let topic = writing.create_topic(name.clone(), type_name.clone(), &qos, TopicKind::NoKey)?;
    let writer = writing.create_publisher(&qos)?.create_datawriter_no_key_cdr::<u32>(&topic, None)?;
    let topic = reading.create_topic(name, type_name, &qos, TopicKind::NoKey)?;
    let subscriber = reading.create_subscriber(&qos)?;
    let mut readers = (0..count).map(|_| subscriber.create_datareader_no_key_cdr::<u32>(&topic, None)).collect::<Result<Vec<_>, _>>()?;

    // Discovery, authentication and the key exchange, then the samples.
    std::thread::sleep(Duration::from_secs(5));
    let mut counts = vec![0u32; count];
    let mut take = |counts: &mut [u32]| -> anyhow::Result<()> {
        for (reader, count) in readers.iter_mut().zip(counts.iter_mut()) {
            while reader.take_next_sample()?.is_some() {
                *count += 1;
            }
        }
        Ok(())
    };
    for n in 0..SAMPLES {
        writer.write(n, None)?;
        std::thread::sleep(Duration::from_millis(10));
        take(&mut counts)?;
    }
    let end = Instant::now() + Duration::from_secs(2);
    while Instant::now() < end {
        std::thread::sleep(Duration::from_millis(10));
        take(&mut counts)?;
    }
    let mode = if keystore.is_some() { "secured" } else { "open" };
    println!("{mode}: {SAMPLES} samples written; the readers took {counts:?}");
    Ok(())
}
