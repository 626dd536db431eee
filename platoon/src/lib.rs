//! Launcher and tools of the PERL platoon nodes.

pub mod metrics;
pub mod pipeline;
