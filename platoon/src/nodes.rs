//! The nodes a run may start, declared once with their parameters: the parameter docs
//! (`platoon param generate`), `--set`, the typed run configuration and the parameter
//! fuzz tests all come from [`NODES`].

use node_runtime::{node::RUNTIME_KEYS, ParamSet};
use schemars::JsonSchema;
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::param_docs::NodeParams;

pub const SIM_NODE: &str = "sim_node";
pub const MPC_NODE: &str = "platoon_mpc_node";
pub const LEARNER_NODE: &str = "residual_learner_node";
pub const RECORDER_NODE: &str = "platoon_recorder";
pub const BRIDGE_NODE: &str = "robot_bridge_node";
/// Not a ROS node: the emulated robots the bridge talks to.
pub const EMULATOR: &str = "zumo_emulator";

/// A node and its parameter struct.
pub struct NodeSpec {
    pub name: &'static str,
    /// The node's parameters at their defaults, with their schema (docs, parameter file).
    pub defaults: fn(&'static str) -> NodeParams,
    /// Resolves a parameter set of the node into its struct and checks it against the
    /// schema, as the node does at start.
    pub check: fn(&ParamSet, &str) -> anyhow::Result<()>,
}

fn check<T: Serialize + DeserializeOwned + JsonSchema + Default>(set: &ParamSet, node: &str) -> anyhow::Result<()> {
    let params: T = set.resolve(&format!("/{node}"), RUNTIME_KEYS)?;
    Ok(param_schema::check(&params)?)
}

/// Every node whose parameters the project documents.
pub const NODES: [NodeSpec; 5] = [
    NodeSpec { name: SIM_NODE, defaults: NodeParams::of::<platoon_plant::SimNodeParams>, check: check::<platoon_plant::SimNodeParams> },
    NodeSpec { name: MPC_NODE, defaults: NodeParams::of::<platoon_control::mpc::MpcParams>, check: check::<platoon_control::mpc::MpcParams> },
    NodeSpec {
        name: LEARNER_NODE,
        defaults: NodeParams::of::<platoon_control::learner::LearnerParams>,
        check: check::<platoon_control::learner::LearnerParams>,
    },
    NodeSpec {
        name: BRIDGE_NODE,
        defaults: NodeParams::of::<platoon_plant::robots::bridge::BridgeParams>,
        check: check::<platoon_plant::robots::bridge::BridgeParams>,
    },
    NodeSpec { name: RECORDER_NODE, defaults: NodeParams::of::<platoon_bag::recorder::RecorderParams>, check: check::<platoon_bag::recorder::RecorderParams> },
];
