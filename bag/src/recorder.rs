//! Parameters of `platoon_recorder` and which topics it records.

use std::path::PathBuf;

use param_schema::RangeError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Parameters of `platoon_recorder`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderParams {
    /// Bag file to write; empty writes `bags/run_<UTC date>_<time>.mcap` (the folder is
    /// created; `_2`, `_3`, ... are added where that name is taken).
    pub output: String,
    /// Replace an existing bag at `output`; by default it is refused, as `ros2 bag record`
    /// refuses one.
    pub overwrite: bool,
    /// Topics to record (names resolved in the node's namespace); empty records every topic
    /// whose message definition is known.
    pub topics: Vec<String>,
    /// Also record topics whose absolute name matches this regular expression (empty: none
    /// beyond `topics`; with `topics` empty as well, everything).
    pub topic_regex: String,
    /// Uncompressed size at which a chunk is closed, compressed and written.
    #[schemars(range(min = 1024, max = 1073741824), extend("x-unit" = "bytes"))]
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
}

impl Default for RecorderParams {
    fn default() -> Self {
        Self {
            output: String::new(),
            overwrite: false,
            topics: Vec::new(),
            topic_regex: String::new(),
            chunk_size_bytes: 256 * 1024,
            flush_period_s: 1.0,
            discovery_period_s: 0.2,
            diagnostics_period_s: 1.0,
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
        let regex = match self.topic_regex.as_str() {
            "" => None,
            r => Some(regex::Regex::new(r).map_err(|e| RangeError {
                key: "topic_regex".into(),
                value: r.to_owned(),
                allowed: format!("a regular expression ({e})"),
            })?),
        };
        Ok(Selection { topics: self.topics.iter().map(|t| resolve(t)).collect(), regex })
    }

    /// The bag to write: `output`, or the first free name under `bags/` stamped with `now`.
    pub fn output_path(&self, now: std::time::SystemTime) -> PathBuf {
        if self.output.is_empty() {
            let stamp: String = humantime::format_rfc3339_seconds(now).to_string().chars().filter(|c| c.is_ascii_digit() || *c == 'T').collect();
            let stamp = stamp.replace('T', "_");
            (1..)
                .map(|n| PathBuf::from("bags").join(if n == 1 { format!("run_{stamp}.mcap") } else { format!("run_{stamp}_{n}.mcap") }))
                .find(|p| !p.exists())
                .expect("some name is free")
        } else {
            PathBuf::from(&self.output)
        }
    }
}

/// Which topics a recorder takes.
#[derive(Debug, Clone)]
pub struct Selection {
    topics: Vec<String>,
    regex: Option<regex::Regex>,
}

impl Selection {
    pub fn records_all(&self) -> bool {
        self.topics.is_empty() && self.regex.is_none()
    }

    /// Whether the absolute `topic` is recorded.
    pub fn matches(&self, topic: &str) -> bool {
        self.records_all() || self.topics.iter().any(|t| t == topic) || self.regex.as_ref().is_some_and(|r| r.is_match(topic))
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

    #[test]
    fn default_output_is_a_stamped_file_under_bags() {
        let t = std::time::UNIX_EPOCH + std::time::Duration::from_secs(1_800_000_000);
        assert_eq!(RecorderParams::default().output_path(t), PathBuf::from("bags/run_20270115_080000.mcap"));
        let named = RecorderParams { output: "x.mcap".into(), ..Default::default() };
        assert_eq!(named.output_path(t), PathBuf::from("x.mcap"));
    }
}
