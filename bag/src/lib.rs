//! Recording platoon runs as MCAP files that ROS 2 tools read (rosbag2's `ros2` profile):
//! one `ros2msg` schema per type with the full definition text including dependencies,
//! `cdr` messages with the 4-byte encapsulation header, `offered_qos_profiles` and
//! `topic_type_hash` metadata per channel, zstd-compressed chunks.

pub mod recorder;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use platoon_msgs::RosMessage;

/// What is wrong with a bag that does not read to its end: three findings, each with the
/// exit code the tools end with.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "kind", content = "reason", rename_all = "snake_case")]
pub enum Finding {
    /// It ends after a whole record without its summary and footer: a recording that was
    /// not closed (its recorder killed). What it holds is sound.
    Unfinished(String),
    /// It ends inside a record: cut off.
    Truncated(String),
    /// A checksum does not match, or a record cannot be read where the file goes on or
    /// ends as a closed bag does: its contents cannot be trusted.
    Corrupt(String),
}

impl Finding {
    /// 3 unfinished, 4 truncated, 5 corrupt (0 is a sound, closed bag).
    pub fn exit_code(&self) -> i32 {
        match self {
            Finding::Unfinished(_) => 3,
            Finding::Truncated(_) => 4,
            Finding::Corrupt(_) => 5,
        }
    }

    pub fn kind(&self) -> &'static str {
        match self {
            Finding::Unfinished(_) => "unfinished",
            Finding::Truncated(_) => "truncated",
            Finding::Corrupt(_) => "corrupt",
        }
    }
}

impl std::fmt::Display for Finding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (Finding::Unfinished(reason) | Finding::Truncated(reason) | Finding::Corrupt(reason)) = self;
        write!(f, "{}: {reason}", self.kind())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: cannot create the bag: {source}")]
    Create { path: PathBuf, source: std::io::Error },
    #[error("{path}: the bag exists already; give another name, or allow overwriting it")]
    Exists { path: PathBuf },
    #[error("{path}: cannot read: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Write { path: PathBuf, message: String },
    #[error("message type {type_name}: its definition or that of {missing} is unknown")]
    Schema { type_name: String, missing: String },
    #[error("{path}: {topic}: message {index} is not a valid {type_name}: {message}")]
    Decode { path: PathBuf, topic: String, index: usize, type_name: String, message: String },
    #[error("{path}: {what} would hold {declared_bytes} bytes uncompressed, above the limit of {limit_bytes} bytes: refused (a bag is read into memory)")]
    TooLarge { path: PathBuf, what: String, declared_bytes: u64, limit_bytes: u64 },
}

/// The most one chunk of a bag may hold uncompressed [bytes]. Chunks are decompressed into
/// memory, and a few hundred kilobytes of zstd can claim gigabytes.
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;
/// The most the chunks of a bag may hold uncompressed together [bytes]: a bag is read into
/// memory whole.
pub const MAX_UNCOMPRESSED_BYTES: u64 = 2 << 30;

/// Refuses a bag whose chunks claim more than [`MAX_CHUNK_BYTES`] each or
/// [`MAX_UNCOMPRESSED_BYTES`] together, before any is decompressed. A chunk cannot give more
/// than it claims: the reader stops at the claimed size.
fn check_uncompressed_sizes(path: &Path, bytes: &[u8]) -> Result<(), BagError> {
    let Ok(records) = mcap::read::LinearReader::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into()) else { return Ok(()) };
    let too_large = |what: String, declared_bytes: u64, limit_bytes: u64| BagError::TooLarge { path: path.to_owned(), what, declared_bytes, limit_bytes };
    let mut total = 0u64;
    let chunks = records.map_while(Result::ok).filter_map(|r| if let mcap::records::Record::Chunk { header, .. } = r { Some(header) } else { None });
    for (i, header) in chunks.enumerate() {
        if header.uncompressed_size > MAX_CHUNK_BYTES {
            return Err(too_large(format!("chunk {i}"), header.uncompressed_size, MAX_CHUNK_BYTES));
        }
        total = total.saturating_add(header.uncompressed_size);
        if total > MAX_UNCOMPRESSED_BYTES {
            return Err(too_large(format!("chunks 0..={i}"), total, MAX_UNCOMPRESSED_BYTES));
        }
    }
    Ok(())
}

