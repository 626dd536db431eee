//! The NumPy-compatible noise source against values NumPy itself produces
//! (`np.random.seed(s)` then `np.random.normal(0, 1, n)`, the legacy global generator).

mod common;

use std::process::Command;

use platoon_plant::noise::NumpyLegacyNormal;

fn numpy_draws(seed: u32, n: usize, std: f64) -> Vec<f64> {
    let script = format!("import numpy as np\nnp.random.seed({seed})\nfor x in np.random.normal(0, {std}, {n}): print(repr(float(x)))");
    let out = Command::new(common::python())
        .args(["-c", &script])
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e} (scripts/test sets up .venv with NumPy)", common::python()));
    assert!(out.status.success(), "python failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap().lines().map(|l| l.parse().unwrap()).collect()
}

#[test]
fn draws_equal_numpy_legacy_normal_bit_for_bit() {
    for (seed, n, std) in [(1u32, 1200, 1.0), (0, 101, 1.0), (4_294_967_295, 64, 0.3), (12345, 7, 2.5)] {
        let expected = numpy_draws(seed, n, std);
        let mut g = NumpyLegacyNormal::new(seed);
        let got: Vec<f64> = (0..n).map(|_| g.normal(0.0, std)).collect();
        for (i, (a, b)) in got.iter().zip(&expected).enumerate() {
            assert_eq!(a.to_bits(), b.to_bits(), "seed {seed}, draw {i}: {a} vs NumPy {b}");
        }
    }
}
