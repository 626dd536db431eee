//! Parameters of `platoon_recorder` and which topics it records.

use std::path::{Path, PathBuf};

use param_schema::RangeError;

use crate::{BagError, BagWriter, Compression, RecordedQos, WriterOptions};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Parameters of `platoon_recorder`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderParams {
    /// Bag file to write (its folder is created); empty writes
    /// `bags/run_<UTC date>_<time>.mcap`, with `_2`, `_3`, ... added where that name is taken.
    pub output: String,
    /// What the run is, written into each file's `platoon_run` metadata (`bag plot` titles
    /// its figures with it); `platoon run` gives its controller and scenario. Empty: none.
    pub title: String,
    /// Replace an existing bag at `output`; by default it is refused, as `ros2 bag record`
    /// refuses one.
    pub overwrite: bool,
    /// Topics to record (names resolved in the node's namespace); empty records every topic
    /// whose message definition is known.
    pub topics: Vec<String>,
    /// Also record topics whose absolute name matches this regular expression (empty: none
    /// beyond `topics`; with `topics` empty as well, everything).
    pub topic_regex: String,
    /// Leave out topics whose absolute name matches this regular expression (empty: none).
    pub exclude_regex: String,
    /// How chunks are compressed: zstd, lz4 or none.
    pub compression: Compression,
    /// Start a new file once the current one has this size (0: never). With splitting, the
    /// files are `<output stem>_0.mcap`, `_1`, ... as rosbag2 names them.
    #[schemars(extend("x-unit" = "bytes"))]
    pub max_bag_size_bytes: u64,
    /// Start a new file once the current one spans this much log time (0: never).
    #[schemars(range(min = 0.0, max = 1e9), extend("x-unit" = "s"))]
    pub max_bag_duration_s: f64,
    /// Uncompressed size at which a chunk is closed, compressed and written; at most what a
    /// bag's reader takes of one chunk (`platoon_bag::MAX_CHUNK_BYTES`), less room for the
    /// message that fills it.
    #[schemars(range(min = 1024, max = 134217728), extend("x-unit" = "bytes"))]
    pub chunk_size_bytes: u64,
    /// Flush policy: at least this often the open chunk is closed and written to the file,
    /// so a recorder killed with SIGKILL loses at most the messages of this period (or of
    /// `chunk_size_bytes`, whichever comes first).
    #[schemars(range(max = 3600.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub flush_period_s: f64,
    /// How often discovered topics are checked for new ones to record.
    #[schemars(range(max = 60.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub discovery_period_s: f64,
    /// Period of the counters on `/diagnostics`.
    #[schemars(range(max = 3600.0), extend("exclusiveMinimum" = 0.0, "x-unit" = "s"))]
    pub diagnostics_period_s: f64,
    /// How volatile topics are read: `offered` (as the topic is offered, as `ros2 bag
    /// record` does: a reliable writer resends what the recorder missed and waits for it,
    /// so that `bag play --rate 0` copies every message; a recorder that is killed or
    /// stops answering then holds such writers back, up to the 50 s participant lease of
    /// DDS) or `best_effort` (the recorder never sets a writer's pace; what it misses
    /// after a writer's first message is counted, and a recording with such gaps ends with
    /// an error; what a writer sent before the recorder could read it is not recorded;
    /// `platoon run` records so, holding the first step until the recorder has it).
    pub reliability: ReadReliability,
}

/// How the recorder reads volatile topics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReadReliability {
    #[default]
    Offered,
    BestEffort,
}

impl Default for RecorderParams {
    fn default() -> Self {
        Self {
            output: String::new(),
            title: String::new(),
            overwrite: false,
            topics: Vec::new(),
            topic_regex: String::new(),
            exclude_regex: String::new(),
            compression: Compression::Zstd,
            max_bag_size_bytes: 0,
            max_bag_duration_s: 0.0,
            chunk_size_bytes: 256 * 1024,
            flush_period_s: 1.0,
            discovery_period_s: 0.2,
            diagnostics_period_s: 1.0,
            reliability: ReadReliability::Offered,
        }
    }
}

impl RecorderParams {
    /// Every value within its schema's range, and a usable topic selection.
    pub fn validate(&self) -> Result<(), RangeError> {
        param_schema::check(self)?;
        self.selection(|t| t.to_owned())?;
        Ok(())
    }

