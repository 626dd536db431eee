//! The platoon simulator: the plant of equation (1) with actuator error models, reference
//! scenarios, and [`SimCore`], the step logic that `sim_node` and the in-process pipeline
//! share.

pub mod config;
pub mod core;
pub mod noise;
pub mod plant;
pub mod scenario;

pub use crate::config::SimNodeParams;
pub use crate::core::{SimCore, SimParams};