/// Types a `.msg` text refers to, as full names (`pkg/msg/Type`).
fn dependencies(own_package: &str, text: &str) -> Vec<String> {
    let primitive = |t: &str| {
        matches!(
            t,
            "bool"
                | "byte"
                | "char"
                | "float32"
                | "float64"
                | "int8"
                | "uint8"
                | "int16"
                | "uint16"
                | "int32"
                | "uint32"
                | "int64"
                | "uint64"
                | "string"
                | "wstring"
        )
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

/// QoS of a topic as rosbag2 records it in `offered_qos_profiles` (history 1 = keep last,
/// reliability 1 = reliable / 2 = best effort, durability 1 = transient local / 2 = volatile).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordedQos {
    pub reliable: bool,
    pub transient_local: bool,
    /// Keep-last depth [messages].
    pub depth: usize,
}

/// The part of one `offered_qos_profiles` entry this crate reads back.
#[derive(serde::Deserialize)]
struct QosEntry {
    #[serde(default)]
    depth: usize,
    reliability: u8,
    durability: u8,
}

impl RecordedQos {
    /// What a bag stores of `q`.
    pub fn of(q: &ros2_client::QosProfile) -> Self {
        use ros2_client::qos::{Durability, History, Reliability};
        Self {
            reliable: matches!(q.reliability, Reliability::Reliable { .. }),
            transient_local: matches!(q.durability, Durability::TransientLocal),
            depth: match q.history {
                History::KeepLast { depth } => depth,
                History::KeepAll => 0,
            },
        }
    }

    fn yaml(&self) -> String {
        format!(
            "- history: 1\n  depth: {}\n  reliability: {}\n  durability: {}\n  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n  avoid_ros_namespace_conventions: false",
            self.depth,
            if self.reliable { 1 } else { 2 },
            if self.transient_local { 1 } else { 2 },
        )
    }

    /// The first profile of an `offered_qos_profiles` text, as rosbag2 writes it.
    pub fn parse(yaml: &str) -> Result<Self, String> {
        let entries: Vec<QosEntry> = serde_yaml_ng::from_str(yaml).map_err(|e| format!("offered_qos_profiles: {e}"))?;
        let e = entries.first().ok_or("offered_qos_profiles: no profile")?;
        Ok(Self { reliable: e.reliability == 1, transient_local: e.durability == 1, depth: e.depth.max(1) })
    }
}

fn write_error(path: &Path, e: mcap::McapError) -> BagError {
    // The I/O cause (e.g. "No space left on device") is in the source chain.
    let mut message = format!("MCAP write failed: {e}");
    let mut source = std::error::Error::source(&e);
    while let Some(s) = source {
        message.push_str(&format!(": {s}"));
        source = s.source();
    }
    BagError::Write { path: path.to_owned(), message }
}

/// A file that knows how large it has grown (the furthest byte written), so that a writer
/// can ask its size without a `stat` per message.
struct Sized {
    file: File,
    position: u64,
    size: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl std::io::Write for Sized {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.position += n as u64;
        self.size.fetch_max(self.position, std::sync::atomic::Ordering::Relaxed);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl std::io::Seek for Sized {
    fn seek(&mut self, to: std::io::SeekFrom) -> std::io::Result<u64> {
        self.position = self.file.seek(to)?;
        Ok(self.position)
    }
}

/// The MCAP metadata record that says what a run was: its `title` (controller and scenario),
/// which `platoon bag plot` titles the run's figures with.
pub const RUN_METADATA: &str = "platoon_run";

/// A bag being written. Messages are counted per topic; `finish` writes the summary.
pub struct BagWriter {
    path: PathBuf,
    mcap: mcap::Writer<BufWriter<Sized>>,
    /// Bytes in the file so far (what the write buffer still holds not counted).
    size: std::sync::Arc<std::sync::atomic::AtomicU64>,
    schemas: BTreeMap<String, u16>,
    channels: BTreeMap<String, u16>,
    sequence: u32,
    /// Messages written since the last [`BagWriter::flush`].
    unflushed: u64,
    /// Messages written per topic.
    pub counts: BTreeMap<String, u64>,
}

/// How chunks are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    #[default]
    Zstd,
    Lz4,
    None,
}

/// How a [`BagWriter`] writes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WriterOptions {
    /// Uncompressed size at which a chunk is closed, compressed and written [bytes]; a
    /// writer killed mid-run leaves every completed chunk readable.
    pub chunk_size_bytes: u64,
    /// Replace an existing file; by default it is refused, as `ros2 bag record` refuses an
    /// existing bag.
    pub overwrite: bool,
    pub compression: Compression,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self { chunk_size_bytes: 256 * 1024, overwrite: false, compression: Compression::Zstd }
    }
}

