//! A small fully connected network (ReLU hidden layers, one linear output) trained with Adam
//! on mean squared error, with input/output standardization and seeded initialization and
//! shuffling. Written by hand: for 3 -> 64 -> 1 on batches of 32, preallocated loops are
//! 10-100x faster per retrain than candle or burn here and build in seconds (BENCHMARKS.md);
//! nalgebra's dynamic matrices would allocate on every product of the inner loop.

use multiversion::multiversion;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Training settings (Keras names and defaults where they exist).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct NetParams {
    /// ReLU units per hidden layer, at most 8 layers.
    #[schemars(length(max = 8), extend("items" = {"type": "integer", "minimum": 1, "maximum": 4096, "x-unit": "units"}))]
    pub hidden_layers: Vec<usize>,
    /// Adam learning rate.
    #[schemars(range(max = 1.0), extend("exclusiveMinimum" = 0.0))]
    pub learning_rate: f64,
    /// Adam beta1.
    #[schemars(range(min = 0.0), extend("exclusiveMaximum" = 1.0))]
    pub beta1: f64,
    /// Adam beta2.
    #[schemars(range(min = 0.0), extend("exclusiveMaximum" = 1.0))]
    pub beta2: f64,
    /// Adam epsilon (Keras: 1e-7).
    #[schemars(range(max = 1.0), extend("exclusiveMinimum" = 0.0))]
    pub epsilon: f64,
    /// Passes over the training samples per retrain (the paper's Table 3: 100; 25 at Cth = 5
    /// keeps PERL within 1.4x the oracle's CAE_p, where 100 gives 2.3x).
    #[schemars(range(min = 1, max = 100000))]
    pub epochs: u32,
    /// Samples per gradient step.
    #[schemars(range(min = 1, max = 100000), extend("x-unit" = "samples"))]
    pub batch_size: usize,
    /// Fraction of the samples held out for validation, taken from the end as Keras does.
    #[schemars(range(min = 0.0, max = 0.9))]
    pub validation_split: f64,
    /// Standardize inputs and target with the training samples' mean and std.
    pub standardize: bool,
    /// Inputs are divided by at least this when standardized: a column the samples barely
    /// vary in (a robot cruising at one speed) would otherwise put a small departure many
    /// standard deviations out, where the network extrapolates wildly. 0: no floor, only a
    /// constant column keeps unit scale (the simulations).
    #[schemars(range(min = 0.0, max = 100.0), extend("x-unit" = "m/s"))]
    pub min_input_std: f64,
}

impl Default for NetParams {
    fn default() -> Self {
        Self {
            hidden_layers: vec![64],
            learning_rate: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-7,
            epochs: 25,
            batch_size: 32,
            validation_split: 0.2,
            standardize: true,
            min_input_std: 0.0,
        }
    }
}

/// Mean and standard deviation per column, to map values to zero mean and unit variance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Scaler {
    mean: Vec<f64>,
    std: Vec<f64>,
}

impl Scaler {
    fn identity(n: usize) -> Self {
        Self { mean: vec![0.0; n], std: vec![1.0; n] }
    }

    /// The scaler of `rows`, with a standard deviation of at least `min_std`.
    fn fit<'a>(rows: impl Iterator<Item = &'a [f64]> + Clone, n: usize, min_std: f64) -> Self {
        let count = rows.clone().count().max(1) as f64;
        let mut mean = vec![0.0; n];
        for r in rows.clone() {
            for (m, x) in mean.iter_mut().zip(r) {
                *m += x / count;
            }
        }
        let mut var = vec![0.0; n];
        for r in rows {
            for ((v, x), m) in var.iter_mut().zip(r).zip(&mean) {
                *v += (x - m) * (x - m) / count;
            }
        }
        // Without a floor, a constant column keeps unit scale rather than dividing by zero.
        let std = var
            .iter()
            .map(|v| {
                if *v > 1e-12 {
                    v.sqrt().max(min_std)
                } else if min_std > 0.0 {
                    min_std
                } else {
                    1.0
                }
            })
            .collect();
        Self { mean, std }
    }
}