    /// The topic selection, with the listed names resolved by `resolve`.
    pub fn selection(&self, resolve: impl Fn(&str) -> String) -> Result<Selection, RangeError> {
        let pattern = |key: &str, r: &str| match r {
            "" => Ok(None),
            r => {
                regex::Regex::new(r).map(Some).map_err(|e| RangeError { key: key.into(), value: r.to_owned(), allowed: format!("a regular expression ({e})") })
            }
        };
        Ok(Selection {
            topics: self.topics.iter().map(|t| resolve(t)).collect(),
            regex: pattern("topic_regex", &self.topic_regex)?,
            exclude: pattern("exclude_regex", &self.exclude_regex)?,
        })
    }

    /// How the bag's files are written.
    pub fn writer_options(&self) -> WriterOptions {
        WriterOptions { chunk_size_bytes: self.chunk_size_bytes, overwrite: self.overwrite, compression: self.compression }
    }

    /// When a new file starts: `None` for one file.
    pub fn split(&self) -> Option<Split> {
        (self.max_bag_size_bytes > 0 || self.max_bag_duration_s > 0.0).then(|| Split {
            max_size_bytes: (self.max_bag_size_bytes > 0).then_some(self.max_bag_size_bytes),
            max_duration_ns: (self.max_bag_duration_s > 0.0).then_some((self.max_bag_duration_s * 1e9) as u64),
        })
    }

    /// Creates the bag to write, its folder too: `output`, or the first name under `bags/`
    /// stamped with `now` whose file can be created (each is created only where it does not
    /// exist, so recorders started in the same second each take their own).
    pub fn create_output(&self, now: std::time::SystemTime) -> Result<(PathBuf, SplitWriter), crate::BagError> {
        let create = |path: PathBuf| {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty() && !d.exists()) {
                std::fs::create_dir_all(dir).map_err(|e| crate::BagError::Write {
                    path: path.clone(),
                    message: format!("cannot create the bag: cannot create its folder {}: {e}", dir.display()),
                })?;
            }
            SplitWriter::create(&path, self.writer_options(), self.split(), &self.title).map(|bag| (path, bag))
        };
        if !self.output.is_empty() {
            return create(PathBuf::from(&self.output));
        }
        for stem in default_stems(now) {
            match create(PathBuf::from(format!("{stem}.mcap"))) {
                Err(crate::BagError::Exists { .. }) => continue,
                other => return other,
            }
        }
        unreachable!("the default names do not end")
    }
}

/// The default names of a bag recorded at `now`, without the extension, in the order they
/// are tried: `bags/run_<UTC date>_<time>`, then with `_2`, `_3`, ...
pub fn default_stems(now: std::time::SystemTime) -> impl Iterator<Item = String> {
    let stamp: String = humantime::format_rfc3339_seconds(now).to_string().chars().filter(|c| c.is_ascii_digit() || *c == 'T').collect();
    let stamp = stamp.replace('T', "_");
    (1..).map(move |n| if n == 1 { format!("bags/run_{stamp}") } else { format!("bags/run_{stamp}_{n}") })
}

/// Which topics a recorder takes.
#[derive(Debug, Clone)]
pub struct Selection {
    topics: Vec<String>,
    regex: Option<regex::Regex>,
    exclude: Option<regex::Regex>,
}

impl Selection {
    pub fn records_all(&self) -> bool {
        self.topics.is_empty() && self.regex.is_none()
    }

    /// Whether the absolute `topic` is recorded.
    pub fn matches(&self, topic: &str) -> bool {
        let chosen = self.records_all() || self.topics.iter().any(|t| t == topic) || self.regex.as_ref().is_some_and(|r| r.is_match(topic));
        chosen && !self.exclude.as_ref().is_some_and(|r| r.is_match(topic))
    }
}

/// When a recording starts its next file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Split {
    /// Once the file on disk is this large [bytes].
    pub max_size_bytes: Option<u64>,
    /// Once a message would lie this much log time after the file's first [ns].
    pub max_duration_ns: Option<u64>,
}

