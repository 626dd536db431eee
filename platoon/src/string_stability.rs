//! `platoon string-stability`: the leader drives a sinusoid at each frequency of a sweep,
//! and each vehicle's speed is fitted, once the platoon has settled, with a sinusoid of that
//! frequency; the gain of a pair is the follower's amplitude over its predecessor's, the
//! measured |Gamma(j w)| the literature draws against frequency (Ploeg et al. 2011, Feng et
//! al. 2019). Speeds rather than spacing errors: for followers of one linear law the
//! transfer functions of positions, speeds, accelerations and spacing errors are the same,
//! and speeds are never zero where a controller tracks its reference exactly (spacing
//! errors are, and their ratios are noise then).

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

use crate::config::RunConfig;
use crate::controllers::Controller;
use crate::nodes::{LEARNER_NODE, SIM_NODE};
use crate::pipeline::run;
use platoon_control::laws::{critical_time_gap, string_gain, STRING_STABLE_TOLERANCE};
use platoon_control::mpc::MpcParams;

/// How a sweep is driven.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSpec {
    /// The leader's frequencies [Hz].
    pub frequencies_hz: Vec<f64>,
    /// The leader's mean speed [m/s].
    pub speed_mps: f64,
    /// The largest amplitude [m/s]; at each frequency the amplitude is at most
    /// `peak_acceleration_mps2 / w`, so that no law saturates.
    pub amplitude_mps: f64,
    /// The leader's largest acceleration [m/s^2].
    pub peak_acceleration_mps2: f64,
    /// Time before the fit, for the start to die out [s].
    pub settle_s: f64,
    /// Periods fitted after it (at least 20 s of them).
    pub periods: u32,
    /// Followers.
    pub followers: usize,
    /// Seed of the simulator's noise and the learner.
    pub seed: u32,
}

impl SweepSpec {
    /// Refuses a sweep that could not measure anything, naming the option and its range.
    pub fn validate(&self) -> Result<(), param_schema::RangeError> {
        let refuse = |key: &str, value: String, allowed: &str| Err(param_schema::RangeError { key: key.into(), value, allowed: allowed.into() });
        if self.frequencies_hz.is_empty() || self.frequencies_hz.iter().any(|f| !(f.is_finite() && *f > 0.0)) {
            return refuse("frequencies_hz", format!("{:?}", self.frequencies_hz), "one or more, each above 0 Hz (and below the Nyquist frequency 1/(2 dt))");
        }
        for (key, value) in [("amplitude_mps", self.amplitude_mps), ("peak_acceleration_mps2", self.peak_acceleration_mps2)] {
            if !(value.is_finite() && value > 0.0) {
                return refuse(key, format!("{value:?}"), "above 0");
            }
        }
        if !self.speed_mps.is_finite() {
            return refuse("speed_mps", format!("{:?}", self.speed_mps), "finite");
        }
        if !(self.settle_s.is_finite() && self.settle_s >= 0.0) {
            return refuse("settle_s", format!("{:?}", self.settle_s), "0 s or more");
        }
        if self.periods == 0 {
            return refuse("periods", "0".into(), "1 or more");
        }
        if self.followers == 0 {
            return refuse("followers", "0".into(), "1 or more (2 or more for a pair of followers)");
        }
        Ok(())
    }
}

impl Default for SweepSpec {
    fn default() -> Self {
        Self {
            frequencies_hz: vec![0.02, 0.05, 0.1, 0.2, 0.5, 1.0],
            speed_mps: 100.0 / 3.6,
            amplitude_mps: 10.0 / 3.6,
            peak_acceleration_mps2: 1.0,
            settle_s: 150.0,
            periods: 10,
            followers: 4,
            seed: 1,
        }
    }
}

/// What one frequency of a sweep gave.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrequencyGains {
    pub frequency_hz: f64,
    /// The leader's amplitude [m/s].
    pub leader_amplitude_mps: f64,
    /// Each follower's fitted speed amplitude [m/s].
    pub amplitudes_mps: Vec<f64>,
    /// Their standard errors [m/s] ([`Fit`]).
    pub standard_errors_mps: Vec<f64>,
    /// Per follower: its amplitude over the vehicle ahead's (the first follower's over the
    /// leader's); `None` where the vehicle ahead's is below [`AMPLITUDE_FLOOR`] of the
    /// leader's, a motion too small to have a ratio (the pair attenuates), or where either
    /// amplitude is within the noise (`below_noise`).
    pub gains: Vec<Option<f64>>,
    /// Per follower: its gain is not measured because an amplitude of the pair is not
    /// [`SIGNIFICANT_STANDARD_ERRORS`] standard errors above the noise of its fit.
    pub below_noise: Vec<bool>,
    /// The largest gain of a pair of followers (the first follower's excluded: it follows
    /// the leader's reference, not a vehicle of its law), `None` where none is measured.
    pub max_follower_gain: Option<f64>,
    /// The law's analytic |Gamma| (`platoon_control::laws::string_gain`), for the
    /// per-vehicle laws.
    pub analytic: Option<f64>,
}

