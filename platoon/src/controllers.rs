//! The controllers a run can use, declared once: `platoon run --controller`, the columns of
//! `paper-table`, the `controller:` of a tuning space, and the nodes the launcher (or the
//! in-process pipeline) runs all come from [`CONTROLLERS`]. A controller is the MPC plus,
//! optionally, the residual learner with settings of its own; adding one is its learner
//! module plus one entry here.

use crate::nodes::{LEARNER_NODE, MPC_NODE};

#[derive(Debug, PartialEq, Eq)]
pub struct Controller {
    /// The name users give (`--controller`, `controller:`).
    pub name: &'static str,
    /// How tables label it.
    pub label: &'static str,
    pub description: &'static str,
    /// The nodes it runs besides the plant.
    pub nodes: &'static [&'static str],
    /// Parameters it sets after the parameter files: (node, key, value).
    pub settings: &'static [(&'static str, &'static str, &'static str)],
    /// Reads the simulator's true error map, which the launcher copies into the learner's
    /// `oracle.*`: a reference line, simulator runs only.
    pub oracle: bool,
}

/// The learner's settings of `offset_free`, also the low-level controller under the classic
/// laws.
const OFFSET_FREE: [(&str, &str, &str); 3] = [(LEARNER_NODE, "estimator", "rls"), (LEARNER_NODE, "rls.pooled", "true"), (LEARNER_NODE, "feedback_gain", "1.0")];

/// The laws' low-level correction may cancel as much as the paper's actuator errs up to
/// v_max (0.01 q^2 - 3 = 22 m/s at 50 m/s, and its noise). A law commands its speed relative to the one it
/// has (`v + a tau / dt`), so where the actuator's error outgrows the correction's bound
/// (5 m/s, offset_free's, from 28 m/s on) no command brakes it: tail followers of a
/// 12-vehicle CACC platoon closing to its own gaps ran away to 70 m/s and collided.
const LAW_RESIDUAL_BOUND: (&str, &str, &str) = (LEARNER_NODE, "residual_bound_mps", "25");

