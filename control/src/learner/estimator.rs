//! The learned model of the residual learner behind one interface. The learner builds the
//! samples (what they are depends on its `output`), keeps the retrain window, schedules the
//! retrains and turns the learned map into a correction; an [`Estimator`] only learns the
//! map from a sample's features to its target and evaluates it. The network
//! ([`NetEstimator`]) learns by retraining on the window; the recursive estimators of
//! [`super::recursive`] (least squares, a disturbance observer, the oracle) learn in
//! [`Estimator::observe`] and need no retrain.

use super::net::{self, Model, NetParams, Scratch};
use super::recursive::{ObserverEstimator, OracleEstimator, RlsEstimator};
use super::{EstimatorKind, LearnerParams};

/// One training sample: the features of one vehicle at one step, and the target.
pub type Sample = (Vec<f64>, f64);

/// A learned map from features to target.
pub trait Estimator: std::fmt::Debug + Send {
    /// Takes the learner's (possibly changed) parameters.
    fn configure(&mut self, params: &LearnerParams);

    /// Takes in one sample of `vehicle` as it is made.
    fn observe(&mut self, _vehicle: usize, _sample: &Sample) {}

    /// Whether the estimator learns by retraining on the window ([`Estimator::fit`]); one
    /// that learns in [`Estimator::observe`] alone gets no retrains.
    fn retrains(&self) -> bool {
        true
    }

    /// A successor fitted to `window` (oldest first) with `seed`. Pure, so a node runs it
    /// on another thread. One that learns in `observe` has learned every sample already:
    /// its successor is itself.
    fn fit(&self, _window: &[Sample], _seed: u64) -> Fit {
        Fit { estimator: self.clone_box(), train_loss: f64::NAN, validation_loss: f64::NAN, validation: Vec::new(), epochs: 0 }
    }

    /// How far beyond the range of its samples the map is trusted before it is held
    /// (`hold_outside_samples`), in feature units (m/s): 0 for a network, infinite for a
    /// map exact everywhere.
    fn extrapolation(&self) -> f64 {
        0.0
    }

    /// Whether anything is learned yet.
    fn is_trained(&self) -> bool;

    /// The map at `x` for `vehicle`; `None` while nothing is learned.
    fn predict(&mut self, vehicle: usize, x: &[f64]) -> Option<f64>;

    fn clone_box(&self) -> Box<dyn Estimator>;

    /// Mean squared error over `samples` (NaN when there are none or nothing is learned).
    fn mse(&mut self, samples: &[Sample]) -> f64 {
        if samples.is_empty() {
            return f64::NAN;
        }
        let mut squares = Vec::with_capacity(samples.len());
        for (x, y) in samples {
            let Some(p) = self.predict(0, x) else { return f64::NAN };
            squares.push((p - y).powi(2));
        }
        squares.iter().sum::<f64>() / samples.len() as f64
    }
}

impl Clone for Box<dyn Estimator> {
    fn clone(&self) -> Self {
        self.clone_box()
    }
}

/// What a retrain fitted.
#[derive(Debug)]
pub struct Fit {
    pub estimator: Box<dyn Estimator>,
    /// MSE on the training samples after the last epoch, in target units squared.
    pub train_loss: f64,
    /// MSE on the validation samples (NaN without any), in target units squared.
    pub validation_loss: f64,
    /// The held-out samples, so the current estimator can be scored on the same ones.
    pub validation: Vec<Sample>,
    /// Passes over the training samples.
    pub epochs: u32,
}

/// The estimator for `params`, with nothing learned.
pub fn estimator_for(params: &LearnerParams) -> Box<dyn Estimator> {
    match params.estimator {
        EstimatorKind::Net => Box::new(NetEstimator::new(params.net.clone(), params.warm_start, None)),
        EstimatorKind::Rls => Box::new(RlsEstimator::new(params.rls)),
        EstimatorKind::Observer => Box::new(ObserverEstimator::new(params.observer)),
        EstimatorKind::Oracle => Box::new(OracleEstimator::new(params.oracle.clone())),
    }
}

/// The paper's estimator: a small network ([`net`]) retrained on the window.
#[derive(Debug, Clone)]
pub struct NetEstimator {
    params: NetParams,
    /// Continue from the current weights instead of a fresh initialization.
    warm_start: bool,
    model: Option<Model>,
    scratch: Scratch,
}

impl NetEstimator {
    /// A network trained with `params`, starting from `model` when given.
    pub fn new(params: NetParams, warm_start: bool, model: Option<Model>) -> Self {
        Self { params, warm_start, model, scratch: Scratch::default() }
    }
}

impl Estimator for NetEstimator {
    fn configure(&mut self, params: &LearnerParams) {
        self.params = params.net.clone();
        self.warm_start = params.warm_start;
    }

    fn fit(&self, window: &[Sample], seed: u64) -> Fit {
        let warm = if self.warm_start { self.model.as_ref() } else { None };
        let trained = net::train(window, &self.params, warm, seed);
        let estimator = NetEstimator { model: Some(trained.model), scratch: Scratch::default(), ..self.clone() };
        Fit {
            estimator: Box::new(estimator),
            train_loss: trained.train_loss,
            validation_loss: trained.validation_loss,
            validation: trained.validation,
            epochs: self.params.epochs,
        }
    }

    fn is_trained(&self) -> bool {
        self.model.is_some()
    }

    fn predict(&mut self, _vehicle: usize, x: &[f64]) -> Option<f64> {
        Some(self.model.as_ref()?.predict_with(x, &mut self.scratch))
    }

    fn clone_box(&self) -> Box<dyn Estimator> {
        Box::new(self.clone())
    }
}
