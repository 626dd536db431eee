//! `/diagnostics` messages.

use platoon_msgs::{DiagnosticArray, DiagnosticStatus, Header, KeyValue, Time};

/// One status of `node` at `stamp`, with key/value details.
pub fn status(node: &str, stamp: Time, level: u8, message: impl Into<String>, values: &[(&str, String)]) -> DiagnosticArray {
    DiagnosticArray {
        header: Header { stamp, frame_id: String::new() },
        status: vec![DiagnosticStatus {
            level,
            name: node.to_owned(),
            message: message.into(),
            hardware_id: String::new(),
            values: values.iter().map(|(k, v)| KeyValue { key: (*k).to_owned(), value: v.clone() }).collect(),
        }],
    }
}

/// The `q` quantile (0..=1) of `sorted` by nearest rank; NaN when empty.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}
