//! Recording platoon runs as MCAP files that ROS 2 tools read (rosbag2's `ros2` profile):
//! one `ros2msg` schema per type with the full definition text including dependencies,
//! `cdr` messages with the 4-byte encapsulation header, `offered_qos_profiles` metadata per
//! channel, zstd-compressed chunks.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use platoon_msgs::RosMessage;

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: cannot create the bag: {source}")]
    Create { path: PathBuf, source: std::io::Error },
    #[error("{path}: cannot read: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Write { path: PathBuf, message: String },
    #[error("message type {type_name}: its definition or that of {missing} is unknown")]
    Schema { type_name: String, missing: String },
    #[error("CDR encoding of a {type_name} failed: {message}")]
    Encode { type_name: String, message: String },
}

/// Types a `.msg` text refers to, as full names (`pkg/msg/Type`).
fn dependencies(own_package: &str, text: &str) -> Vec<String> {
    let primitive = |t: &str| {
        matches!(t, "bool" | "byte" | "char" | "float32" | "float64" | "int8" | "uint8" | "int16" | "uint16" | "int32" | "uint32" | "int64" | "uint64" | "string" | "wstring")
    };
    text.lines()
        .filter_map(|l| l.split('#').next().map(str::trim).filter(|l| !l.is_empty()))
        .filter_map(|l| l.split_whitespace().next())
        .map(|t| t.split('[').next().unwrap_or(t))
        .filter(|t| !primitive(t) && !t.starts_with("string<"))
        .map(|t| match t.split_once('/') {
            Some((pkg, name)) => format!("{pkg}/msg/{}", name.trim_start_matches("msg/")),
            None => format!("{own_package}/msg/{t}"),
        })
        .collect()
}

/// The schema text of `type_name`: its own definition, then every dependency once (depth
/// first), each after a line of 80 `=` and `MSG: pkg/Type`, as rosbag2 writes it.
pub fn schema_text(type_name: &str) -> Result<String, BagError> {
    let missing = |m: &str| BagError::Schema { type_name: type_name.to_owned(), missing: m.to_owned() };
    let own = platoon_msgs::definition_of(type_name).ok_or_else(|| missing(type_name))?;
    let mut text = own.trim_end().to_owned();
    text.push('\n');
    let mut seen = vec![type_name.to_owned()];
    let mut stack: Vec<String> = dependencies(package(type_name), own).into_iter().rev().collect();
    while let Some(dep) = stack.pop() {
        if seen.contains(&dep) {
            continue;
        }
        let def = platoon_msgs::definition_of(&dep).ok_or_else(|| missing(&dep))?;
        text.push_str(&"=".repeat(80));
        text.push_str(&format!("\nMSG: {}\n{}\n", dep.replace("/msg/", "/"), def.trim_end()));
        stack.extend(dependencies(package(&dep), def).into_iter().rev());
        seen.push(dep);
    }
    Ok(text)
}

fn package(type_name: &str) -> &str {
    type_name.split('/').next().unwrap_or_default()
}

/// CDR bytes of a message as ROS 2 sends them: the little-endian encapsulation header
/// `00 01 00 00`, then the body.
pub fn cdr_bytes<M: RosMessage>(msg: &M) -> Result<Vec<u8>, BagError> {
    let body = cdr_encoding::to_vec::<M, byteorder::LittleEndian>(msg)
        .map_err(|e| BagError::Encode { type_name: M::TYPE_NAME.to_owned(), message: e.to_string() })?;
    let mut out = vec![0, 1, 0, 0];
    out.extend(body);
    Ok(out)
}

/// QoS of a topic as rosbag2 records it in `offered_qos_profiles`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordedQos {
    pub reliable: bool,
    pub transient_local: bool,
    pub depth: usize,
}

impl RecordedQos {
    fn yaml(&self) -> String {
        format!(
            "- history: 1\n  depth: {}\n  reliability: {}\n  durability: {}\n  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n  avoid_ros_namespace_conventions: false",
            self.depth,
            if self.reliable { 1 } else { 2 },
            if self.transient_local { 1 } else { 2 },
        )
    }
}

/// A bag being written. Messages are counted per topic; `finish` writes the summary.
pub struct BagWriter {
    path: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    schemas: BTreeMap<String, u16>,
    channels: BTreeMap<String, u16>,
    sequence: u32,
    /// Messages written per topic.
    pub counts: BTreeMap<String, u64>,
}

