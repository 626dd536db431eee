//! Hostile input, property-tested with a fixed seed and a bounded number of cases: the CDR
//! decoding of every message type, the parameter YAML loader for every node, the robot
//! protocol decoder and the CSV scenario loader never panic, and never make one
//! allocation larger than [`MAX_ALLOCATION`] for inputs of at most a few KiB.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use byteorder::LittleEndian;
use platoon_msgs::*;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

/// The largest single allocation any test here may make. Inputs are at most 4 KiB, so
/// anything near this means a length read from the input was trusted.
const MAX_ALLOCATION: usize = 16 << 20;

/// The system allocator, remembering the largest request.
struct Largest;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Largest {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: as for `alloc` and `dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Largest = Largest;

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(20261213), failure_persistence: None, ..Config::default() }
}

fn assert_bounded() {
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(largest > 0 && largest < MAX_ALLOCATION, "an allocation of {largest} bytes");
}

/// Decodes `bytes` as every message type; errors are fine, panics and huge allocations not.
fn decode_all(bytes: &[u8]) {
    macro_rules! each {
        ($($t:ty),*) => {
            $(let _ = cdr_encoding::from_bytes::<$t, LittleEndian>(bytes);)*
        };
    }
    platoon_msgs::for_all_messages!(each);
}

/// A valid encoding of each message type with some content, to mutate.
fn samples() -> Vec<Vec<u8>> {
    let header = Header { stamp: Time { sec: 12, nanosec: 5 }, frame_id: "platoon".into() };
    let vehicle = VehicleState { id: 1, position_m: 10.0, speed_mps: 20.0, gap_ahead_m: f64::NAN, ..Default::default() };
    let reference = VehicleReference { id: 1, position_m: vec![1.0, 2.0], speed_mps: vec![3.0, 4.0], acceleration_mps2: vec![0.0, 0.1] };
    let status = DiagnosticStatus {
        level: 1,
        name: "/sim_node".into(),
        message: "step 3".into(),
        hardware_id: String::new(),
        values: vec![KeyValue { key: "k".into(), value: "v".into() }],
    };
    let value = ParameterValue { r#type: 3, double_value: 1.5, string_array_value: vec!["a".into()], ..Default::default() };
    let to = |r: Result<Vec<u8>, _>| r.expect("encodes");
    vec![
        to(cdr_encoding::to_vec::<_, LittleEndian>(&PlatoonState { header: header.clone(), step: 7, vehicles: vec![vehicle.clone(), vehicle] })),
        to(cdr_encoding::to_vec::<_, LittleEndian>(&PlatoonReference {
            header: header.clone(),
            step: 7,
            dt_s: 0.1,
            leader: reference.clone(),
            followers: vec![reference],
            ring_length_m: 7.07,
            vehicle_length_m: 0.1,
        })),
        to(cdr_encoding::to_vec::<_, LittleEndian>(&PlatoonCommand {
            header: header.clone(),
            step: 7,
            speed_command_mps: vec![1.0, 2.0],
            ..Default::default()
        })),
        to(cdr_encoding::to_vec::<_, LittleEndian>(&ResidualCorrection { header: header.clone(), step: 7, residual_mps: vec![0.5], model_version: 2 })),
        to(cdr_encoding::to_vec::<_, LittleEndian>(&LearnerStatus { header: header.clone(), reason: "too few samples".into(), ..Default::default() })),
        to(cdr_encoding::to_vec::<_, LittleEndian>(&DiagnosticArray { header: header.clone(), status: vec![status] })),
        to(cdr_encoding::to_vec::<_, LittleEndian>(&ParameterEvent {
            stamp: header.stamp.clone(),
            node: "/platoon_mpc_node".into(),
            new_parameters: vec![],
            changed_parameters: vec![Parameter { name: "weights.speed".into(), value }],
            deleted_parameters: vec![],
        })),
        to(cdr_encoding::to_vec::<_, LittleEndian>(&Log {
            stamp: header.stamp,
            level: 20,
            name: "n".into(),
            msg: "m".into(),
            file: "f".into(),
            function: "g".into(),
            line: 3,
        })),
    ]
}

#[test]
fn cdr_decoding_of_every_message_type_survives_random_bytes() {
    proptest!(config(3000), |(bytes in proptest::collection::vec(any::<u8>(), 0..512))| {
        decode_all(&bytes);
    });
    assert_bounded();
}

#[test]
fn cdr_decoding_survives_mutated_valid_messages_and_huge_length_prefixes() {
    let samples = samples();
    let n = samples.len();
    proptest!(config(3000), |(which in 0..n, edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8), cut in any::<usize>())| {
        let mut bytes = samples[which].clone();
        for (at, byte) in edits {
            let i = at % bytes.len();
            bytes[i] = byte;
        }
        bytes.truncate(cut % (bytes.len() + 1));
        decode_all(&bytes);
    });
    // A sequence or string length of nearly 4 G in an otherwise tiny message.
    for sample in &samples {
        for i in 0..sample.len().saturating_sub(4) {
            let mut bytes = sample.clone();
            bytes[i..i + 4].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
            decode_all(&bytes);
        }
    }
    assert_bounded();
}

/// A parameter file for one node: real keys (dotted, as the nodes name them) with random
/// values of any YAML kind, some keys misspelt; then a few characters anywhere replaced.
fn parameter_file(node: &'static str, keys: Vec<String>) -> impl Strategy<Value = String> {
    let value = prop_oneof![
        any::<f64>().prop_map(|x| format!("{x:?}")),
        any::<i64>().prop_map(|x| x.to_string()),
        Just(".nan".to_owned()),
        Just("-.inf".to_owned()),
        Just("1e999".to_owned()),
        Just("true".to_owned()),
        Just("~".to_owned()),
        Just("[]".to_owned()),
        Just("[1.0, -2, .inf]".to_owned()),
        Just("{a: 1}".to_owned()),
        "\\PC{0,6}".prop_map(|s| format!("{s:?}")),
        "[a-z_]{1,12}",
    ];
    let n = keys.len();
    let entry = (0..n, value, any::<bool>());
    let edits = proptest::collection::vec((any::<usize>(), "\\PC"), 0..3);
    (proptest::collection::vec(entry, 0..12), edits).prop_map(move |(entries, edits)| {
        let mut text = format!("{node}:\n  ros__parameters:\n");
        for (k, v, misspell) in entries {
            let key = if misspell { format!("{}x", keys[k]) } else { keys[k].clone() };
            // Dotted keys are nested maps in a parameter file.
            let parts: Vec<&str> = key.split('.').collect();
            for (depth, part) in parts.iter().enumerate() {
                let indent = "  ".repeat(depth + 2);
                if depth + 1 == parts.len() {
                    text += &format!("{indent}{part}: {v}\n");
                } else {
                    text += &format!("{indent}{part}:\n");
                }
            }
        }
        let mut chars: Vec<char> = text.chars().collect();
        for (at, c) in edits {
            let i = at % chars.len();
            chars[i] = c.chars().next().unwrap_or(' ');
        }
        chars.into_iter().collect()
    })
}

#[test]
fn the_parameter_loader_of_every_node_survives_random_parameter_files() {
    let checked = std::sync::atomic::AtomicUsize::new(0);
    for (node, params) in platoon::nodes::NODES.iter().zip(platoon::param_docs::all()) {
        let keys: Vec<String> = params.leaves().into_iter().map(|(k, _)| k).collect();
        let name = node.name;
        proptest!(config(400), |(text in parameter_file(name, keys.clone()))| {
            let mut set = node_runtime::ParamSet::default();
            if set.add_yaml(Path::new("fuzz.yaml"), &text, &format!("/{name}")).is_ok() && (node.check)(&set, name).is_ok() {
                checked.fetch_add(1, Ordering::Relaxed);
            }
        });
    }
    // The generator reaches the schema checks, not only the YAML parser.
    assert!(checked.load(Ordering::Relaxed) > 100, "{} files passed every check", checked.load(Ordering::Relaxed));
    assert_bounded();
}

#[test]
fn the_robot_protocol_decoder_and_link_survive_random_bytes_in_random_chunks() {
    use platoon_plant::robots::link::{LinkEnd, LinkKey, Security};
    use platoon_plant::robots::protocol::{Decoder, Frame, Hello};
    let frame = Frame::Heartbeat { seq: 9 }.encode_v1();
    let sealed = Frame::Heartbeat { seq: 9 }.encode_v2(3, |_| [7; 16]);
    let hello =
        Frame::Hello(Hello { robot_id: 1, firmware_version: 2, counts_per_rev_x100: 3, wheel_diameter_um: 4, challenge: [5; 16] }).encode_v2(0, |_| [0; 16]);
    let key = LinkKey::generate();
    proptest!(config(2000), |(chunks in proptest::collection::vec(prop_oneof![
        proptest::collection::vec(any::<u8>(), 0..64),
        Just(frame.clone()),
        Just(frame[..frame.len() / 2].to_vec()),
        Just(sealed.clone()),
        Just(hello.clone()),
        Just(b"ZM".to_vec()),
    ], 0..40))| {
        // Every well-formed frame goes on to both ends of a version 2 link too.
        let mut decoder = Decoder::default();
        let mut pc = LinkEnd::pc(Security::Version2(key.clone()));
        let (mut robot, _) = LinkEnd::robot(Security::Version2(key.clone()), Hello { robot_id: 1, firmware_version: 2, counts_per_rev_x100: 3, wheel_diameter_um: 4, challenge: [0; 16] });
        for chunk in &chunks {
            decoder.push(chunk);
            for p in decoder.by_ref().flatten() {
                pc.open(p.clone()).ok();
                robot.open(p).ok();
            }
        }
        decoder.finish();
        prop_assert!(!pc.authenticated() && !robot.authenticated(), "a forged frame authenticated a link");
    });
    assert_bounded();
}

#[test]
fn the_csv_scenario_loader_survives_random_text() {
    let row = prop_oneof![
        Just("time,v0,v1,v2\n".to_owned()),
        Just("t,speed_leader,speed_1\n".to_owned()),
        Just("0.0,20.0,19.5,19.0\n".to_owned()),
        Just("0.1,nan,inf,-1e400\n".to_owned()),
        Just(",,,\n".to_owned()),
        Just("\"0.2\",\"x\"\n".to_owned()),
        "[0-9.,eE+-]{0,24}\n",
        "\\PC{0,12}\n",
    ];
    proptest!(config(1500), |(rows in proptest::collection::vec(row, 0..30))| {
        let _ = platoon_plant::scenario::parse_speed_csv(Path::new("fuzz.csv"), &rows.concat());
    });
    assert_bounded();
}
