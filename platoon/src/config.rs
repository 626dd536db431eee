//! One run's configuration: parameter files and overrides per node, resolved the same way
//! whether the nodes run as processes (they get `--params-file` and `-p`) or in-process.

use std::path::PathBuf;

use anyhow::Context as _;
use node_runtime::{node::RUNTIME_KEYS, params::Source, ParamSet};
use platoon_control::mpc::{MpcCore, MpcParams};
use platoon_control::learner::{LearnerParams, ResidualLearner};
use platoon_plant::robots::bridge::BridgeParams;
use platoon_plant::{SimCore, SimNodeParams};

pub const SIM_NODE: &str = "sim_node";
pub const MPC_NODE: &str = "platoon_mpc_node";
pub const LEARNER_NODE: &str = "residual_learner_node";
pub const RECORDER_NODE: &str = "platoon_recorder";
pub const BRIDGE_NODE: &str = "robot_bridge_node";
/// Not a ROS node: the emulated robots the bridge talks to.
pub const EMULATOR: &str = "zumo_emulator";

#[derive(Debug, Clone, Default)]
pub struct RunConfig {
    pub param_files: Vec<PathBuf>,
    /// Applied after the files, in order.
    pub overrides: Vec<Override>,
}

/// One node's `key:=value`, and where it came from (errors name it).
#[derive(Debug, Clone)]
pub struct Override {
    pub node: String,
    pub assignment: String,
    pub origin: Source,
}

impl RunConfig {
    /// Adds `NODE.KEY=VALUE` (the `--set` syntax).
    pub fn add_set(&mut self, text: &str) -> anyhow::Result<()> {
        let (lhs, value) = text
            .split_once('=')
            .with_context(|| format!("--set `{text}`: expected NODE.PARAM=VALUE"))?;
        let (node, key) = lhs
            .split_once('.')
            .with_context(|| format!("--set `{text}`: expected NODE.PARAM=VALUE, e.g. {MPC_NODE}.horizon=10"))?;
        let known = [SIM_NODE, MPC_NODE, LEARNER_NODE, BRIDGE_NODE, RECORDER_NODE];
        if !known.contains(&node) {
            anyhow::bail!("--set `{text}`: unknown node `{node}` (nodes: {})", known.join(", "));
        }
        self.overrides.push(Override { node: node.to_owned(), assignment: format!("{key}:={value}"), origin: Source::CommandLine });
        Ok(())
    }

    pub fn set(&mut self, node: &str, key: &str, value: &str) {
        self.set_from(node, key, value, Source::CommandLine);
    }

    /// [`Self::set`] of a value that came from `origin`.
    pub fn set_from(&mut self, node: &str, key: &str, value: &str, origin: Source) {
        self.overrides.push(Override { node: node.to_owned(), assignment: format!("{key}:={value}"), origin });
    }

    pub fn param_set(&self, node: &str) -> anyhow::Result<ParamSet> {
        let mut set = ParamSet::default();
        for f in &self.param_files {
            set.add_file(f, &format!("/{node}"))?;
        }
        for o in self.overrides.iter().filter(|o| o.node == node) {
            set.add_assignment_from(&o.assignment, o.origin.clone())?;
        }
        Ok(set)
    }

    /// The command line that gives `node` these parameters.
    pub fn node_args(&self, node: &str) -> Vec<String> {
        let mut args = vec!["--ros-args".to_owned()];
        for f in &self.param_files {
            args.push("--params-file".into());
            args.push(f.display().to_string());
        }
        for o in self.overrides.iter().filter(|o| o.node == node) {
            args.push("-p".into());
            args.push(o.assignment.clone());
        }
        args
    }

    pub fn sim_params(&self) -> anyhow::Result<SimNodeParams> {
        Ok(self.param_set(SIM_NODE)?.resolve(&format!("/{SIM_NODE}"), RUNTIME_KEYS)?)
    }

    pub fn mpc_params(&self) -> anyhow::Result<MpcParams> {
        Ok(self.param_set(MPC_NODE)?.resolve(&format!("/{MPC_NODE}"), RUNTIME_KEYS)?)
    }

    /// Makes the simulator publish as many reference entries as the MPC's horizon needs,
    /// unless `sim.preview_steps` was given, in which case a mismatch is an error here
    /// rather than at the first step.
    pub fn align_preview(&mut self) -> anyhow::Result<()> {
        let need = self.mpc_params()?.reference_len();
        let set = self.param_set(SIM_NODE)?;
        let given = self.sim_params()?.sim.preview_steps;
        if set.origin_of("sim.preview_steps") == "default" {
            self.set(SIM_NODE, "sim.preview_steps", &need.to_string());
        } else if given < need {
            anyhow::bail!(
                "{}: {SIM_NODE} sim.preview_steps = {given}, but {MPC_NODE} needs {need} reference entries for its horizon (horizon + 1, or horizon without constrain_terminal_state)",
                set.origin_of("sim.preview_steps")
            );
        }
        Ok(())
    }

    /// The simulation these parameters describe (errors name the file or flag).
    pub fn sim(&self) -> anyhow::Result<SimCore> {
        let params = self.sim_params()?;
        let set = self.param_set(SIM_NODE)?;
        let (sim, _warnings) = params.build().map_err(|e| set.blame(e.key().as_deref(), format!("{SIM_NODE}: {e}")))?;
        Ok(sim)
    }

    /// The robot bridge's parameters, checked.
    pub fn bridge(&self) -> anyhow::Result<BridgeParams> {
        let set = self.param_set(BRIDGE_NODE)?;
        let params: BridgeParams = set.resolve(&format!("/{BRIDGE_NODE}"), RUNTIME_KEYS)?;
        params.validate().map_err(|e| set.blame(Some(&e.key), &e))?;
        Ok(params)
    }

    pub fn learner_params(&self) -> anyhow::Result<LearnerParams> {
        Ok(self.param_set(LEARNER_NODE)?.resolve(&format!("/{LEARNER_NODE}"), RUNTIME_KEYS)?)
    }

    pub fn learner(&self) -> anyhow::Result<ResidualLearner> {
        let set = self.param_set(LEARNER_NODE)?;
        ResidualLearner::new(self.learner_params()?).map_err(|e| set.blame(e.key(), format!("{LEARNER_NODE}: {e}")))
    }

    pub fn mpc(&self) -> anyhow::Result<MpcCore> {
        let set = self.param_set(MPC_NODE)?;
        MpcCore::new(self.mpc_params()?).map_err(|e| set.blame(e.key(), format!("{MPC_NODE}: {e}")))
    }
}