/// Every controller, in the order tables show them.
pub const CONTROLLERS: [Controller; 11] = [
    Controller { name: "physics", label: "Physics", description: "The MPC with the physics model alone.", nodes: &[MPC_NODE], settings: &[], oracle: false },
    Controller {
        name: "nn",
        label: "NN",
        description: "The MPC's planned speed turned into the actuator command by a network alone (the paper's NN baseline).",
        nodes: &[MPC_NODE, LEARNER_NODE],
        // The schedule it was built and measured with, Cth 20 and 100 epochs. Retrained every
        // 5 steps, the network learning the whole command undid braking at a_min until the
        // plant stopped applying positive residuals there (tests/safety.rs runs it too).
        settings: &[(LEARNER_NODE, "output", "command"), (LEARNER_NODE, "retrain_every_steps", "20"), (LEARNER_NODE, "net.epochs", "100")],
        oracle: false,
    },
    Controller {
        name: "perl",
        label: "PERL",
        description: "The MPC plus the online-learned residual correction (the paper's PERL).",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &[],
        oracle: false,
    },
    Controller {
        name: "rls",
        label: "RLS",
        description: "The MPC plus a residual map learned by recursive least squares (quadratic in the command, forgetting 0.995).",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &[(LEARNER_NODE, "estimator", "rls")],
        oracle: false,
    },
    Controller {
        name: "observer",
        label: "Observer",
        description: "The MPC plus a disturbance observer: the actuator's bias, exponentially filtered (gain 0.7).",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &[(LEARNER_NODE, "estimator", "observer")],
        oracle: false,
    },
    Controller {
        name: "offset_free",
        label: "Offset-free",
        description: "The recommended one: an RLS residual map, one for the platoon, plus feedback of its newest error (gain 1), so the correction cancels what the map missed a step ago.",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &OFFSET_FREE,
        oracle: false,
    },
    Controller {
        name: "oracle",
        label: "Oracle",
        description: "Reference line, simulator only: the MPC plus the simulator's true error map without its noise.",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &[(LEARNER_NODE, "estimator", "oracle")],
        oracle: true,
    },
    Controller {
        name: "acc",
        label: "ACC",
        description: "Constant-time-gap ACC per follower, radar only: gap and speed of the vehicle ahead (Rajamani; platoon_mpc_node.acc.*), on offset_free's correction as its low-level controller.",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &[(MPC_NODE, "law", "acc"), OFFSET_FREE[0], OFFSET_FREE[1], OFFSET_FREE[2], LAW_RESIDUAL_BOUND],
        oracle: false,
    },
    Controller {
        name: "cacc",
        label: "CACC",
        description: "Ploeg et al.'s CACC per follower: ACC plus the desired acceleration of the vehicle ahead over V2V (platoon_mpc_node.cacc.*), on offset_free's correction as its low-level controller.",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &[(MPC_NODE, "law", "cacc"), OFFSET_FREE[0], OFFSET_FREE[1], OFFSET_FREE[2], LAW_RESIDUAL_BOUND],
        oracle: false,
    },
    Controller {
        name: "path_cacc",
        label: "PATH CACC",
        description: "PATH's CACC per follower (Milanés and Shladover 2014): a speed command from the gap error and its rate, the speed of the vehicle ahead over V2V (platoon_mpc_node.path_cacc.*), on offset_free's correction as its low-level controller.",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &[(MPC_NODE, "law", "path_cacc"), OFFSET_FREE[0], OFFSET_FREE[1], OFFSET_FREE[2], LAW_RESIDUAL_BOUND],
        oracle: false,
    },
    Controller {
        name: "consensus",
        label: "Consensus",
        description: "Santini et al.'s consensus law per follower, as Plexe runs it: towards the leader (its position and speed over V2V) and the vehicle ahead (radar) at once (platoon_mpc_node.consensus.*), on offset_free's correction as its low-level controller.",
        nodes: &[MPC_NODE, LEARNER_NODE],
        settings: &[(MPC_NODE, "law", "consensus"), OFFSET_FREE[0], OFFSET_FREE[1], OFFSET_FREE[2], LAW_RESIDUAL_BOUND],
        oracle: false,
    },
];

impl Controller {
    /// The controller called `name`.
    pub fn by_name(name: &str) -> Result<&'static Controller, String> {
        CONTROLLERS.iter().find(|c| c.name == name).ok_or_else(|| {
            let names: Vec<&str> = CONTROLLERS.iter().map(|c| c.name).collect();
            format!("unknown controller `{name}` (controllers: {})", names.join(", "))
        })
    }

    /// Whether it runs the residual learner.
    pub fn learns(&self) -> bool {
        self.nodes.contains(&LEARNER_NODE)
    }

    /// `--controller` on the command line: one of the names, each with its description.
    pub fn value_parser() -> impl clap::builder::TypedValueParser<Value = &'static Controller> {
        use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser as _};
        PossibleValuesParser::new(CONTROLLERS.iter().map(|c| PossibleValue::new(c.name).help(c.description)))
            .map(|name| Controller::by_name(&name).expect("clap admits only the listed names"))
    }

    /// `controller: NAME` in a file.
    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<&'static Controller, D::Error> {
        let name = <String as serde::Deserialize>::deserialize(d)?;
        Controller::by_name(&name).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_controller_has_a_unique_name_and_runs_the_mpc() {
        for (i, c) in CONTROLLERS.iter().enumerate() {
            assert_eq!(Controller::by_name(c.name), Ok(c));
            assert!(c.nodes.contains(&MPC_NODE), "{}", c.name);
            assert!(CONTROLLERS[..i].iter().all(|d| d.name != c.name && d.label != c.label), "{}", c.name);
            assert!(c.settings.iter().all(|(node, _, _)| c.nodes.contains(node)), "{} sets a node it does not run", c.name);
        }
        assert!(Controller::by_name("pid").unwrap_err().contains("physics, nn, perl"));
    }
}