/// One dense layer `y = W x + b`. W is stored input-major (`w[j * outputs + o]`), so the
/// inner loops run over the outputs, contiguous, and vectorize.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Layer {
    inputs: usize,
    outputs: usize,
    w: Vec<f64>,
    b: Vec<f64>,
}

/// `sum a_k b_k` with eight partial sums: one running sum is a chain of dependent adds the
/// processor cannot overlap; eight vectorize into one SIMD accumulator.
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let rest: f64 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f64>() + rest
}

impl Layer {
    /// `out = W x + b`, through a ReLU unless `last`.
    #[inline(always)]
    fn forward(&self, x: &[f64], out: &mut Vec<f64>, last: bool) {
        out.clear();
        if self.outputs == 1 {
            // The output layer: one dot product (the general loop would run length-1 loops).
            let z = self.b[0] + dot(&self.w, x);
            out.push(if last { z } else { z.max(0.0) });
            return;
        }
        // The bias with the first input's term, then the others': no copy of the bias first
        // (a call to memcpy per sample), the same sums in the same order.
        let (first, rest) = self.w.split_at(self.outputs);
        out.extend(self.b.iter().zip(first).map(|(b, w)| b + w * x[0]));
        for (j, &xj) in x.iter().enumerate().skip(1) {
            let col = &rest[(j - 1) * self.outputs..j * self.outputs];
            for (o, w) in out.iter_mut().zip(col) {
                *o += w * xj;
            }
        }
        if !last {
            // A compare and select vectorizes where `f64::max` (NaN rules) does not; both map
            // NaN to 0.
            out.iter_mut().for_each(|o| *o = if *o > 0.0 { *o } else { 0.0 });
        }
    }
}

/// Buffers for [`Model::predict_with`].
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    a: Vec<f64>,
    z: Vec<f64>,
}

/// A trained network with its scalers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Model {
    layers: Vec<Layer>,
    x_scale: Scaler,
    y_scale: Scaler,
}

/// Outcome of one training run.
#[derive(Debug, Clone)]
pub struct Trained {
    pub model: Model,
    /// MSE on the training samples after the last epoch, in target units squared.
    pub train_loss: f64,
    /// MSE on the validation samples (NaN without any), in target units squared.
    pub validation_loss: f64,
    /// The validation samples, so another model can be scored on the same ones.
    pub validation: Vec<(Vec<f64>, f64)>,
}

impl Model {
    /// Glorot-uniform weights and zero biases, as Keras initializes dense layers.
    fn new(inputs: usize, hidden: &[usize], rng: &mut ChaCha8Rng) -> Self {
        let mut layers = Vec::new();
        let mut fan_in = inputs;
        for &fan_out in hidden.iter().chain(std::iter::once(&1)) {
            let limit = (6.0 / (fan_in + fan_out) as f64).sqrt();
            let w = (0..fan_in * fan_out).map(|_| rng.gen_range(-limit..limit)).collect();
            layers.push(Layer { inputs: fan_in, outputs: fan_out, w, b: vec![0.0; fan_out] });
            fan_in = fan_out;
        }
        Self { layers, x_scale: Scaler::identity(inputs), y_scale: Scaler::identity(1) }
    }

    pub fn inputs(&self) -> usize {
        self.layers[0].inputs
    }

    /// The prediction for one input row (in target units).
    pub fn predict(&self, x: &[f64]) -> f64 {
        self.predict_with(x, &mut Scratch::default())
    }

