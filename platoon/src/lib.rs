//! Launcher and tools of the PERL platoon nodes.

pub mod config;
pub mod launch;
pub mod metrics;
pub mod paper_table;
pub mod param_tool;
pub mod pipeline;
