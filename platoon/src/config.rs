//! One run's configuration: parameter files and overrides per node, resolved the same way
//! whether the nodes run as processes (they get `--params-file` and `-p`) or in-process.
//! [`RunConfig`] is the configuration as given; [`RunConfig::resolve`] reads every file
//! once and parses every node's parameters into their typed structs ([`RunParams`]), from
//! which the cores are built.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context as _;
use node_runtime::{node::RUNTIME_KEYS, params::Source, ParamError, ParamSet};
use platoon_control::learner::recursive::{OracleParams, OracleVehicles};
use platoon_control::learner::{LearnerParams, ResidualLearner};
use platoon_control::mpc::{MpcCore, MpcParams};
use platoon_plant::robots::bridge::BridgeParams;
use platoon_plant::vehicle::{ErrorModel, ErrorModelKind};
use platoon_plant::{SimCore, SimNodeParams};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::controllers::Controller;
use crate::nodes::{BRIDGE_NODE, LEARNER_NODE, MPC_NODE, NODES, SIM_NODE};

#[derive(Debug, Clone, Default)]
pub struct RunConfig {
    pub param_files: Vec<PathBuf>,
    /// Applied after the files, in order.
    pub overrides: Vec<Override>,
    /// `--log-level` values every node is given (`warn`, `sim_node:=debug`).
    pub log_levels: Vec<String>,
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
        let (lhs, value) = text.split_once('=').with_context(|| format!("--set `{text}`: expected NODE.PARAM=VALUE"))?;
        let (node, key) = lhs.split_once('.').with_context(|| format!("--set `{text}`: expected NODE.PARAM=VALUE, e.g. {MPC_NODE}.horizon=10"))?;
        if !NODES.iter().any(|n| n.name == node) {
            let names: Vec<&str> = NODES.iter().map(|n| n.name).collect();
            anyhow::bail!("--set `{text}`: unknown node `{node}` (nodes: {})", names.join(", "));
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

    /// Adds `controller`'s settings, after the files and before the overrides given so far
    /// (`--set` tunes a controller's own settings).
    pub fn add_controller(&mut self, controller: &Controller) {
        let settings = controller.settings.iter().map(|(node, key, value)| Override {
            node: (*node).to_owned(),
            assignment: format!("{key}:={value}"),
            origin: Source::CommandLine,
        });
        self.overrides.splice(0..0, settings);
    }

    /// The command line that gives `node` these parameters.
    pub fn node_args(&self, node: &str) -> Vec<String> {
        let mut args = vec!["--ros-args".to_owned()];
        for level in &self.log_levels {
            args.extend(["--log-level".to_owned(), level.clone()]);
        }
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

    /// Every node's parameters, each file read once.
    pub fn resolve(&self) -> anyhow::Result<RunParams> {
        let texts = self
            .param_files
            .iter()
            .map(|f| std::fs::read_to_string(f).map(|t| (f, t)).map_err(|e| ParamError::Read { path: f.clone(), message: e.to_string() }))
            .collect::<Result<Vec<_>, _>>()?;
        let mut sets = BTreeMap::new();
        for node in NODES.iter().map(|n| n.name) {
            let mut set = ParamSet::default();
            for (path, text) in &texts {
                set.add_yaml(path, text, &format!("/{node}"))?;
            }
            for o in self.overrides.iter().filter(|o| o.node == node) {
                set.add_assignment_from(&o.assignment, o.origin.clone())?;
            }
            sets.insert(node, set);
        }
        fn resolve<T: Serialize + DeserializeOwned + Default>(sets: &BTreeMap<&str, ParamSet>, node: &str) -> Result<T, ParamError> {
            sets[node].resolve(&format!("/{node}"), RUNTIME_KEYS)
        }
        let params = RunParams {
            sim: resolve(&sets, SIM_NODE)?,
            mpc: resolve(&sets, MPC_NODE)?,
            learner: resolve(&sets, LEARNER_NODE)?,
            bridge: resolve(&sets, BRIDGE_NODE)?,
            sets,
        };
        // A `/**` section gives each node what it declares, as in ROS 2; a key that no node
        // of the run declares is a mistake (a typo, or a parameter of another program).
        let defaults: Vec<serde_yaml_ng::Value> = NODES.iter().map(|n| (n.defaults)()).collect();
        let declared = |key: &str| RUNTIME_KEYS.contains(&key) || defaults.iter().any(|d| node_runtime::params::declares(d, key));
        if let Some(v) = params.sets.values().flat_map(|s| &s.values).find(|v| v.wildcard && !declared(&v.key)) {
            let nodes: Vec<&str> = NODES.iter().map(|n| n.name).collect();
            anyhow::bail!("{}: parameter `{}` is declared by no node of the run ({})", v.source, param_schema::shown(&v.key), nodes.join(", "));
        }
        Ok(params)
    }

    /// The parameters of a simulator run with `controller`: its settings added, and the
    /// simulator made to publish as many reference entries as the MPC's horizon needs,
    /// unless `sim.preview_steps` was given, in which case a mismatch is an error here
    /// rather than at the first step. The added values go into this configuration too, so
    /// that nodes started from it get them.
    pub fn prepare(&mut self, controller: &Controller) -> anyhow::Result<RunParams> {
        self.add_controller(controller);
        let mut params = self.resolve()?;
        if controller.oracle {
            let error_model = params.sim.sim.error_model.clone();
            let oracle = oracle_of(&error_model);
            self.derive(&mut params, LEARNER_NODE, "oracle.gain", oracle.gain)?;
            self.derive(&mut params, LEARNER_NODE, "oracle.quadratic", oracle.quadratic)?;
            self.derive(&mut params, LEARNER_NODE, "oracle.offset_mps", oracle.offset_mps)?;
            // A heterogeneous platoon: each follower's map (lists of the wrong length are the
            // simulator's to refuse, naming their key).
            let followers = error_model.per_vehicle.followers();
            let mut oracle = oracle;
            if let (true, Ok(models)) = (followers > 0, error_model.per_follower(followers)) {
                let maps: Vec<OracleParams> = models.iter().map(oracle_of).collect();
                let per_vehicle = OracleVehicles {
                    gain: maps.iter().map(|m| m.gain).collect(),
                    quadratic: maps.iter().map(|m| m.quadratic).collect(),
                    offset_mps: maps.iter().map(|m| m.offset_mps).collect(),
                };
                self.derive(&mut params, LEARNER_NODE, "oracle.per_vehicle.gain", &per_vehicle.gain)?;
                self.derive(&mut params, LEARNER_NODE, "oracle.per_vehicle.quadratic", &per_vehicle.quadratic)?;
                self.derive(&mut params, LEARNER_NODE, "oracle.per_vehicle.offset_mps", &per_vehicle.offset_mps)?;
                oracle.per_vehicle = per_vehicle;
            }
            params.learner.oracle = oracle;
        }
        if params.origin_of(SIM_NODE, "sim.gap_min_m") == "default" {
            let d_min = params.mpc.gap_min_m;
            self.derive(&mut params, SIM_NODE, "sim.gap_min_m", d_min)?;
            params.sim.sim.gap_min_m = d_min;
        }
        // Only a latency the simulator takes: it names its own key for one it refuses.
        let latency_s = params.sim.sim.channel.command.latency_s;
        let takes = latency_s > 0.0 && latency_s <= 1.0;
        if takes && params.origin_of(MPC_NODE, "delay_compensation.command_latency_s") == "default" {
            self.derive(&mut params, MPC_NODE, "delay_compensation.command_latency_s", latency_s)?;
            params.mpc.delay_compensation.command_latency_s = latency_s;
        }
        // The outages cut every link of a vehicle, CACC's V2V links too (only outages the
        // simulator takes: it names its own keys for others).
        let outages = params.sim.sim.channel.outages.clone();
        if !outages.vehicle.is_empty() && outages.check().is_ok() && params.origin_of(MPC_NODE, "cacc.v2v_outages.vehicle") == "default" {
            self.derive(&mut params, MPC_NODE, "cacc.v2v_outages.vehicle", &outages.vehicle)?;
            self.derive(&mut params, MPC_NODE, "cacc.v2v_outages.start_s", &outages.start_s)?;
            self.derive(&mut params, MPC_NODE, "cacc.v2v_outages.end_s", &outages.end_s)?;
            params.mpc.cacc.v2v_outages = outages;
        }
        let v2v_used = !params.mpc.cacc.v2v.is_ideal() || !params.mpc.cacc.v2v_outages.vehicle.is_empty();
        if v2v_used && params.origin_of(MPC_NODE, "cacc.v2v_seed") == "default" {
            let seed = params.sim.sim.seed;
            self.derive(&mut params, MPC_NODE, "cacc.v2v_seed", seed)?;
            params.mpc.cacc.v2v_seed = seed;
        }
        // The MPC's own values first: an error names them, not what is derived from them.
        params.mpc()?;
        let need = if params.mpc.delay_compensation.command_latency_s == 0.0 {
            params.mpc.reference_len()
        } else {
            // A plan starting later needs the reference further on.
            let scenario = params.sim.scenario().map_err(|e| params.sets[SIM_NODE].blame(e.key().as_deref(), format!("{SIM_NODE}: {e}")))?;
            params.mpc.reference_len_for(scenario.dt_s)
        };
        let origin = params.origin_of(SIM_NODE, "sim.preview_steps");
        if origin == "default" {
            self.derive(&mut params, SIM_NODE, "sim.preview_steps", need)?;
            params.sim.sim.preview_steps = need;
        } else if params.sim.sim.preview_steps < need {
            anyhow::bail!(
                "{origin}: {SIM_NODE} sim.preview_steps = {}, but {MPC_NODE} needs {need} reference entries for its horizon (horizon + 1, or horizon without constrain_terminal_state, plus the steps of delay_compensation.command_latency_s)",
                params.sim.sim.preview_steps
            );
        }
        Ok(params)
    }

    /// Sets `node`'s `key` to a value the launcher derived, in this configuration (so the
    /// nodes started from it get it) and in `params`' record of where values came from; the
    /// caller puts it in the typed struct.
    fn derive(&mut self, params: &mut RunParams, node: &str, key: &str, value: impl std::fmt::Debug) -> anyhow::Result<()> {
        let value = format!("{value:?}");
        self.set(node, key, &value);
        params.sets.get_mut(node).expect("every node has a set").add_assignment(&format!("{key}:={value}"))?;
        Ok(())
    }
}

/// The learner's `oracle.*` for the simulator's error model: its map without the noise.
fn oracle_of(m: &ErrorModel) -> OracleParams {
    match m.kind {
        ErrorModelKind::None => OracleParams::default(),
        ErrorModelKind::Affine => OracleParams { gain: m.affine_gain, quadratic: 0.0, offset_mps: m.offset_mps, ..Default::default() },
        ErrorModelKind::Quadratic => OracleParams { gain: 1.0, quadratic: m.quadratic_coefficient, offset_mps: m.offset_mps, ..Default::default() },
    }
}

/// Every node's parameters of one run, parsed once; the cores are built from them and their
/// errors name the file or flag a value came from.
#[derive(Debug, Clone)]
pub struct RunParams {
    pub sim: SimNodeParams,
    pub mpc: MpcParams,
    pub learner: LearnerParams,
    pub bridge: BridgeParams,
    sets: BTreeMap<&'static str, ParamSet>,
}

impl RunParams {
    /// Where `node`'s `key` came from: a file and line, the command line, or `default`.
    pub fn origin_of(&self, node: &str, key: &str) -> String {
        self.sets[node].origin_of(key)
    }

    /// The simulation these parameters describe.
    pub fn sim(&self) -> anyhow::Result<SimCore> {
        let (sim, _warnings) = self.sim.build().map_err(|e| self.sets[SIM_NODE].blame(e.key().as_deref(), format!("{SIM_NODE}: {e}")))?;
        Ok(sim)
    }

    pub fn mpc(&self) -> anyhow::Result<MpcCore> {
        MpcCore::new(self.mpc.clone()).map_err(|e| self.blame_mpc(&e))
    }

    /// An error of the MPC's parameters, naming where the value came from.
    pub fn blame_mpc(&self, e: &platoon_control::mpc::MpcError) -> anyhow::Error {
        self.sets[MPC_NODE].blame(e.key(), format!("{MPC_NODE}: {e}"))
    }

    pub fn learner(&self) -> anyhow::Result<ResidualLearner> {
        ResidualLearner::new(self.learner.clone()).map_err(|e| self.sets[LEARNER_NODE].blame(e.key(), format!("{LEARNER_NODE}: {e}")))
    }

    /// The robot bridge's parameters, checked.
    pub fn bridge(&self) -> anyhow::Result<&BridgeParams> {
        self.bridge.validate().map_err(|e| self.sets[BRIDGE_NODE].blame(Some(&e.key), &e))?;
        Ok(&self.bridge)
    }
}
