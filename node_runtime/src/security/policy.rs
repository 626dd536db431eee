//! What each node of the platoon may publish and subscribe to: the DDS Security
//! permissions of its enclave, made from the topics the node declares.

/// One node's topics, relative names resolving in the run's namespace as the node resolves
/// them ([`crate::NodeArgs::resolve_topic`]).
#[derive(Debug, Clone, Copy)]
pub struct Role {
    /// The node's default name; its enclave is `/platoon/<node>`.
    pub node: &'static str,
    pub publishes: &'static [&'static str],
    pub subscribes: &'static [&'static str],
    /// Whether the node calls other nodes' parameter services (`platoon param`).
    pub calls_services: bool,
}

/// Every topic: the recorder's and the bag player's grant.
const ALL: &str = "*";

/// The platoon's nodes and tools. A node may publish only its own topics: the MPC alone
/// writes `platoon/physics_command`, the plant (simulator or robot bridge) alone writes the
/// state.
pub const ROLES: &[Role] = &[
    Role {
        node: "sim_node",
        publishes: &["platoon/state", "platoon/reference", "/clock", "/diagnostics"],
        subscribes: &["platoon/physics_command", "platoon/residual"],
        calls_services: false,
    },
    Role {
        node: "robot_bridge_node",
        publishes: &["platoon/state", "platoon/reference", "/diagnostics"],
        subscribes: &["platoon/physics_command", "platoon/residual"],
        calls_services: false,
    },
    Role {
        node: "platoon_mpc_node",
        publishes: &["platoon/physics_command", "/diagnostics"],
        subscribes: &["platoon/state", "platoon/reference"],
        calls_services: false,
    },
    Role {
        node: "residual_learner_node",
        publishes: &["platoon/residual", "platoon/learner_status", "/diagnostics"],
        subscribes: &["platoon/state", "platoon/physics_command"],
        calls_services: false,
    },
    Role { node: "platoon_recorder", publishes: &["/diagnostics"], subscribes: &[ALL], calls_services: false },
    Role {
        node: "platoon_launcher",
        publishes: &[],
        subscribes: &["platoon/state", "platoon/physics_command", "platoon/residual", "platoon/learner_status", "/diagnostics", "/rosout"],
        calls_services: false,
    },
    Role { node: "platoon_param_client", publishes: &[], subscribes: &[], calls_services: true },
    Role { node: "platoon_player", publishes: &[ALL], subscribes: &[], calls_services: false },
];

/// The nodes `platoon run` starts (with the launcher and the parameter tool): the enclaves
/// `platoon security create-enclaves` makes. The bag player is left out: a secured run
/// takes no replayed data unless an enclave for it is made on purpose.
pub const RUN_NODES: &[&str] =
    &["sim_node", "robot_bridge_node", "platoon_mpc_node", "residual_learner_node", "platoon_recorder", "platoon_launcher", "platoon_param_client"];

/// The prefix of every enclave of the platoon.
pub const ENCLAVE_PREFIX: &str = "/platoon/";

impl Role {
    /// The role of the node an enclave (`/platoon/sim_node`) is for.
    pub fn of_enclave(enclave: &str) -> Option<&'static Role> {
        let node = enclave.strip_prefix(ENCLAVE_PREFIX)?;
        ROLES.iter().find(|r| r.node == node)
    }

    /// The DDS topic names (or patterns) the node may publish and subscribe to in
    /// `namespace`: its own topics, ROS 2's (`rosout`, parameter events, the discovery
    /// topic) and its parameter services (or, for a client, everyone's).
    pub fn grants(&self, namespace: &str) -> (Vec<String>, Vec<String>) {
        let topic = |t: &&str| if *t == ALL { "rt/*".to_owned() } else { format!("rt{}", in_namespace(namespace, t)) };
        let fqn = in_namespace(namespace, self.node);
        let mut publish: Vec<String> = self.publishes.iter().map(topic).collect();
        let mut subscribe: Vec<String> = self.subscribes.iter().map(topic).collect();
        publish.extend(["rt/rosout", "rt/parameter_events", "ros_discovery_info"].map(String::from));
        // The spinner of ros2-client reads `/clock` in every node.
        subscribe.extend(["rt/parameter_events", "ros_discovery_info", "rt/clock"].map(String::from));
        publish.push(format!("rr{fqn}/*"));
        subscribe.push(format!("rq{fqn}/*"));
        if self.calls_services {
            publish.push("rq/*".into());
            subscribe.push("rr/*".into());
        }
        (publish, subscribe)
    }
}

fn in_namespace(namespace: &str, name: &str) -> String {
    match (name.strip_prefix('/'), namespace.trim_end_matches('/')) {
        (Some(_), _) => name.to_owned(),
        (None, ns) => format!("{ns}/{name}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grants_resolve_in_the_namespace() {
        let mpc = Role::of_enclave("/platoon/platoon_mpc_node").unwrap();
        let (publish, subscribe) = mpc.grants("/p1");
        assert!(publish.contains(&"rt/p1/platoon/physics_command".to_owned()));
        assert!(publish.contains(&"rt/diagnostics".to_owned()));
        assert!(!publish.iter().any(|t| t.contains("platoon/state")));
        assert!(subscribe.contains(&"rt/p1/platoon/state".to_owned()));
        assert!(subscribe.contains(&"rq/p1/platoon_mpc_node/*".to_owned()));
        let (publish, _) = Role::of_enclave("/platoon/sim_node").unwrap().grants("/");
        assert!(publish.contains(&"rt/platoon/state".to_owned()) && publish.contains(&"rr/sim_node/*".to_owned()));
        assert!(Role::of_enclave("/platoon/nobody").is_none() && Role::of_enclave("/sim_node").is_none());
    }
}
