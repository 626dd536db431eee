//! RIHS01 type hashes (ROS 2 Iron and later): the SHA-256 of the JSON type description that
//! rosidl generates from a `.msg` definition and its dependencies, as rosbag2 stores it in
//! `topic_type_hash`. No crate computes it from `.msg` text, so it is done here, following
//! rosidl_generator_type_description: fields only (constants and comments do not count),
//! default values left out, referenced types sorted by name, Python `json.dumps` spacing.

use sha2::{Digest, Sha256};

/// `type_description_interfaces/msg/FieldType` ids of the primitive types.
fn primitive_id(t: &str) -> Option<u8> {
    Some(match t {
        "int8" => 2,
        "uint8" => 3,
        "int16" => 4,
        "uint16" => 5,
        "int32" => 6,
        "uint32" => 7,
        "int64" => 8,
        "uint64" => 9,
        "float32" => 10,
        "float64" => 11,
        "char" => 13,
        "bool" => 15,
        "byte" => 16,
        "string" => 17,
        "wstring" => 18,
        _ => return None,
    })
}

const NESTED: u8 = 1;
/// Offsets of the array kinds added to the element's id.
const FIXED_ARRAY: u8 = 48;
const BOUNDED_SEQUENCE: u8 = 96;
const UNBOUNDED_SEQUENCE: u8 = 144;

struct Field {
    name: String,
    type_id: u8,
    capacity: u64,
    string_capacity: u64,
    nested: String,
}

/// Parses the fields of a `.msg` text of package `package`; `Err` names what is not
/// understood.
fn fields(package: &str, text: &str) -> Result<Vec<Field>, String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or_default().trim();
        if line.is_empty() {
            continue;
        }
        let mut words = line.split_whitespace();
        let (Some(ty), Some(name)) = (words.next(), words.next()) else { return Err(format!("cannot read `{line}`")) };
        if name.contains('=') || words.clone().next().is_some_and(|w| w.starts_with('=')) {
            continue; // a constant
        }
        let (base, array) = match ty.split_once('[') {
            Some((b, rest)) => (b, Some(rest.trim_end_matches(']'))),
            None => (ty, None),
        };
        let (base, string_capacity) = match base.split_once("<=") {
            Some((b, n)) => (b, n.parse::<u64>().map_err(|_| format!("bad bound in `{ty}`"))?),
            None => (base, 0),
        };
        let (mut type_id, nested) = match primitive_id(base) {
            Some(id) if string_capacity > 0 => (id + 4, String::new()), // string<=N is BOUNDED_STRING (21), wstring 22
            Some(id) => (id, String::new()),
            None => {
                let full = match base.split_once('/') {
                    Some((p, t)) => format!("{p}/msg/{t}"),
                    None => format!("{package}/msg/{base}"),
                };
                (NESTED, full)
            }
        };
        let capacity = match array {
            None => 0,
            Some("") => {
                type_id += UNBOUNDED_SEQUENCE;
                0
            }
            Some(n) => match n.strip_prefix("<=") {
                Some(b) => {
                    type_id += BOUNDED_SEQUENCE;
                    b.parse().map_err(|_| format!("bad bound in `{ty}`"))?
                }
                None => {
                    type_id += FIXED_ARRAY;
                    n.parse().map_err(|_| format!("bad size in `{ty}`"))?
                }
            },
        };
        out.push(Field { name: name.to_owned(), type_id, capacity, string_capacity, nested });
    }
    Ok(out)
}

fn description_json(type_name: &str, fields: &[Field]) -> String {
    let fields: Vec<String> = fields
        .iter()
        .map(|f| {
            format!(
                "{{\"name\": \"{}\", \"type\": {{\"type_id\": {}, \"capacity\": {}, \"string_capacity\": {}, \"nested_type_name\": \"{}\"}}}}",
                f.name, f.type_id, f.capacity, f.string_capacity, f.nested
            )
        })
        .collect();
    format!("{{\"type_name\": \"{type_name}\", \"fields\": [{}]}}", fields.join(", "))
}

