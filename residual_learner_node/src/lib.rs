//! The residual learner of the PERL controller: a small network ([`net`]) learns online what
//! the physics model gets wrong.

pub mod net;
