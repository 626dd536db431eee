//! Messages as the bytes on the wire, for recording and playback: a bag stores what was
//! received and a player sends what was stored, without decoding either. ros2-client has
//! no untyped publisher or subscription, so these are RustDDS readers and writers with an
//! adapter that keeps the serialized payload.

use ros2_client::QosProfile;
use rustdds::no_key::{Decode, DefaultDecoder, DeserializerAdapter, SerializerAdapter};
use rustdds::RepresentationIdentifier;

/// One serialized message: the 4-byte encapsulation header (`00 01 00 00` for
/// little-endian CDR) followed by the CDR body, as ROS 2 bags store it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawMessage(pub Vec<u8>);

#[derive(Debug, thiserror::Error)]
pub enum RawError {
    #[error("a serialized message must start with the little-endian CDR header 00 01 00 00; it starts with {0:02x?}")]
    NotLittleEndianCdr(Vec<u8>),
}

pub struct RawAdapter;

#[derive(Clone)]
pub struct RawDecoder;

const ENCODINGS: [RepresentationIdentifier; 2] = [RepresentationIdentifier::CDR_LE, RepresentationIdentifier::CDR_BE];

impl DeserializerAdapter<RawMessage> for RawAdapter {
    type Error = RawError;
    type Decoded = RawMessage;

    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &ENCODINGS
    }

    fn transform_decoded(decoded: RawMessage) -> RawMessage {
        decoded
    }
}

impl DefaultDecoder<RawMessage> for RawAdapter {
    type Decoder = RawDecoder;
    const DECODER: RawDecoder = RawDecoder;
}

impl<'de> Decode<'de, RawMessage> for RawDecoder {
    type Error = RawError;

    fn decode_bytes(self, input_bytes: &'de [u8], encoding: RepresentationIdentifier) -> Result<RawMessage, RawError> {
        // RustDDS hands over the body and the representation; the options half of the
        // header is always zero for ROS 2 peers.
        let mut bytes = Vec::with_capacity(input_bytes.len() + 4);
        bytes.extend_from_slice(&encoding.to_bytes());
        bytes.extend_from_slice(&[0, 0]);
        bytes.extend_from_slice(input_bytes);
        Ok(RawMessage(bytes))
    }
}

impl SerializerAdapter<RawMessage> for RawAdapter {
    type Error = RawError;

    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }

    fn to_bytes(value: &RawMessage) -> Result<rustdds::bytes::Bytes, RawError> {
        match value.0.get(..4) {
            Some([0, 1, 0, 0]) => Ok(rustdds::bytes::Bytes::copy_from_slice(&value.0[4..])),
            other => Err(RawError::NotLittleEndianCdr(other.unwrap_or(&value.0).to_vec())),
        }
    }
}

pub type RawReader = rustdds::no_key::SimpleDataReader<RawMessage, RawAdapter>;
pub type RawWriter = rustdds::no_key::DataWriter<RawMessage, RawAdapter>;

/// The DDS type name `pkg::msg::dds_::Type_` as `pkg/msg/Type`, if it is a ROS 2 one.
pub fn ros_type_name(dds_type: &str) -> Option<String> {
    let (package, rest) = dds_type.split_once("::msg::dds_::")?;
    Some(format!("{package}/msg/{}", rest.strip_suffix('_')?))
}

/// The DDS topic name of ROS 2 topic `/a/b` (`rt/a/b`).
pub fn dds_topic_name(topic: &str) -> String {
    format!("rt{topic}")
}

/// The ROS 2 topic of DDS topic `rt/a/b`, if it is a ROS 2 topic (not a service).
pub fn ros_topic_name(dds_topic: &str) -> Option<String> {
    dds_topic.strip_prefix("rt/").map(|t| format!("/{t}"))
}

/// A history deep enough for a slow disk or a busy moment of the reader.
const DEEP_HISTORY: ros2_client::qos::History = ros2_client::qos::History::KeepLast { depth: 10_000 };