/// Below this fraction of the leader's amplitude a vehicle ahead counts as still.
pub const AMPLITUDE_FLOOR: f64 = 1e-6;

/// A gain is measured only where both amplitudes exceed this many standard errors of their
/// fits: below it the actuator's noise, not the leader's sinusoid, decides the ratio.
pub const SIGNIFICANT_STANDARD_ERRORS: f64 = 4.0;

/// A sinusoid fitted to samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Fit {
    /// Its amplitude [the samples' unit].
    pub amplitude: f64,
    /// The amplitude's standard error from the residuals, corrected for their spectrum at the
    /// fitted frequency (the noise here is lag-filtered, not white).
    pub standard_error: f64,
}

impl Fit {
    /// Whether the amplitude stands out of the noise (an exact fit always does).
    fn significant(&self) -> bool {
        self.amplitude > SIGNIFICANT_STANDARD_ERRORS * self.standard_error || self.standard_error == 0.0
    }
}

/// The sinusoid at `omega` [rad/s] in `samples` taken every `dt_s` from `t0_s` on: the
/// least-squares fit of `c + a sin(w t) + b cos(w t)`, amplitude `sqrt(a^2 + b^2)`; NaN
/// where the samples cannot tell the terms apart (less than a period).
pub fn fit_sinusoid(samples: &[f64], t0_s: f64, dt_s: f64, omega: f64) -> Fit {
    let basis = |k: usize| {
        let t = t0_s + k as f64 * dt_s;
        Vector3::new(1.0, (omega * t).sin(), (omega * t).cos())
    };
    let mut normal = Matrix3::<f64>::zeros();
    let mut rhs = Vector3::<f64>::zeros();
    for (k, &y) in samples.iter().enumerate() {
        let b = basis(k);
        normal += b * b.transpose();
        rhs += b * y;
    }
    let nan = Fit { amplitude: f64::NAN, standard_error: f64::NAN };
    let (Some(x), Some(inverse)) = (normal.lu().solve(&rhs), normal.try_inverse()) else { return nan };
    let amplitude = x[1].hypot(x[2]);
    let residuals: Vec<f64> = samples.iter().enumerate().map(|(k, &y)| y - basis(k).dot(&x)).collect();
    let n = residuals.len();
    if n <= 3 {
        return nan;
    }
    let variance = residuals.iter().map(|r| r * r).sum::<f64>() / (n - 3) as f64;
    // Coloured noise: the residuals' spectral density at w over their variance (a Bartlett
    // -windowed sum of autocorrelations, cos-weighted at w), the factor by which the
    // amplitude's variance exceeds white noise's.
    let energy: f64 = residuals.iter().map(|r| r * r).sum();
    let window = (n / 10).max(1);
    let mut inflation = 1.0;
    if energy > 0.0 {
        for lag in 1..window {
            let rho = residuals.iter().zip(&residuals[lag..]).map(|(a, b)| a * b).sum::<f64>() / energy;
            inflation += 2.0 * (1.0 - lag as f64 / window as f64) * rho * (omega * lag as f64 * dt_s).cos();
        }
    }
    let inflation = inflation.max(0.0);
    // The amplitude's variance along the fitted direction (a, b) / amplitude.
    let direction = if amplitude > 0.0 { Vector3::new(0.0, x[1] / amplitude, x[2] / amplitude) } else { Vector3::new(0.0, 1.0, 0.0) };
    let standard_error = (variance * inflation * direction.dot(&(inverse * direction))).max(0.0).sqrt();
    Fit { amplitude, standard_error }
}

/// A controller's sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sweep {
    pub controller: &'static str,
    /// Per frequency, in the order given.
    pub frequencies: Vec<FrequencyGains>,
    /// For a per-vehicle law, the time gap from which it is string stable by its analytic
    /// gain, its other parameters as run ([`critical_time_gap`]) [s].
    pub critical_time_gap_s: Option<f64>,
}

/// The sweep of `controller` on `config` (its error model, noise and parameters), one
/// in-process run per frequency on `jobs` threads.
pub fn sweep(config: &RunConfig, controller: &'static Controller, spec: &SweepSpec, jobs: usize) -> anyhow::Result<Sweep> {
    spec.validate()?;
    let runs = crate::sweep::parallel_map(&spec.frequencies_hz, jobs, |&f| at_frequency(config, controller, spec, f), |_| {});
    let mut frequencies = Vec::new();
    let mut critical_time_gap_s = None;
    for run in runs {
        let (gains, mpc, dt_s) = run?;
        frequencies.push(gains);
        critical_time_gap_s = critical_time_gap(&mpc.laws(), mpc.tau_of_laws(), dt_s);
    }
    Ok(Sweep { controller: controller.name, frequencies, critical_time_gap_s })
}

