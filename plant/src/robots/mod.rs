//! The PERL platoon on Pololu Zumo 32U4 robots (section 5 of the paper): the TCP link
//! protocol of `robot_bridge_node/PROTOCOL.md` (its frames, and version 2's
//! authentication), the bridge's computations (equation (29), odometry, the ring
//! reference), and an emulator of the robots for when none is at hand.

pub mod bridge;
pub mod emulator;
pub mod link;
pub mod protocol;
