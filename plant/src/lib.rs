//! The plant layer: what produces the platoon state and takes the speed commands, apart
//! from any I/O. The simulated platoon ([`sim`]: equation (1), the actuator error models of
//! section 4.1, the reference scenarios), the Zumo robots ([`robots`]: link protocol,
//! odometry, the bridge's bookkeeping, an emulator), and what both plants share: the step
//! arbiter ([`arbiter`]) that decides each step what to apply, and the paper's metrics.

pub mod arbiter;
pub mod channel;
pub mod config;
pub mod manoeuvre;
pub mod metrics;
pub mod noise;
pub mod robots;
pub mod safety;
pub mod scenario;
pub mod sim;
pub mod vehicle;

pub use crate::config::SimNodeParams;
pub use crate::sim::{SimCore, SimParams, RECEIVED_STATE};
