//! The residual learner of the PERL controller (online residual learning); not implemented yet.
