//! What every platoon node shares: the ROS 2 command line, parameter files loaded into
//! typed structs, loopback-only DDS by default, QoS per topic kind, and diagnostics.

pub mod dds_health;
pub mod diagnostics;
pub mod log;
pub mod node;
pub mod pairing;
pub mod params;
pub mod peers;
pub mod qos;
pub mod raw;
pub mod security;
pub mod stop;
pub mod writers;

pub use node::{NodeArgs, RosNode};
pub use params::{ParamError, ParamSet};
pub use qos::TopicKind;
