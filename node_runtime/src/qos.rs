//! QoS per topic kind. The choice, documented in the README:
//! - states, references, commands, residuals: reliable, volatile, keep last 10. Lockstep
//!   needs every message of every step; a late joiner needs no history because every step
//!   carries the full state.
//! - learner status: reliable, transient local, keep last 1, so a late joiner sees the
//!   model in use.
//! - `/clock`: best effort, keep last 1, as ROS 2 publishes it.
//! - `/diagnostics`: reliable, volatile, keep last 10 (the ROS 2 default profile).

use platoon_msgs::{Clock, DiagnosticArray, LearnerStatus, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection, RosMessage};
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::QosProfile;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TopicKind {
    /// State, reference, command, residual: every message matters.
    Data,
    /// Latest value wins, kept for late joiners.
    Latched,
    /// `/clock`.
    Clock,
    /// `/diagnostics`.
    Diagnostics,
}

impl TopicKind {
    pub fn qos(self) -> QosProfile {
        let reliable = Reliability::Reliable { when_full: WhenFull::DEFAULT };
        let (reliability, durability, depth) = match self {
            TopicKind::Data | TopicKind::Diagnostics => (reliable, Durability::Volatile, 10),
            TopicKind::Latched => (reliable, Durability::TransientLocal, 1),
            TopicKind::Clock => (Reliability::BestEffort, Durability::Volatile, 1),
        };
        QosProfile { reliability, durability, history: History::KeepLast { depth }, ..QosProfile::publisher_default() }
    }
}

/// The topics of the platoon pipeline: name (relative ones resolve in the node's
/// namespace), ROS 2 type and kind.
pub const PLATOON_TOPICS: &[(&str, &str, TopicKind)] = &[
    ("platoon/state", PlatoonState::TYPE_NAME, TopicKind::Data),
    ("platoon/reference", PlatoonReference::TYPE_NAME, TopicKind::Data),
    ("platoon/physics_command", PlatoonCommand::TYPE_NAME, TopicKind::Data),
    ("platoon/residual", ResidualCorrection::TYPE_NAME, TopicKind::Data),
    ("platoon/learner_status", LearnerStatus::TYPE_NAME, TopicKind::Latched),
    ("/clock", Clock::TYPE_NAME, TopicKind::Clock),
    ("/diagnostics", DiagnosticArray::TYPE_NAME, TopicKind::Diagnostics),
];
