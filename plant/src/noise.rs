//! Gaussian noise that reproduces NumPy's legacy global generator draw for draw.
//!
//! `np.random.seed(s); np.random.normal(0, sigma, n)` uses MT19937 seeded with
//! `init_genrand(s)`, 53-bit doubles from two 32-bit outputs, and the Marsaglia polar method
//! that caches the second value of each pair. `rand_mt` provides MT19937; no crate provides
//! NumPy's legacy polar step with its caching, so those few lines are written here.

use rand_mt::Mt;

/// Seeded normal draws, identical to NumPy's `RandomState(seed).normal`.
#[derive(Debug, Clone)]
pub struct NumpyLegacyNormal {
    mt: Mt,
    cached: Option<f64>,
}

impl NumpyLegacyNormal {
    /// Same state as `np.random.seed(seed)`.
    pub fn new(seed: u32) -> Self {
        Self { mt: Mt::new(seed), cached: None }
    }

    /// `random_sample()`: a double in [0, 1) from 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        let a = (self.mt.next_u32() >> 5) as f64;
        let b = (self.mt.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// `standard_normal()` of the legacy generator.
    pub fn standard_normal(&mut self) -> f64 {
        if let Some(g) = self.cached.take() {
            return g;
        }
        loop {
            let x1 = 2.0 * self.uniform() - 1.0;
            let x2 = 2.0 * self.uniform() - 1.0;
            let r2 = x1 * x1 + x2 * x2;
            if r2 < 1.0 && r2 != 0.0 {
                let f = (-2.0 * r2.ln() / r2).sqrt();
                self.cached = Some(f * x1);
                return f * x2;
            }
        }
    }

    /// `normal(mean, std)`: `mean + std * standard_normal()`, as NumPy computes it.
    pub fn normal(&mut self, mean: f64, std: f64) -> f64 {
        mean + std * self.standard_normal()
    }
}
