//! Launcher and tools of the PERL platoon nodes.

pub mod bag_eval;
pub mod config;
pub mod controllers;
pub mod launch;
pub mod nodes;
pub mod paper_table;
pub mod param_docs;
pub mod param_tool;
pub mod paths;
pub mod pipeline;
pub mod play;
pub mod plot;
pub mod road_table;
pub mod run_bag;
pub mod secure;
pub mod string_stability;
pub mod sweep;
pub mod tune;
