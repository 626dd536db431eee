//! Launcher and tools of the PERL platoon nodes.

pub mod config;
pub mod launch;
pub mod metrics;
pub mod param_tool;
pub mod pipeline;
