//! The controllers of the PERL platoon as pure libraries: the centralized MPC of equations
//! 12-28 ([`mpc`]), which plans the physics speed commands, and the online residual learner
//! ([`learner`]), which learns what the physics model gets wrong. The nodes
//! `platoon_mpc_node` and `residual_learner_node` wrap them; the in-process pipeline calls
//! them directly.

pub mod laws;
pub mod learner;
pub mod mpc;