    /// [`Model::predict`] reusing `scratch`'s buffers (no allocation once they are grown).
    /// Inlined, so [`train`]'s losses are computed in its AVX2 version.
    #[inline(always)]
    pub fn predict_with(&self, x: &[f64], scratch: &mut Scratch) -> f64 {
        let Scratch { a, z } = scratch;
        a.clear();
        a.extend(x.iter().zip(&self.x_scale.mean).zip(&self.x_scale.std).map(|((x, m), s)| (x - m) / s));
        for (li, layer) in self.layers.iter().enumerate() {
            layer.forward(a, z, li + 1 == self.layers.len());
            std::mem::swap(a, z);
        }
        a[0] * self.y_scale.std[0] + self.y_scale.mean[0]
    }

    /// Mean squared error over `samples` (NaN when there are none).
    #[inline(always)]
    pub fn mse(&self, samples: &[(Vec<f64>, f64)]) -> f64 {
        if samples.is_empty() {
            return f64::NAN;
        }
        let mut scratch = Scratch::default();
        samples.iter().map(|(x, y)| (self.predict_with(x, &mut scratch) - y).powi(2)).sum::<f64>() / samples.len() as f64
    }
}

/// Adam state for one parameter vector.
struct Moments {
    m: Vec<f64>,
    v: Vec<f64>,
}

impl Moments {
    fn new(n: usize) -> Self {
        Self { m: vec![0.0; n], v: vec![0.0; n] }
    }

    /// Keras' Adam update: `lr_t = lr sqrt(1 - b2^t) / (1 - b1^t)`,
    /// `w -= lr_t m / (sqrt(v) + eps)`.
    #[inline(always)]
    fn step(&mut self, w: &mut [f64], g: &[f64], p: &NetParams, lr_t: f64) {
        // Zipped iterators: no bounds checks, so the square roots and divisions vectorize.
        for (((w, g), m), v) in w.iter_mut().zip(g).zip(&mut self.m).zip(&mut self.v) {
            *m = p.beta1 * *m + (1.0 - p.beta1) * g;
            *v = p.beta2 * *v + (1.0 - p.beta2) * g * g;
            *w -= lr_t * *m / (v.sqrt() + p.epsilon);
        }
    }
}

/// Buffers of one backpropagation: activations per layer (index 0: the input), deltas,
/// and the gradients of the batch loss.
struct Workspace {
    act: Vec<Vec<f64>>,
    delta: Vec<Vec<f64>>,
    grad_w: Vec<Vec<f64>>,
    grad_b: Vec<Vec<f64>>,
}

impl Workspace {
    fn new(model: &Model) -> Self {
        let widths: Vec<usize> = std::iter::once(model.inputs()).chain(model.layers.iter().map(|l| l.outputs)).collect();
        Self {
            act: widths.iter().map(|&w| vec![0.0; w]).collect(),
            delta: widths.iter().map(|&w| vec![0.0; w]).collect(),
            grad_w: model.layers.iter().map(|l| vec![0.0; l.w.len()]).collect(),
            grad_b: model.layers.iter().map(|l| vec![0.0; l.b.len()]).collect(),
        }
    }