/// A bag written as one file, or split into numbered files as [`Split`] says.
pub struct SplitWriter {
    base: PathBuf,
    options: WriterOptions,
    split: Option<Split>,
    /// The run's title, written into every file (empty: none).
    title: String,
    current: BagWriter,
    /// Log time of the current file's first message [ns].
    first_ns: Option<u64>,
    /// The files finished so far.
    done: Vec<PathBuf>,
}

impl SplitWriter {
    /// File `n` of a split recording of `base`: `run.mcap` gives `run_0.mcap`, `run_1.mcap`, ...
    pub fn part_path(base: &Path, n: usize) -> PathBuf {
        let stem = base.file_stem().unwrap_or_default().to_string_lossy();
        base.with_file_name(format!("{stem}_{n}.mcap"))
    }

    /// Creates the first file: `base` itself, or its part 0 when splitting; each file says
    /// it records `title` (empty: nothing).
    pub fn create(base: &Path, options: WriterOptions, split: Option<Split>, title: &str) -> Result<Self, BagError> {
        let first = if split.is_some() { Self::part_path(base, 0) } else { base.to_owned() };
        let current = Self::file(&first, options, title)?;
        Ok(Self { base: base.to_owned(), options, split, title: title.to_owned(), current, first_ns: None, done: Vec::new() })
    }

    fn file(path: &Path, options: WriterOptions, title: &str) -> Result<BagWriter, BagError> {
        let mut bag = BagWriter::create(path, options)?;
        if !title.is_empty() {
            bag.write_run_title(title)?;
        }
        Ok(bag)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        self.current.path()
    }

    /// Writes one message as [`BagWriter::write_raw`] does, in a new file first where the
    /// current one is full.
    pub fn write_raw(&mut self, topic: &str, type_name: &str, qos: RecordedQos, data: &[u8], log_time_ns: u64, publish_time_ns: u64) -> Result<(), BagError> {
        if let Some(split) = self.split {
            let too_long = split.max_duration_ns.zip(self.first_ns).is_some_and(|(max, first)| log_time_ns.saturating_sub(first) >= max);
            let too_big = split.max_size_bytes.is_some_and(|max| self.current.size_bytes() >= max);
            if too_long || too_big {
                let next = Self::file(&Self::part_path(&self.base, self.done.len() + 1), self.options, &self.title)?;
                let full = std::mem::replace(&mut self.current, next);
                self.done.push(full.path().to_owned());
                full.finish()?;
                self.first_ns = None;
            }
        }
        self.first_ns.get_or_insert(log_time_ns);
        self.current.write_raw(topic, type_name, qos, data, log_time_ns, publish_time_ns)
    }

    pub fn flush(&mut self) -> Result<(), BagError> {
        self.current.flush()
    }