/// One frequency's gains, with the controller's parameters and step [s] as run.
fn at_frequency(config: &RunConfig, controller: &Controller, spec: &SweepSpec, frequency_hz: f64) -> anyhow::Result<(FrequencyGains, MpcParams, f64)> {
    let omega = 2.0 * std::f64::consts::PI * frequency_hz;
    let amplitude = spec.amplitude_mps.min(spec.peak_acceleration_mps2 / omega);
    let fit_s = (f64::from(spec.periods) / frequency_hz).max(20.0);
    let mut config = config.clone();
    let set = |config: &mut RunConfig, key: &str, value: f64| config.set(SIM_NODE, &format!("scenario.manoeuvre.{key}"), &value.to_string());
    config.set(SIM_NODE, "scenario.manoeuvre.profile", "sinusoid");
    config.set(SIM_NODE, "scenario.manoeuvre.followers", &spec.followers.to_string());
    set(&mut config, "speed_mps", spec.speed_mps);
    set(&mut config, "amplitude_mps", amplitude);
    set(&mut config, "frequency_hz", frequency_hz);
    set(&mut config, "start_s", 0.0);
    set(&mut config, "duration_s", spec.settle_s + fit_s);
    config.set(SIM_NODE, "sim.seed", &spec.seed.to_string());
    config.set(LEARNER_NODE, "seed", &spec.seed.to_string());
    let params = config.prepare(controller)?;
    let sim = params.sim()?;
    let scenario = sim.scenario().clone();
    let learner = if controller.learns() { Some(params.learner()?) } else { None };
    let record = run(sim, params.mpc()?, learner)?;
    let dt = scenario.dt_s;
    if frequency_hz >= 0.5 / dt {
        anyhow::bail!(
            "frequency {frequency_hz} Hz: at or above the Nyquist frequency {} Hz of steps of {dt} s, where a sinusoid cannot be told from its alias",
            0.5 / dt
        );
    }
    let first = ((spec.settle_s / dt).round() as usize).min(record.states.len());
    let t0 = first as f64 * dt;
    let leader = fit_sinusoid(&scenario.leader.speed_mps[first..record.states.len()], t0, dt, omega);
    let fits: Vec<Fit> = (0..spec.followers)
        .map(|i| {
            let speeds: Vec<f64> = record.states[first..].iter().map(|s| s.vehicles[i].speed_mps).collect();
            fit_sinusoid(&speeds, t0, dt, omega)
        })
        .collect();
    let ahead = |i: usize| if i == 0 { leader } else { fits[i - 1] };
    let still = |i: usize| ahead(i).amplitude < AMPLITUDE_FLOOR * leader.amplitude;
    let below_noise: Vec<bool> = (0..spec.followers).map(|i| !(still(i) || ahead(i).significant() && fits[i].significant())).collect();
    let gains: Vec<Option<f64>> = (0..spec.followers).map(|i| (!still(i) && !below_noise[i]).then(|| fits[i].amplitude / ahead(i).amplitude)).collect();
    let max_follower_gain = gains.iter().skip(1).flatten().copied().reduce(f64::max);
    let mpc = &params.mpc;
    let analytic = string_gain(&mpc.laws(), mpc.tau_of_laws(), dt, frequency_hz);
    let (amplitudes_mps, standard_errors_mps) = fits.iter().map(|f| (f.amplitude, f.standard_error)).unzip();
    Ok((
        FrequencyGains {
            frequency_hz,
            leader_amplitude_mps: leader.amplitude,
            amplitudes_mps,
            standard_errors_mps,
            gains,
            below_noise,
            max_follower_gain,
            analytic,
        },
        params.mpc,
        dt,
    ))
}

