//! The correctors beside the paper's PERL on its four tests (reference-code physics, seeds
//! 1-5): the offset-free correction meets its floors, PERL stays near the oracle with a
//! bounded seed-to-seed spread and a largest speed error no larger than physics's, and the
//! oracle, which knows the actuator's map exactly, gives the same errors whatever the error
//! model.

mod common;

use platoon::controllers::CONTROLLERS;
use platoon_plant::metrics::ErrorMetrics;

fn index(name: &str) -> usize {
    CONTROLLERS.iter().position(|c| c.name == name).unwrap()
}

fn mean(runs: &[ErrorMetrics], f: fn(&ErrorMetrics) -> f64) -> f64 {
    runs.iter().map(f).sum::<f64>() / runs.len() as f64
}

fn largest(runs: &[ErrorMetrics], f: fn(&ErrorMetrics) -> f64) -> f64 {
    runs.iter().map(f).fold(f64::NEG_INFINITY, f64::max)
}

fn smallest(runs: &[ErrorMetrics], f: fn(&ErrorMetrics) -> f64) -> f64 {
    runs.iter().map(f).fold(f64::INFINITY, f64::min)
}

#[test]
fn offset_free_and_perl_meet_their_floors_and_the_oracle_is_blind_to_the_error_model() {
    let Some((tests, results)) = common::paper_table() else { return };
    let (physics, perl, offset_free, oracle) = (index("physics"), index("perl"), index("offset_free"), index("oracle"));
    for (t, test) in tests.iter().enumerate() {
        let r = &results[t];
        // OpenACC_trajectory_1's reference gap falls below d_min: the gap constraint itself
        // forces position error there.
        let (cae_p, cae_v) = if test.name.starts_with("Scenario 1") { (30.0, 75.0) } else { (90.0, 80.0) };
        let (p, v) = (mean(&r[offset_free], |e| e.cae_p), mean(&r[offset_free], |e| e.cae_v));
        assert!(p <= cae_p && v <= cae_v, "{}: offset_free CAE_p {p:.1} (floor {cae_p}), CAE_v {v:.1} (floor {cae_v})", test.name);
        for (what, f) in [("max|e_p|", (|e: &ErrorMetrics| e.max_e_p) as fn(&ErrorMetrics) -> f64), ("max|e_v|", |e: &ErrorMetrics| e.max_e_v)] {
            let (ours, theirs) = (largest(&r[offset_free], f), smallest(&r[physics], f));
            assert!(ours < theirs, "{}: offset_free's largest {what} {ours:.3} is not below physics's smallest {theirs:.3}", test.name);
        }
        let (ours, theirs) = (mean(&r[perl], |e| e.max_e_v), mean(&r[physics], |e| e.max_e_v));
        assert!(ours <= theirs, "{}: PERL's mean max|e_v| {ours:.3} is above physics's {theirs:.3}", test.name);
        // PERL within 1.5x of the oracle's CAE_p and 1.2x its CAE_v, its seed-to-seed
        // standard deviation at most 30% of its mean.
        let ratio = |f: fn(&ErrorMetrics) -> f64| mean(&r[perl], f) / mean(&r[oracle], f);
        let (p, v) = (ratio(|e| e.cae_p), ratio(|e| e.cae_v));
        assert!(p <= 1.5 && v <= 1.2, "{}: PERL / oracle CAE_p {p:.2}, CAE_v {v:.2}", test.name);
        let m = mean(&r[perl], |e| e.cae_p);
        let std = (r[perl].iter().map(|e| (e.cae_p - m).powi(2)).sum::<f64>() / (r[perl].len() - 1) as f64).sqrt();
        assert!(std <= 0.3 * m, "{}: PERL's CAE_p {m:.1} ± {std:.1}", test.name);
    }
    // Same noise, an exact map: the affine and the quadratic test of a scenario give the
    // oracle the same run.
    for pair in [[0, 1], [2, 3]] {
        let [a, b] = pair.map(|t| &results[t][oracle]);
        for (x, y) in a.iter().zip(b) {
            assert!((x.cae_p - y.cae_p).abs() < 1e-6 * x.cae_p && (x.cae_v - y.cae_v).abs() < 1e-6 * x.cae_v, "{x:?} vs {y:?}");
        }
    }
}