impl BagWriter {
    /// Creates `path` as `options` say.
    pub fn create(path: &Path, options: WriterOptions) -> Result<Self, BagError> {
        let overwrite = options.overwrite;
        let file = std::fs::OpenOptions::new().write(true).create_new(!overwrite).create(overwrite).truncate(overwrite).open(path).map_err(|source| {
            if source.kind() == std::io::ErrorKind::AlreadyExists {
                BagError::Exists { path: path.to_owned() }
            } else {
                BagError::Create { path: path.to_owned(), source }
            }
        })?;
        let size = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let mcap = mcap::WriteOptions::new()
            .profile("ros2")
            .library("platoon_bag")
            .compression(match options.compression {
                Compression::Zstd => Some(mcap::Compression::Zstd),
                Compression::Lz4 => Some(mcap::Compression::Lz4),
                Compression::None => None,
            })
            .chunk_size(Some(options.chunk_size_bytes))
            .create(BufWriter::new(Sized { file, position: 0, size: size.clone() }))
            .map_err(|e| write_error(path, e))?;
        let mut this =
            Self { path: path.to_owned(), mcap, size, schemas: BTreeMap::new(), channels: BTreeMap::new(), sequence: 0, unflushed: 0, counts: BTreeMap::new() };
        // The header reaches the disk now, so an unwritable file fails here, not mid-run.
        this.mcap.flush().map_err(|e| this.write_err(e))?;
        Ok(this)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file's size so far [bytes], as on disk: the write buffer's bytes not counted.
    pub fn size_bytes(&self) -> u64 {
        self.size.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn write_err(&self, e: mcap::McapError) -> BagError {
        write_error(&self.path, e)
    }

    /// The channel of `topic`, created with the schema of `type_name` on first use.
    fn channel(&mut self, topic: &str, type_name: &str, qos: RecordedQos) -> Result<u16, BagError> {
        if let Some(&c) = self.channels.get(topic) {
            return Ok(c);
        }
        let schema = match self.schemas.get(type_name) {
            Some(&s) => s,
            None => {
                let text = schema_text(type_name)?;
                let id = self.mcap.add_schema(type_name, "ros2msg", text.as_bytes()).map_err(|e| self.write_err(e))?;
                self.schemas.insert(type_name.to_owned(), id);
                id
            }
        };
        let mut metadata = BTreeMap::from([("offered_qos_profiles".to_owned(), qos.yaml())]);
        if let Some(hash) = platoon_msgs::type_hash::type_hash(type_name) {
            metadata.insert("topic_type_hash".to_owned(), hash);
        }
        let id = self.mcap.add_channel(schema, topic, "cdr", &metadata).map_err(|e| self.write_err(e))?;
        self.channels.insert(topic.to_owned(), id);
        Ok(id)
    }

    /// Writes one serialized message (encapsulation header included) of `type_name`
    /// received on `topic`, logged at `log_time_ns` and published at `publish_time_ns` [ns].
    pub fn write_raw(&mut self, topic: &str, type_name: &str, qos: RecordedQos, data: &[u8], log_time_ns: u64, publish_time_ns: u64) -> Result<(), BagError> {
        let channel = self.channel(topic, type_name, qos)?;
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader { channel_id: channel, sequence: self.sequence, log_time: log_time_ns, publish_time: publish_time_ns };
        self.mcap.write_to_known_channel(&header, data).map_err(|e| self.write_err(e))?;
        *self.counts.entry(topic.to_owned()).or_default() += 1;
        self.unflushed += 1;
        Ok(())
    }

    /// Writes `msg` on `topic` (CDR, little-endian), logged at `log_time_ns` and published
    /// at its stamp (the log time for a message without one) [ns].
    pub fn write<M: RosMessage + serde::Serialize>(&mut self, topic: &str, qos: RecordedQos, msg: &M, log_time_ns: u64) -> Result<(), BagError> {
        let mut data = vec![0, 1, 0, 0];
        data.extend(
            cdr_encoding::to_vec::<M, byteorder::LittleEndian>(msg)
                .map_err(|e| BagError::Write { path: self.path.clone(), message: format!("{topic}: cannot encode {}: {e}", M::TYPE_NAME) })?,
        );
        let stamp = stamp_ns(M::TYPE_NAME, &data).unwrap_or(log_time_ns);
        self.write_raw(topic, M::TYPE_NAME, qos, &data, log_time_ns, stamp)
    }

    /// Closes the current chunk and pushes it to the file, if anything was written since
    /// the last flush: what is on disk is then readable even if the process dies.
    pub fn flush(&mut self) -> Result<(), BagError> {
        if self.unflushed > 0 {
            self.mcap.flush().map_err(|e| self.write_err(e))?;
            self.unflushed = 0;
        }
        Ok(())
    }

    /// Writes the [`RUN_METADATA`] record with `title`.
    pub fn write_run_title(&mut self, title: &str) -> Result<(), BagError> {
        let metadata = mcap::records::Metadata { name: RUN_METADATA.to_owned(), metadata: BTreeMap::from([("title".to_owned(), title.to_owned())]) };
        self.mcap.write_metadata(&metadata).map_err(|e| self.write_err(e))
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<BTreeMap<String, u64>, BagError> {
        self.mcap.finish().map_err(|e| self.write_err(e))?;
        Ok(self.counts)
    }
}

/// The time a message carries, for types that start with a `std_msgs/Header` or a
/// `builtin_interfaces/Time` (stamped messages and `/clock`) [ns].
pub fn stamp_ns(type_name: &str, data: &[u8]) -> Option<u64> {
    let first_field = platoon_msgs::definition_of(type_name)?
        .lines()
        .map(|l| l.split('#').next().unwrap_or_default().trim())
        .find(|l| !l.is_empty() && !l.contains('='))?
        .split_whitespace()
        .next()?;
    if !matches!(first_field, "std_msgs/Header" | "builtin_interfaces/Time") {
        return None;
    }
    let sec = i32::from_le_bytes(data.get(4..8)?.try_into().ok()?);
    let nanosec = u32::from_le_bytes(data.get(8..12)?.try_into().ok()?);
    u64::try_from(i64::from(sec) * 1_000_000_000 + i64::from(nanosec)).ok()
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
    fn qos_profiles_read_back_as_written() {
        for q in [RecordedQos { reliable: true, transient_local: true, depth: 1 }, RecordedQos { reliable: false, transient_local: false, depth: 10 }] {
            assert_eq!(RecordedQos::parse(&q.yaml()).unwrap(), q);
        }
        assert!(RecordedQos::parse("not: [a list").is_err());
    }

    #[test]
    fn stamps_come_from_the_header_or_the_clock_field() {
        // Encapsulation header, then sec = 3, nanosec = 500: the first field of a Header and of
        // a Clock alike.
        let data = [&[0u8, 1, 0, 0][..], &3i32.to_le_bytes(), &500u32.to_le_bytes(), &[0u8; 8]].concat();
        assert_eq!(stamp_ns("platoon_msgs/msg/PlatoonState", &data), Some(3_000_000_500));
        assert_eq!(stamp_ns("rosgraph_msgs/msg/Clock", &data), Some(3_000_000_500));
        // Log's constants come before its stamp; a KeyValue has none.
        assert_eq!(stamp_ns("rcl_interfaces/msg/Log", &data), Some(3_000_000_500));
        assert_eq!(stamp_ns("diagnostic_msgs/msg/KeyValue", &data), None);
        assert_eq!(stamp_ns("platoon_msgs/msg/PlatoonState", &data[..6]), None);
    }

    #[test]
    fn a_bag_cut_between_two_chunks_is_read_as_unfinished() {
        let path = std::env::temp_dir().join(format!("platoon_bag_cut_{}.mcap", std::process::id()));
        let mut writer = BagWriter::create(&path, WriterOptions { chunk_size_bytes: 1 << 16, ..Default::default() }).unwrap();
        let clock = [&[0u8, 1, 0, 0][..], &1i32.to_le_bytes(), &0u32.to_le_bytes()].concat();
        let qos = RecordedQos { reliable: true, transient_local: false, depth: 10 };
        for _ in 0..3 {
            writer.write_raw("/clock", "rosgraph_msgs/msg/Clock", qos, &clock, 1, 1).unwrap();
        }
        writer.flush().unwrap();
        // What a recorder killed now leaves: whole records, no footer.
        let cut = Bag::open(&path).unwrap();
        assert_eq!(cut.messages.len(), 3);
        assert!(matches!(&cut.finding, Some(Finding::Unfinished(t)) if t.contains("no footer after 3 messages")), "{:?}", cut.finding);
        writer.finish().unwrap();
        let whole = Bag::open(&path).unwrap();
        assert_eq!((whole.messages.len(), whole.finding), (3, None));
        std::fs::remove_file(&path).ok();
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
    /// The file's size [bytes].
    pub size_bytes: u64,
    /// How its chunks are compressed (`zstd`, `lz4`, `none`), each kind once.
    pub compression: Vec<String>,
    pub messages: u64,
    /// First and last message times [ns].
    pub start_ns: u64,
    pub end_ns: u64,
    pub topics: Vec<TopicInfo>,
    /// Why the bag does not read to its end, if it does not.
    pub finding: Option<Finding>,
}

impl BagInfo {
    pub fn duration_s(&self) -> f64 {
        self.end_ns.saturating_sub(self.start_ns) as f64 / 1e9
    }
}

/// What a bag holds, from reading every message (checksums verified): a summary section is
/// not trusted over the records it summarizes.
pub fn info(path: &Path) -> Result<BagInfo, BagError> {
    let bag = Bag::open(path)?;
    let mut topics: Vec<TopicInfo> = bag
        .channels
        .iter()
        .enumerate()
        .map(|(i, c)| TopicInfo {
            topic: c.topic.clone(),
            type_name: c.type_name.clone(),
            count: bag.messages.iter().filter(|m| m.channel == i).count() as u64,
        })
        .collect();
    topics.sort_by(|a, b| a.topic.cmp(&b.topic));
    let times = || bag.messages.iter().map(|m| m.log_time_ns);
    let bytes = std::fs::read(path).map_err(|source| BagError::Read { path: path.to_owned(), source })?;
    let mut compression: Vec<String> = Vec::new();
    if let Ok(records) = mcap::read::LinearReader::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into()) {
        for header in records.map_while(Result::ok).filter_map(|r| if let mcap::records::Record::Chunk { header, .. } = r { Some(header) } else { None }) {
            let kind = if header.compression.is_empty() { "none".to_owned() } else { header.compression };
            if !compression.contains(&kind) {
                compression.push(kind);
            }
        }
    }
    Ok(BagInfo {
        size_bytes: bytes.len() as u64,
        compression,
        messages: bag.messages.len() as u64,
        start_ns: times().min().unwrap_or(0),
        end_ns: times().max().unwrap_or(0),
        topics,
        finding: bag.finding,
    })
}

/// Whether the records of `bytes`, read whole without looking into chunks, stop short: the
/// file was cut inside its last record (a read error within records that are whole is
/// damage instead).
fn ends_inside_a_record(bytes: &[u8]) -> bool {
    match mcap::read::LinearReader::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into()) {
        Ok(mut records) => records.any(|r| r.is_err()),
        Err(_) => true,
    }
}

/// One channel of a bag.
#[derive(Debug, Clone, PartialEq)]
pub struct BagChannel {
    pub topic: String,
    pub type_name: String,
    /// The type's definition as the bag's schema gives it (`ros2msg` text).
    pub definition: String,
    /// The QoS it was offered with (`offered_qos_profiles`).
    pub qos: RecordedQos,
}

/// One message of a bag: the channel index and the serialized bytes as recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct BagMessage {
    pub channel: usize,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: Vec<u8>,
}

/// A whole bag in memory, in file order. A recording that ended without its summary (the
/// recorder was killed) is read up to its last complete record.
#[derive(Debug, Clone)]
pub struct Bag {
    pub path: PathBuf,
    pub channels: Vec<BagChannel>,
    pub messages: Vec<BagMessage>,
    /// Its metadata records by name, each a map (the last of a name wins).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Why it does not read to its end, if it does not: the messages are those before.
    pub finding: Option<Finding>,
}

impl Bag {
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let err = |message: String| BagError::Write { path: path.to_owned(), message };
        let bytes = std::fs::read(path).map_err(|source| BagError::Read { path: path.to_owned(), source })?;
        if !bytes.starts_with(mcap::MAGIC) {
            return Err(err("not an MCAP file (it does not start with the MCAP magic bytes)".into()));
        }
        check_uncompressed_sizes(path, &bytes)?;
        let options = mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs;
        let stream = mcap::MessageStream::new_with_options(&bytes, options).map_err(|e| err(format!("not an MCAP file: {e}")))?;
        let closed = bytes.len() >= 2 * mcap::MAGIC.len() && bytes.ends_with(mcap::MAGIC);
        // Metadata records lie between chunks: a pass over the records, up to the first
        // unreadable one.
        let metadata = mcap::read::LinearReader::new_with_options(&bytes, options)
            .map(|records| {
                records
                    .map_while(Result::ok)
                    .filter_map(|r| match r {
                        mcap::records::Record::Metadata(m) => Some((m.name, m.metadata)),
                        _ => None,
                    })
                    .collect()
            })
            .unwrap_or_default();
        let mut bag = Bag { path: path.to_owned(), channels: Vec::new(), messages: Vec::new(), metadata, finding: None };
        let mut index: BTreeMap<u16, usize> = BTreeMap::new();
        for m in stream {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    let after = bag.messages.len();
                    let checksum = matches!(e, mcap::McapError::BadChunkCrc { .. } | mcap::McapError::BadDataCrc { .. });
                    bag.finding = Some(if !closed && !checksum && ends_inside_a_record(&bytes) {
                        Finding::Truncated(format!("the file ends inside a record after {after} messages ({e})"))
                    } else {
                        Finding::Corrupt(format!("unreadable after {after} messages: {e}"))
                    });
                    break;
                }
            };
            let channel = match index.get(&m.channel.id) {
                Some(&c) => c,
                None => {
                    let qos = match m.channel.metadata.get("offered_qos_profiles") {
                        Some(y) => RecordedQos::parse(y).map_err(|e| err(format!("topic {}: {e}", m.channel.topic)))?,
                        None => RecordedQos { reliable: true, transient_local: false, depth: 10 },
                    };
                    let (type_name, definition) =
                        m.channel.schema.as_ref().map_or_else(Default::default, |s| (s.name.clone(), String::from_utf8_lossy(&s.data).into_owned()));
                    bag.channels.push(BagChannel { topic: m.channel.topic.clone(), type_name, definition, qos });
                    index.insert(m.channel.id, bag.channels.len() - 1);
                    bag.channels.len() - 1
                }
            };
            bag.messages.push(BagMessage { channel, log_time_ns: m.log_time, publish_time_ns: m.publish_time, data: m.data.into_owned() });
        }
        // A recorder killed between two chunks leaves a file of whole records: the stream
        // reads cleanly, and only the missing end magic tells it is unfinished.
        if bag.finding.is_none() && !closed {
            bag.finding = Some(Finding::Unfinished(format!("no footer after {} messages: a recording not closed", bag.messages.len())));
        }
        Ok(bag)
    }

    /// What the run recorded is, where the bag says ([`RUN_METADATA`]).
    pub fn run_title(&self) -> Option<&str> {
        self.metadata.get(RUN_METADATA)?.get("title").map(String::as_str)
    }

    /// The channel index of `topic`.
    pub fn channel_of(&self, topic: &str) -> Option<usize> {
        self.channels.iter().position(|c| c.topic == topic)
    }

    /// Every message of `topic` decoded as `M`, in file order; an unknown topic gives none.
    pub fn decode<M: RosMessage + serde::de::DeserializeOwned>(&self, topic: &str) -> Result<Vec<M>, BagError> {
        let Some(channel) = self.channel_of(topic) else { return Ok(Vec::new()) };
        let bad = |index: usize, message: String| BagError::Decode {
            path: self.path.clone(),
            topic: topic.to_owned(),
            index,
            type_name: M::TYPE_NAME.to_owned(),
            message,
        };
        if self.channels[channel].type_name != M::TYPE_NAME {
            return Err(bad(0, format!("the topic's type is {}", self.channels[channel].type_name)));
        }
        // A bag of an older definition of the type fails at its first message; say why.
        let other_definition = schema_text(M::TYPE_NAME).is_ok_and(|ours| ours != self.channels[channel].definition);
        let bad = |index: usize, message: String| {
            if other_definition {
                bad(index, format!("{message}; the bag's definition of {} is not this version's (recorded by another version of platoon_msgs)", M::TYPE_NAME))
            } else {
                bad(index, message)
            }
        };
        self.messages
            .iter()
            .filter(|m| m.channel == channel)
            .enumerate()
            .map(|(i, m)| match m.data.get(..4) {
                Some([0, 1, 0, 0]) => cdr_encoding::from_bytes::<M, byteorder::LittleEndian>(&m.data[4..]).map(|(v, _)| v).map_err(|e| bad(i, e.to_string())),
                _ => Err(bad(i, "no little-endian CDR header 00 01 00 00".into())),
            })
            .collect()
    }
}