/// The sweep as a table: a row per frequency, a column per pair.
pub fn table(controller: &Controller, sweep: &Sweep) -> String {
    use std::fmt::Write as _;
    let rows = &sweep.frequencies;
    let followers = rows.first().map_or(0, |r| r.gains.len());
    let mut out = format!("String stability of {}: speed amplitude of each vehicle over the one ahead's\n", controller.label);
    let pairs: Vec<String> = (0..followers).map(|i| if i == 0 { "L->1".to_owned() } else { format!("{i}->{}", i + 1) }).collect();
    write!(out, "{:>10} {:>10}", "f [Hz]", "lead [m/s]").unwrap();
    for p in &pairs {
        write!(out, " {p:>7}").unwrap();
    }
    writeln!(out, " {:>7} {:>8}", "max", "analytic").unwrap();
    for r in rows {
        write!(out, "{:>10} {:>10.4}", r.frequency_hz, r.leader_amplitude_mps).unwrap();
        for (g, noise) in r.gains.iter().zip(&r.below_noise) {
            let cell = match g {
                Some(g) => format!("{g:.4}"),
                None if *noise => "noise".to_owned(),
                None => "-".to_owned(),
            };
            write!(out, " {cell:>7}").unwrap();
        }
        let analytic = r.analytic.map_or_else(|| "-".to_owned(), |a| format!("{a:.4}"));
        let max = r.max_follower_gain.map_or_else(|| "-".to_owned(), |g| format!("{g:.4}"));
        writeln!(out, " {max:>7} {analytic:>8}").unwrap();
    }
    match rows.iter().filter_map(|r| r.max_follower_gain).reduce(f64::max) {
        None => writeln!(out, "no gain of a pair of followers measured: no verdict").unwrap(),
        Some(worst) => {
            let verdict = if worst <= 1.0 + STRING_STABLE_TOLERANCE {
                "string stable at every frequency swept"
            } else {
                "NOT string stable: a pair of followers amplifies"
            };
            writeln!(out, "largest gain of a pair of followers: {worst:.4} ({verdict}; tolerance {STRING_STABLE_TOLERANCE})").unwrap();
        }
    }
    let noisy = rows.iter().flat_map(|r| r.below_noise.iter().skip(1)).filter(|&&n| n).count();
    if noisy > 0 {
        writeln!(
            out,
            "{noisy} gains of a pair of followers not measured (`noise`): an amplitude within {SIGNIFICANT_STANDARD_ERRORS} standard errors of its fit; more --periods or a larger --amplitude-mps measure them"
        )
        .unwrap();
    }
    if let Some(h) = sweep.critical_time_gap_s {
        writeln!(out, "analytic: string stable from a time gap of {h:.3} s on, the law's other gains as run").unwrap();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_recovers_a_sinusoid_beside_a_constant_and_a_second_frequency() {
        let (dt, w) = (0.1, 2.0 * std::f64::consts::PI * 0.3);
        // 0.3 Hz is not a whole number of steps per period: the fit does not need one.
        let samples: Vec<f64> = (0..600).map(|k| 12.0 + 0.7 * (w * (5.0 + k as f64 * dt) + 0.4).sin()).collect();
        let fit = fit_sinusoid(&samples, 5.0, dt, w);
        assert!((fit.amplitude - 0.7).abs() < 1e-12 && fit.standard_error < 1e-12, "{fit:?}");
        // Another frequency over whole periods of both leaves the amplitude at w.
        let w2 = 3.0 * w;
        let mixed: Vec<f64> = (0..2000).map(|k| 0.5 * (w * k as f64 * dt).cos() + 2.0 * (w2 * k as f64 * dt).sin()).collect();
        assert!((fit_sinusoid(&mixed, 0.0, dt, w).amplitude - 0.5).abs() < 1e-3);
        assert!(fit_sinusoid(&[1.0], 0.0, dt, w).amplitude.is_nan());
    }

    #[test]
    fn the_standard_error_is_the_spread_of_amplitudes_fitted_in_coloured_noise() {
        let (dt, w) = (0.1, 2.0 * std::f64::consts::PI * 0.5);
        // A small sinusoid in lag-filtered noise (AR(1), as the plant filters the actuator's)
        // over 100 seeds: the standard error each fit states is the spread the fits show.
        let fits: Vec<Fit> = (0..100)
            .map(|seed| {
                let mut noise = platoon_plant::noise::NumpyLegacyNormal::new(seed);
                let mut filtered = 0.0;
                let samples: Vec<f64> = (0..400)
                    .map(|k| {
                        filtered = 0.8 * filtered + 0.2 * noise.normal(0.0, 1.0);
                        0.3 * (w * k as f64 * dt).sin() + filtered
                    })
                    .collect();
                fit_sinusoid(&samples, 0.0, dt, w)
            })
            .collect();
        let mean = fits.iter().map(|f| f.amplitude).sum::<f64>() / 100.0;
        let spread = (fits.iter().map(|f| (f.amplitude - mean).powi(2)).sum::<f64>() / 99.0).sqrt();
        let stated = fits.iter().map(|f| f.standard_error).sum::<f64>() / 100.0;
        assert!((stated / spread - 1.0).abs() < 0.3, "stated {stated}, spread {spread}");
        // The white-noise formula states sqrt(0.36 / 0.118) = 1.75 times less for this AR(1)
        // at 0.5 Hz: the correction is what the test checks.
        assert!(spread > 0.01 && (mean - 0.3).abs() < 3.0 * spread, "{mean} {spread}");
    }
}
