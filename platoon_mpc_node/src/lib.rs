//! The centralized platoon MPC of the PERL paper (equations 12-28, constraints 20-22) as a
//! pure library: [`MpcCore::solve`] takes the platoon state and reference and returns the
//! first speed command of the horizon. `platoon_mpc_node` wraps it in a ROS 2 node.

pub mod mpc;

pub use mpc::{
    ControlChangeCost, Formulation, MpcCore, MpcError, MpcInput, MpcParams, MpcSolution, PreviousInput,
    SolverParams, Weights,
};