    /// Closes the last file; returns every file written, in order.
    pub fn finish(self) -> Result<Vec<PathBuf>, BagError> {
        let mut files = self.done;
        files.push(self.current.path().to_owned());
        self.current.finish()?;
        Ok(files)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selection_by_list_and_pattern() {
        let p = RecorderParams { topics: vec!["platoon/state".into()], topic_regex: "^/diag".into(), ..Default::default() };
        let s = p.selection(|t| format!("/ns/{t}")).unwrap();
        assert!(s.matches("/ns/platoon/state") && s.matches("/diagnostics"));
        assert!(!s.matches("/platoon/state") && !s.matches("/ns/platoon/reference"));
        assert!(RecorderParams::default().selection(|t| t.to_owned()).unwrap().matches("/anything"));
    }

    #[test]
    fn bad_values_name_the_key_and_range() {
        let bad = RecorderParams { topic_regex: "(".into(), ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().key, "topic_regex");
        let bad = RecorderParams { flush_period_s: 0.0, ..Default::default() };
        let e = bad.validate().unwrap_err();
        assert_eq!(e.key, "flush_period_s");
        assert!(e.to_string().contains("(0, 3600] s"), "{e}");
    }

    /// `/clock` messages 0.1 s apart, as the recorder stores them.
    fn clocks(writer: &mut SplitWriter, from_s: u64, count: u64) {
        let qos = RecordedQos { reliable: true, transient_local: false, depth: 10 };
        for k in from_s * 10..from_s * 10 + count {
            let ns = k * 100_000_000;
            let data = [&[0u8, 1, 0, 0][..], &((ns / 1_000_000_000) as i32).to_le_bytes(), &((ns % 1_000_000_000) as u32).to_le_bytes()].concat();
            writer.write_raw("/clock", "rosgraph_msgs/msg/Clock", qos, &data, ns, ns).unwrap();
        }
    }

    #[test]
    fn a_split_recording_starts_a_numbered_file_at_each_limit() {
        let dir = std::env::temp_dir().join(format!("platoon_split_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // By log time: 25 s of messages in files of 10 s hold 100, 100 and 50 of them.
        let by_time = RecorderParams { max_bag_duration_s: 10.0, compression: Compression::Lz4, ..Default::default() };
        let mut w = SplitWriter::create(&dir.join("t.mcap"), by_time.writer_options(), by_time.split(), "CACC on a test").unwrap();
        clocks(&mut w, 0, 250);
        let files = w.finish().unwrap();
        assert_eq!(files, (0..3).map(|n| dir.join(format!("t_{n}.mcap"))).collect::<Vec<_>>());
        let counts: Vec<u64> = files.iter().map(|f| crate::info(f).unwrap().messages).collect();
        assert_eq!(counts, [100, 100, 50]);
        // Every file says what it records.
        for f in &files {
            assert_eq!(crate::Bag::open(f).unwrap().run_title(), Some("CACC on a test"), "{}", f.display());
        }
        assert_eq!(crate::info(&files[0]).unwrap().compression, ["lz4"]);
        // By size: with chunks of 1 KiB written as they fill, files of at least 4 KiB.
        let by_size = RecorderParams { max_bag_size_bytes: 4096, chunk_size_bytes: 1024, compression: Compression::None, ..Default::default() };
        let mut w = SplitWriter::create(&dir.join("s.mcap"), by_size.writer_options(), by_size.split(), "").unwrap();
        clocks(&mut w, 0, 2000);
        let files = w.finish().unwrap();
        assert!(files.len() > 3, "{files:?}");
        let infos: Vec<crate::BagInfo> = files.iter().map(|f| crate::info(f).unwrap()).collect();
        assert_eq!(infos.iter().map(|i| i.messages).sum::<u64>(), 2000, "no message lost at a split");
        assert!(infos[..infos.len() - 1].iter().all(|i| i.size_bytes >= 4096), "a file is closed only once full");
        assert_eq!(infos[0].compression, ["none"]);
        // One file without limits, under the name given.
        let mut w = SplitWriter::create(&dir.join("one.mcap"), WriterOptions::default(), RecorderParams::default().split(), "").unwrap();
        clocks(&mut w, 0, 10);
        assert_eq!(w.finish().unwrap(), [dir.join("one.mcap")]);
        assert_eq!(crate::Bag::open(&dir.join("one.mcap")).unwrap().run_title(), None);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn excluded_topics_are_left_out_of_any_selection() {
        let p = RecorderParams { exclude_regex: "^/rosout$".into(), ..Default::default() };
        let s = p.selection(|t| t.to_owned()).unwrap();
        assert!(s.matches("/platoon/state") && !s.matches("/rosout"));
        assert_eq!(RecorderParams { exclude_regex: "[".into(), ..Default::default() }.validate().unwrap_err().key, "exclude_regex");
    }

    #[test]
    fn default_names_are_stamped_under_bags_and_taken_in_turn() {
        let t = std::time::UNIX_EPOCH + std::time::Duration::from_secs(1_800_000_000);
        let names: Vec<String> = default_stems(t).take(3).collect();
        assert_eq!(names, ["bags/run_20270115_080000", "bags/run_20270115_080000_2", "bags/run_20270115_080000_3"]);
        let dir = std::env::temp_dir().join(format!("platoon-default-names-{}", std::process::id()));
        let named = RecorderParams { output: dir.join("x.mcap").display().to_string(), ..Default::default() };
        let (path, bag) = named.create_output(t).unwrap();
        assert_eq!(path, dir.join("x.mcap"));
        bag.finish().unwrap();
        assert!(matches!(named.create_output(t), Err(crate::BagError::Exists { .. })));
        std::fs::remove_dir_all(&dir).ok();
    }
}
