//! A minimal reproduction, for a report to RustDDS, of a participant that deadlocks under
//! DDS Security when one thread creates a topic while another creates a reader (RustDDS
//! 0.15.1).
//!
//! One secured participant on loopback: one thread creates a topic again and again, another
//! a reader of it (dropped at once). The counts are printed every second; where neither
//! moves for a second, the participant is deadlocked. Open, both go on; secured, it stops at once (here after 145 topics and no reader).
//! The cause: `DomainParticipantInner::create_topic` runs under the participant's lock and
//! takes the security plugins' (`check_create_topic`); `create_simple_datareader_internal`
//! takes the plugins' first and the participant's in the same call
//! (`get_plugins().check_create_datareader(.., dp.domain_id(), ..)`, `src/dds/pubsub.rs`).
//!
//! ```sh
//! target/release/platoon security create-keystore /tmp/ks
//! target/release/platoon security create-enclaves /tmp/ks
//! cargo run --release -p node_runtime --example secured_lock_order -- 150          # open
//! cargo run --release -p node_runtime --example secured_lock_order -- 150 /tmp/ks  # secured
//! ```
//!
//! Run it where the network is loopback only or in a namespace of its own (`unshare -n`).

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use rustdds::{DomainParticipantBuilder, DomainParticipantSecurityConfigFiles, QosPolicyBuilder, TopicKind};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: secured_lock_order DOMAIN [KEYSTORE]";
    let domain: u16 = args.next().context(usage)?.parse().context("DOMAIN: a number")?;
    let mut builder = DomainParticipantBuilder::new(domain).with_only_networks([std::net::Ipv4Addr::LOCALHOST]);
    if let Some(keystore) = args.next().map(PathBuf::from) {
        let enclave = keystore.join("enclaves").join("platoon/platoon_recorder");
        builder = builder.builtin_security(DomainParticipantSecurityConfigFiles::with_ros_default_names(enclave, String::new()));
    }
    let participant = builder.build().context("participant")?;
    let qos = QosPolicyBuilder::new().build();
    let (name, type_name) = ("rt/platoon/state".to_owned(), "platoon_msgs::msg::dds_::PlatoonState_".to_owned());
    let topic = participant.create_topic(name.clone(), type_name.clone(), &qos, TopicKind::NoKey)?;
    let subscriber = participant.create_subscriber(&qos)?;
    let (topics, readers) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    {
        let (participant, qos, topics) = (participant.clone(), qos.clone(), topics.clone());
        std::thread::spawn(move || loop {
            participant.create_topic(name.clone(), type_name.clone(), &qos, TopicKind::NoKey).expect("topic");
            topics.fetch_add(1, Ordering::Relaxed);
        });
    }
    {
        let readers = readers.clone();
        std::thread::spawn(move || loop {
            drop(subscriber.create_datareader_no_key_cdr::<u32>(&topic, None).expect("reader"));
            readers.fetch_add(1, Ordering::Relaxed);
        });
    }
    let mut last = (0, 0);
    for second in 1..=20 {
        std::thread::sleep(Duration::from_secs(1));
        let now = (topics.load(Ordering::Relaxed), readers.load(Ordering::Relaxed));
        println!("{second:2} s: {} topics, {} readers created", now.0, now.1);
        if now == last && second >= 5 {
            println!("deadlocked: neither thread has created anything for a second");
            std::process::exit(1);
        }
        last = now;
    }
    println!("no deadlock in 20 s");
    Ok(())
}