/// The RIHS01 hash (`RIHS01_<64 hex digits>`) of `type_name` (`pkg/msg/Type`), with
/// `definition` giving the `.msg` text of it and of every type it refers to.
pub fn rihs01<'a>(type_name: &str, definition: impl Fn(&str) -> Option<&'a str>) -> Result<String, String> {
    let parse = |name: &str| -> Result<Vec<Field>, String> {
        let text = definition(name).ok_or_else(|| format!("no definition of {name}"))?;
        fields(name.split('/').next().unwrap_or_default(), text).map_err(|e| format!("{name}: {e}"))
    };
    let own = parse(type_name)?;
    let mut referenced: std::collections::BTreeMap<String, Vec<Field>> = std::collections::BTreeMap::new();
    let mut todo: Vec<String> = own.iter().filter(|f| !f.nested.is_empty()).map(|f| f.nested.clone()).collect();
    while let Some(name) = todo.pop() {
        if referenced.contains_key(&name) {
            continue;
        }
        let f = parse(&name)?;
        todo.extend(f.iter().filter(|f| !f.nested.is_empty()).map(|f| f.nested.clone()));
        referenced.insert(name, f);
    }
    let refs: Vec<String> = referenced.iter().map(|(n, f)| description_json(n, f)).collect();
    let json = format!("{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}", description_json(type_name, &own), refs.join(", "));
    let digest = Sha256::digest(json.as_bytes());
    Ok(format!("RIHS01_{}", digest.iter().map(|b| format!("{b:02x}")).collect::<String>()))
}

/// The RIHS01 hash of a type this crate defines (or one of the standard types it carries).
pub fn type_hash(type_name: &str) -> Option<String> {
    rihs01(type_name, crate::definition_of).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hashes of standard types as ROS 2 Jazzy installs them
    /// (`/opt/ros/jazzy/share/<pkg>/msg/<Type>.json`).
    #[test]
    fn hashes_match_ros2_for_standard_types() {
        let defs = |name: &str| -> Option<&'static str> {
            Some(match name {
                "builtin_interfaces/msg/Time" => "int32 sec\nuint32 nanosec\n",
                "std_msgs/msg/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
                "std_msgs/msg/String" => "string data\n",
                "std_msgs/msg/MultiArrayDimension" => "string label\nuint32 size\nuint32 stride\n",
                "std_msgs/msg/MultiArrayLayout" => "MultiArrayDimension[] dim # Array of dimension properties\nuint32 data_offset\n",
                "std_msgs/msg/Float64MultiArray" => "# Please look at the MultiArrayLayout message definition\nMultiArrayLayout  layout\nfloat64[]         data\n",
                "sensor_msgs/msg/JointState" => "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
                "sensor_msgs/msg/Image" => "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
                "sensor_msgs/msg/RegionOfInterest" => "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
                "sensor_msgs/msg/CameraInfo" => "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9]  k\nfloat64[9]  r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
                _ => return None,
            })
        };
        for (name, hash) in [
            ("builtin_interfaces/msg/Time", "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"),
            ("std_msgs/msg/Header", "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01"),
            ("std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
            ("std_msgs/msg/MultiArrayDimension", "RIHS01_5e773a60a4c7fc8a54985f307c7837aa2994252a126c301957a24e31282c9cbe"),
            ("std_msgs/msg/MultiArrayLayout", "RIHS01_4c66e6f78e740ac103a94cf63259f968e48c617e7699e829b63c21a5cb50dac6"),
            ("std_msgs/msg/Float64MultiArray", "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f"),
            ("sensor_msgs/msg/JointState", "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"),
            ("sensor_msgs/msg/Image", "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"),
            ("sensor_msgs/msg/RegionOfInterest", "RIHS01_ad16bcba5f9131dcdba6fbded19f726f5440e3c513b4fb586dd3027eeed8abb1"),
            ("sensor_msgs/msg/CameraInfo", "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275"),
        ] {
            assert_eq!(rihs01(name, defs).unwrap(), hash, "{name}");
        }
    }

    #[test]
    fn every_type_of_this_crate_has_a_hash() {
        for t in ["platoon_msgs/msg/PlatoonState", "rosgraph_msgs/msg/Clock", "diagnostic_msgs/msg/DiagnosticArray", "rcl_interfaces/msg/Log"] {
            assert!(type_hash(t).is_some_and(|h| h.len() == 71), "{t}");
        }
        assert_eq!(type_hash("std_msgs/msg/Header").as_deref(), Some("RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01"));
        assert!(rihs01("a/msg/B", |_| Some("int32[x] y")).is_err());
    }
}