/// QoS for a member of the run that observes a topic offered with `offered` and must lose
/// nothing the writer keeps (the launcher): the offered reliability and durability, and a
/// deep history.
pub fn observer_qos(offered: &QosProfile) -> QosProfile {
    QosProfile { history: DEEP_HISTORY, ..offered.clone() }
}

/// QoS for a passive reader (the recorder) of a topic offered with `offered`: best effort
/// where the topic is volatile, so that a reader that dies or falls behind never holds a
/// reliable writer back (RustDDS 0.15.1 keeps every sample a matched reliable reader has
/// not acknowledged, up to 8192, and then blocks the writer until that reader's
/// participant lease of 50 s runs out). A latched topic keeps its reliability, for the
/// value a late joiner needs, written rarely. What a best-effort reader misses shows as a
/// gap in the writer's sequence numbers (`SequenceGaps`).
pub fn passive_qos(offered: &QosProfile) -> QosProfile {
    let reliability = match offered.durability {
        ros2_client::qos::Durability::Volatile => ros2_client::qos::Reliability::BestEffort,
        _ => offered.reliability,
    };
    QosProfile { reliability, history: DEEP_HISTORY, ..offered.clone() }
}

/// Messages missed by a best-effort reader: gaps in each writer's sequence numbers from
/// the first message it was seen to write.
#[derive(Debug, Default)]
pub struct SequenceGaps {
    last: std::collections::HashMap<rustdds::GUID, i64>,
}

impl SequenceGaps {
    /// Takes in the sequence number of a message of `writer`; returns how many were missed
    /// just before it.
    pub fn note(&mut self, writer: rustdds::GUID, sequence: i64) -> u64 {
        let last = self.last.entry(writer).or_insert(sequence - 1);
        let missed = (sequence - *last - 1).max(0) as u64;
        *last = (*last).max(sequence);
        missed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_gaps_count_what_a_writer_sent_and_the_reader_missed() {
        let (a, b) = (rustdds::GUID::new_participant_guid(), rustdds::GUID::new_participant_guid());
        let mut gaps = SequenceGaps::default();
        // Joined at 7; 9 and 10 missed; a late 8 is no gap; b has its own numbers.
        let missed: Vec<u64> = [(a, 7), (a, 8), (a, 11), (b, 1), (a, 8), (b, 2), (a, 12)].iter().map(|&(w, s)| gaps.note(w, s)).collect();
        assert_eq!(missed, [0, 0, 2, 0, 0, 0, 0]);
    }

    #[test]
    fn names_round_trip() {
        assert_eq!(ros_type_name("platoon_msgs::msg::dds_::PlatoonState_").as_deref(), Some("platoon_msgs/msg/PlatoonState"));
        assert_eq!(ros_type_name("rcl_interfaces::srv::dds_::GetParameters_Request_"), None);
        assert_eq!(ros_topic_name(&dds_topic_name("/p/platoon/state")).as_deref(), Some("/p/platoon/state"));
        assert_eq!(ros_topic_name("rq/node/get_parametersRequest"), None);
    }

    #[test]
    fn bytes_pass_through_unchanged() {
        let body = [7u8, 0, 0, 0, 1, 2];
        let msg = RawDecoder.decode_bytes(&body, RepresentationIdentifier::CDR_LE).unwrap();
        assert_eq!(msg.0, [0, 1, 0, 0, 7, 0, 0, 0, 1, 2]);
        assert_eq!(&RawAdapter::to_bytes(&msg).unwrap()[..], &body);
        let big_endian = RawDecoder.decode_bytes(&body, RepresentationIdentifier::CDR_BE).unwrap();
        assert!(RawAdapter::to_bytes(&big_endian).is_err());
        assert!(RawAdapter::to_bytes(&RawMessage(vec![0, 1])).is_err());
    }
}