impl BagWriter {
    /// Creates `path`; `chunk_size` bytes of messages are compressed and written per chunk,
    /// so a writer killed mid-run leaves every completed chunk readable.
    pub fn create(path: &Path, chunk_size: u64) -> Result<Self, BagError> {
        let file = File::create(path).map_err(|source| BagError::Create { path: path.to_owned(), source })?;
        let mcap = mcap::WriteOptions::new()
            .profile("ros2")
            .library("platoon_bag")
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(chunk_size))
            .create(BufWriter::new(file))
            .map_err(|e| BagError::Write { path: path.to_owned(), message: format!("MCAP write failed: {e}") })?;
        Ok(Self { path: path.to_owned(), mcap, schemas: BTreeMap::new(), channels: BTreeMap::new(), sequence: 0, counts: BTreeMap::new() })
    }

    fn write_err(&self, e: impl std::fmt::Display) -> BagError {
        BagError::Write { path: self.path.clone(), message: format!("MCAP write failed: {e}") }
    }

    /// Writes one message received on `topic` (stamped `stamp_ns` [ns], received at
    /// `log_time_ns` [ns]).
    pub fn write<M: RosMessage>(&mut self, topic: &str, qos: RecordedQos, msg: &M, stamp_ns: u64, log_time_ns: u64) -> Result<(), BagError> {
        let channel = match self.channels.get(topic) {
            Some(&c) => c,
            None => {
                let schema = match self.schemas.get(M::TYPE_NAME) {
                    Some(&s) => s,
                    None => {
                        let text = schema_text(M::TYPE_NAME)?;
                        let id = self.mcap.add_schema(M::TYPE_NAME, "ros2msg", text.as_bytes()).map_err(|e| self.write_err(e))?;
                        self.schemas.insert(M::TYPE_NAME.to_owned(), id);
                        id
                    }
                };
                let metadata = BTreeMap::from([("offered_qos_profiles".to_owned(), qos.yaml())]);
                let id = self.mcap.add_channel(schema, topic, "cdr", &metadata).map_err(|e| self.write_err(e))?;
                self.channels.insert(topic.to_owned(), id);
                id
            }
        };
        let data = cdr_bytes(msg)?;
        self.sequence += 1;
        let header = mcap::records::MessageHeader { channel_id: channel, sequence: self.sequence, log_time: log_time_ns, publish_time: stamp_ns };
        self.mcap.write_to_known_channel(&header, &data).map_err(|e| self.write_err(e))?;
        *self.counts.entry(topic.to_owned()).or_default() += 1;
        Ok(())
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<BTreeMap<String, u64>, BagError> {
        self.mcap.finish().map_err(|e| self.write_err(e))?;
        Ok(self.counts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_text_carries_each_dependency_once() {
        let text = schema_text("platoon_msgs/msg/PlatoonState").unwrap();
        assert!(text.starts_with(platoon_msgs::definition_of("platoon_msgs/msg/PlatoonState").unwrap().trim_end()));
        for dep in ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: platoon_msgs/VehicleState"] {
            assert_eq!(text.matches(dep).count(), 1, "{dep} in\n{text}");
        }
        assert!(schema_text("platoon_msgs/msg/Unknown").is_err());
    }

    #[test]
    fn cdr_layout_is_the_ros2_one() {
        // Header (stamp 1 s 2 ns, frame "ab"), step 7, no vehicles: encapsulation 00 01 00 00,
        // then sec/nanosec, the string with its length and NUL (body offsets 8..15), one
        // padding byte so the u64 starts at a multiple of 8 of the body, the empty sequence.
        let msg = platoon_msgs::PlatoonState {
            header: platoon_msgs::Header { stamp: platoon_msgs::Time { sec: 1, nanosec: 2 }, frame_id: "ab".into() },
            step: 7,
            vehicles: vec![],
        };
        let bytes = cdr_bytes(&msg).unwrap();
        let expected: Vec<u8> = [
            &[0u8, 1, 0, 0][..],
            &1i32.to_le_bytes(), &2u32.to_le_bytes(),
            &3u32.to_le_bytes(), b"ab\0", &[0u8; 1],
            &7u64.to_le_bytes(),
            &0u32.to_le_bytes(),
        ]
        .concat();
        assert_eq!(bytes, expected);
    }
}

/// One topic of a bag, as `ros2 bag info` lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicInfo {
    pub topic: String,
    pub type_name: String,
    pub count: u64,
}

/// What `platoon bag info` prints: the bag's time span and topics with counts.
#[derive(Debug, Clone, PartialEq)]
pub struct BagInfo {
    pub messages: u64,
    /// First and last message times [ns].
    pub start_ns: u64,
    pub end_ns: u64,
    pub topics: Vec<TopicInfo>,
}

impl BagInfo {
    pub fn duration_s(&self) -> f64 {
        self.end_ns.saturating_sub(self.start_ns) as f64 / 1e9
    }
}

/// Reads the summary section of a finished bag.
pub fn info(path: &Path) -> Result<BagInfo, BagError> {
    let err = |message: String| BagError::Write { path: path.to_owned(), message };
    let bytes = std::fs::read(path).map_err(|source| BagError::Read { path: path.to_owned(), source })?;
    let summary = mcap::Summary::read(&bytes)
        .map_err(|e| err(format!("not a readable MCAP file: {e}")))?
        .ok_or_else(|| err("no summary section (an unfinished recording)".into()))?;
    let stats = summary.stats.ok_or_else(|| err("no statistics record".into()))?;
    let mut topics: Vec<TopicInfo> = summary
        .channels
        .iter()
        .map(|(id, ch)| TopicInfo {
            topic: ch.topic.clone(),
            type_name: ch.schema.as_ref().map_or_else(String::new, |s| s.name.clone()),
            count: stats.channel_message_counts.get(id).copied().unwrap_or(0),
        })
        .collect();
    topics.sort_by(|a, b| a.topic.cmp(&b.topic));
    Ok(BagInfo { messages: stats.message_count, start_ns: stats.message_start_time, end_ns: stats.message_end_time, topics })
}
