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
