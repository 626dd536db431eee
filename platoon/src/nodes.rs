//! The nodes a run may start, declared once with their parameters: the parameter docs
//! (`platoon param generate`), `--set`, the typed run configuration and the parameter
//! fuzz tests all come from [`NODES`].

use node_runtime::{node::RUNTIME_KEYS, ParamSet};
use schemars::JsonSchema;
use serde::de::DeserializeOwned;
use serde::Serialize;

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
    /// The JSON Schema of the node's parameters (docs, parameter file).
    pub schema: fn() -> serde_json::Value,
    /// The node's parameters at their defaults.
    pub defaults: fn() -> serde_yaml_ng::Value,
    /// Resolves a parameter set of the node into its struct and checks it against the
    /// schema, as the node does at start.
    pub check: fn(&ParamSet, &str) -> anyhow::Result<()>,
}

fn defaults<T: Serialize + Default>() -> serde_yaml_ng::Value {
    serde_yaml_ng::to_value(T::default()).expect("parameters serialize")
}

fn check<T: Serialize + DeserializeOwned + JsonSchema + Default>(set: &ParamSet, node: &str) -> anyhow::Result<()> {
    let params: T = set.resolve(&format!("/{node}"), RUNTIME_KEYS)?;
    Ok(param_schema::check(&params)?)
}

impl NodeSpec {
    const fn of<T: Serialize + DeserializeOwned + JsonSchema + Default>(name: &'static str) -> Self {
        Self { name, schema: param_schema::schema_of::<T>, defaults: defaults::<T>, check: check::<T> }
    }
}

/// Every node whose parameters the project documents.
pub const NODES: [NodeSpec; 5] = [
    NodeSpec::of::<platoon_plant::SimNodeParams>(SIM_NODE),
    NodeSpec::of::<platoon_control::mpc::MpcParams>(MPC_NODE),
    NodeSpec::of::<platoon_control::learner::LearnerParams>(LEARNER_NODE),
    NodeSpec::of::<platoon_plant::robots::bridge::BridgeParams>(BRIDGE_NODE),
    NodeSpec::of::<platoon_bag::recorder::RecorderParams>(RECORDER_NODE),
];