    /// Gradients of the mean squared error over `batch` (standardized units).
    #[inline(always)]
    fn gradients(&mut self, model: &Model, xs: &[Vec<f64>], ys: &[f64], batch: &[usize]) {
        let n_layers = model.layers.len();
        self.grad_w.iter_mut().for_each(|g| g.iter_mut().for_each(|x| *x = 0.0));
        self.grad_b.iter_mut().for_each(|g| g.iter_mut().for_each(|x| *x = 0.0));
        let scale = 2.0 / batch.len() as f64;
        for &i in batch {
            // Element by element: a copy of a few values is cheaper than a call to memcpy.
            for (a, x) in self.act[0].iter_mut().zip(&xs[i]) {
                *a = *x;
            }
            for (li, layer) in model.layers.iter().enumerate() {
                let (before, after) = self.act.split_at_mut(li + 1);
                layer.forward(&before[li], &mut after[0], li + 1 == n_layers);
            }
            self.delta[n_layers][0] = scale * (self.act[n_layers][0] - ys[i]);
            for li in (0..n_layers).rev() {
                let layer = &model.layers[li];
                let (lower, upper) = self.delta.split_at_mut(li + 1);
                let d_out = &upper[0];
                for (g, d) in self.grad_b[li].iter_mut().zip(d_out) {
                    *g += d;
                }
                if layer.outputs == 1 {
                    // Contiguous over the inputs, as W of a one-output layer is one row.
                    let d = d_out[0];
                    for (g, x) in self.grad_w[li].iter_mut().zip(&self.act[li]) {
                        *g += d * x;
                    }
                    if li > 0 {
                        let n = layer.inputs;
                        let (l, w, x) = (&mut lower[li][..n], &layer.w[..n], &self.act[li][..n]);
                        for k in 0..n {
                            l[k] = if x[k] > 0.0 { w[k] * d } else { 0.0 };
                        }
                    }
                    continue;
                }
                for (j, &xj) in self.act[li].iter().enumerate() {
                    let grad = &mut self.grad_w[li][j * layer.outputs..(j + 1) * layer.outputs];
                    for (g, d) in grad.iter_mut().zip(d_out) {
                        *g += d * xj;
                    }
                    if li > 0 {
                        // Through the ReLU of the layer below: zero where it was inactive.
                        lower[li][j] = if xj > 0.0 { dot(&layer.w[j * layer.outputs..(j + 1) * layer.outputs], d_out) } else { 0.0 };
                    }
                }
            }
        }
    }
}

