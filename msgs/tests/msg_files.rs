//! Every Rust message type matches its `.msg` file field for field: names, order and types,
//! and constants by name and value. The `.msg` files are what `rosidl_generate_interfaces`
//! builds, so this is the check that both sides serialize the same CDR layout.

use platoon_msgs::*;

struct Parsed {
    fields: Vec<(String, String)>,
    constants: Vec<(String, String)>,
}

/// A minimal reader of the `.msg` grammar used here: `type name`, `type NAME=value`, comments.
fn parse(text: &str, own_package: &str) -> Parsed {
    let mut fields = Vec::new();
    let mut constants = Vec::new();
    for raw in text.lines() {
        let line = raw.split('#').next().unwrap().trim();
        if line.is_empty() {
            continue;
        }
        let (ty, rest) = line.split_once(char::is_whitespace).expect("type and name");
        let rest = rest.trim();
        // `byte` is the ROS 2 alias of an unsigned 8-bit integer.
        let mut ty = match ty.strip_prefix("byte") {
            Some(rest) if rest.is_empty() || rest == "[]" => format!("uint8{rest}"),
            _ => ty.to_string(),
        };
        let is_primitive = ty.trim_end_matches("[]").chars().next().unwrap().is_lowercase() && !ty.contains('/');
        if !is_primitive && !ty.contains('/') {
            ty = format!("{own_package}/{ty}");
        }
        if let Some((name, value)) = rest.split_once('=') {
            constants.push((name.trim().to_string(), value.trim().to_string()));
        } else {
            fields.push((rest.to_string(), ty));
        }
    }
    Parsed { fields, constants }
}

fn check<T: RosMessage>() {
    let package = T::TYPE_NAME.split('/').next().unwrap();
    let parsed = parse(T::DEFINITION, package);
    let rust: Vec<(String, String)> = T::fields().into_iter().map(|(n, t)| (n.to_string(), t)).collect();
    assert_eq!(rust, parsed.fields, "fields of {}", T::TYPE_NAME);
    let rust_consts: Vec<(String, String)> = constants(T::TYPE_NAME).into_iter().map(|(n, v)| (n.to_string(), v.to_string())).collect();
    assert_eq!(rust_consts, parsed.constants, "constants of {}", T::TYPE_NAME);
}

#[test]
fn own_package_types_match_their_msg_files() {
    check::<VehicleState>();
    check::<PlatoonState>();
    check::<VehicleReference>();
    check::<PlatoonReference>();
    check::<PlatoonCommand>();
    check::<ResidualCorrection>();
    check::<LearnerStatus>();
}

#[test]
fn standard_types_match_their_definitions() {
    check::<Time>();
    check::<Header>();
    check::<Clock>();
    check::<Log>();
    check::<ParameterValue>();
    check::<Parameter>();
    check::<ParameterEvent>();
    check::<KeyValue>();
    check::<DiagnosticStatus>();
    check::<DiagnosticArray>();
}

#[test]
fn every_msg_file_of_the_package_has_a_rust_type_and_is_built_by_cmake() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/msg");
    let mut files: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    files.sort();
    let mut known: Vec<String> = [
        VehicleState::TYPE_NAME,
        PlatoonState::TYPE_NAME,
        VehicleReference::TYPE_NAME,
        PlatoonReference::TYPE_NAME,
        PlatoonCommand::TYPE_NAME,
        ResidualCorrection::TYPE_NAME,
        LearnerStatus::TYPE_NAME,
    ]
    .iter()
    .map(|t| format!("{}.msg", t.rsplit('/').next().unwrap()))
    .collect();
    known.sort();
    assert_eq!(files, known);
    let cmake = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/CMakeLists.txt")).unwrap();
    for f in &files {
        assert!(cmake.contains(&format!("\"msg/{f}\"")), "{f} missing from CMakeLists.txt");
    }
}
