//! The residual learner of the PERL controller: a small network ([`net`]) learns online what
//! the physics model gets wrong ([`learner`]), and its prediction is added to the physics
//! command.

pub mod learner;
pub mod net;

pub use learner::{LearnerParams, Output, ResidualLearner, TrainJob, Window};