/// Trains on `samples` (input row, target). Compiled also for AVX2, chosen at run time
/// where the processor has it: twice the lanes of the SSE2 baseline; without fused
/// multiply-adds and with the same order of operations, so the results are bit-identical
/// either way. Starts from `warm` when given (keeping its
/// scalers, so its weights stay meaningful), else from a fresh Glorot initialization drawn
/// from `seed`. The same samples, parameters and seed give bit-identical results.
#[multiversion(targets("x86_64+avx2"))]
pub fn train(samples: &[(Vec<f64>, f64)], params: &NetParams, warm: Option<&Model>, seed: u64) -> Trained {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let inputs = samples.first().map_or(warm.map_or(1, Model::inputs), |s| s.0.len());
    let n_val = (samples.len() as f64 * params.validation_split).floor() as usize;
    let (fit, val) = samples.split_at(samples.len() - n_val);
    let mut model = match warm {
        Some(m) => m.clone(),
        None => {
            let mut m = Model::new(inputs, &params.hidden_layers, &mut rng);
            if params.standardize && !fit.is_empty() {
                m.x_scale = Scaler::fit(fit.iter().map(|s| s.0.as_slice()), inputs, params.min_input_std);
                let ys: Vec<[f64; 1]> = fit.iter().map(|s| [s.1]).collect();
                m.y_scale = Scaler::fit(ys.iter().map(|y| y.as_slice()), 1, 0.0);
            }
            m
        }
    };
    // Standardized copies of the training samples.
    let xs: Vec<Vec<f64>> =
        fit.iter().map(|(x, _)| x.iter().zip(&model.x_scale.mean).zip(&model.x_scale.std).map(|((x, m), s)| (x - m) / s).collect()).collect();
    let ys: Vec<f64> = fit.iter().map(|(_, y)| (y - model.y_scale.mean[0]) / model.y_scale.std[0]).collect();

    let n_layers = model.layers.len();
    let mut moments_w: Vec<Moments> = model.layers.iter().map(|l| Moments::new(l.w.len())).collect();
    let mut moments_b: Vec<Moments> = model.layers.iter().map(|l| Moments::new(l.b.len())).collect();
    let mut work = Workspace::new(&model);
    let mut order: Vec<usize> = (0..xs.len()).collect();
    let mut t = 0i32;
    for _ in 0..params.epochs {
        order.shuffle(&mut rng);
        for batch in order.chunks(params.batch_size) {
            work.gradients(&model, &xs, &ys, batch);
            t += 1;
            let lr_t = params.learning_rate * (1.0 - params.beta2.powi(t)).sqrt() / (1.0 - params.beta1.powi(t));
            for li in 0..n_layers {
                moments_w[li].step(&mut model.layers[li].w, &work.grad_w[li], params, lr_t);
                moments_b[li].step(&mut model.layers[li].b, &work.grad_b[li], params, lr_t);
            }
        }
    }
    let validation: Vec<(Vec<f64>, f64)> = val.to_vec();
    Trained { train_loss: model.mse(fit), validation_loss: model.mse(&validation), validation, model }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize, f: impl Fn(f64, f64) -> f64) -> Vec<(Vec<f64>, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        (0..n)
            .map(|_| {
                let (a, b) = (rng.gen_range(10.0..30.0), rng.gen_range(-2.0..2.0));
                (vec![a, b], f(a, b))
            })
            .collect()
    }

    #[test]
    fn learns_a_smooth_nonlinear_map() {
        let f = |a: f64, b: f64| -0.01 * a * a + 3.0 + 0.5 * b;
        let samples = data(400, f);
        let spread = {
            let m = samples.iter().map(|s| s.1).sum::<f64>() / 400.0;
            samples.iter().map(|s| (s.1 - m).powi(2)).sum::<f64>() / 400.0
        };
        let t = train(&samples, &NetParams { epochs: 100, ..NetParams::default() }, None, 1);
        assert!(t.validation_loss < spread / 100.0, "val {} vs variance {spread}", t.validation_loss);
        // On a grid over the sampled region the error stays small everywhere.
        let grid: Vec<(f64, f64)> = (0..9).flat_map(|i| (0..5).map(move |j| (11.0 + 2.25 * i as f64, -1.8 + 0.9 * j as f64))).collect();
        let worst = grid.iter().map(|&(a, b)| (t.model.predict(&[a, b]) - f(a, b)).abs()).fold(0.0, f64::max);
        assert!(worst < 0.3, "worst grid error {worst} (target std {})", spread.sqrt());
    }

    #[test]
    fn same_seed_same_bits_other_seed_differs() {
        let samples = data(100, |a, b| a * 0.1 + b);
        let p = NetParams { epochs: 5, ..NetParams::default() };
        let a = train(&samples, &p, None, 3).model;
        let b = train(&samples, &p, None, 3).model;
        let c = train(&samples, &p, None, 4).model;
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn gradients_match_finite_differences() {
        let samples = data(12, |a, b| a * 0.05 - b);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let model = Model::new(2, &[5, 4], &mut rng);
        let xs: Vec<Vec<f64>> = samples.iter().map(|s| s.0.clone()).collect();
        let ys: Vec<f64> = samples.iter().map(|s| s.1).collect();
        let batch: Vec<usize> = (0..xs.len()).collect();
        let mut work = Workspace::new(&model);
        work.gradients(&model, &xs, &ys, &batch);
        // Identity scalers: the model's own MSE is the loss the gradients are of.
        let loss = |m: &Model| m.mse(&samples);
        let h = 1e-6;
        for li in 0..model.layers.len() {
            for k in 0..model.layers[li].w.len() {
                let (mut up, mut down) = (model.clone(), model.clone());
                up.layers[li].w[k] += h;
                down.layers[li].w[k] -= h;
                let numeric = (loss(&up) - loss(&down)) / (2.0 * h);
                let analytic = work.grad_w[li][k];
                assert!((numeric - analytic).abs() <= 1e-5 * (1.0 + analytic.abs()), "layer {li} w[{k}]: {analytic} vs {numeric}");
            }
            for k in 0..model.layers[li].b.len() {
                let (mut up, mut down) = (model.clone(), model.clone());
                up.layers[li].b[k] += h;
                down.layers[li].b[k] -= h;
                let numeric = (loss(&up) - loss(&down)) / (2.0 * h);
                assert!((numeric - work.grad_b[li][k]).abs() <= 1e-5 * (1.0 + numeric.abs()), "layer {li} b[{k}]");
            }
        }
    }
}
