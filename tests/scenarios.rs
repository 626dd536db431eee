//! Reference scenarios: the IDM generator against the paper's sample files, the CSV loader
//! on both header styles and on bad files, and the infeasible-reference check.

mod common;

use std::path::Path;

use platoon_plant::scenario::{evenly_spaced, idm_speeds, parse_speed_csv, read_speed_csv, IdmParams, Scenario, ScenarioError};

fn max_abs_diff(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    a.iter().zip(b).flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs())).fold(0.0, f64::max)
}

#[test]
fn idm_generator_matches_the_sample_files_to_their_precision() {
    let Some(data) = common::reference_data() else { return };
    for (file, headway) in [("IDM_trajectory_1.csv", 1.6), ("IDM_trajectory_2.csv", 2.0)] {
        let (dt, expected) = read_speed_csv(&data.join(file)).unwrap();
        assert_eq!(dt, 0.1);
        let params = IdmParams { time_headway_s: headway, rows: expected[0].len(), ..IdmParams::default() };
        let got = idm_speeds(&params).unwrap();
        assert_eq!(got.len(), expected.len());
        // The files hold two decimals: a correct generator is within half a unit of the last
        // digit (plus float noise at exact halves).
        let d = max_abs_diff(&got, &expected);
        assert!(d <= 0.005 + 1e-6, "{file}: max difference {d}");
    }
}

#[test]
fn idm_generator_with_a_wrong_headway_does_not_match() {
    let Some(data) = common::reference_data() else { return };
    let (_, expected) = read_speed_csv(&data.join("IDM_trajectory_1.csv")).unwrap();
    let params = IdmParams { time_headway_s: 2.0, rows: expected[0].len(), ..IdmParams::default() };
    assert!(max_abs_diff(&idm_speeds(&params).unwrap(), &expected) > 0.1);
}

#[test]
fn both_header_styles_load_and_openacc_2_is_refused_as_overlapping() {
    let Some(data) = common::reference_data() else { return };
    let (dt1, s1) = read_speed_csv(&data.join("OpenACC_trajectory_1.csv")).unwrap();
    let (dt2, s2) = read_speed_csv(&data.join("OpenACC_trajectory_2.csv")).unwrap();
    assert_eq!((dt1, dt2, s1.len(), s2.len()), (0.1, 0.1, 5, 5));
    let sc = Scenario::from_speeds("OpenACC_trajectory_2.csv".into(), dt2, s2, &evenly_spaced(4, 20.0)).unwrap();
    match sc.check_gaps(5.0, 80.0) {
        Err(ScenarioError::Overlap { ahead: 3, behind: 4, .. }) => {}
        other => panic!("expected followers 4 and 5 to overlap, got {other:?}"),
    }
    // OpenACC_trajectory_1 is feasible but its reference gap falls below d_min = 5 m.
    let sc = Scenario::from_speeds("OpenACC_trajectory_1.csv".into(), dt1, s1, &evenly_spaced(4, 20.0)).unwrap();
    let warnings = sc.check_gaps(5.0, 80.0).unwrap();
    assert!(warnings.iter().any(|w| w.gap_m < 5.0 && w.gap_m > 4.0), "{warnings:?}");
}

#[test]
fn reference_positions_are_trapezoid_integrals_from_the_initial_gaps() {
    let sc = Scenario::from_speeds("t".into(), 0.5, vec![vec![10.0, 12.0, 12.0], vec![10.0, 10.0, 14.0]], &evenly_spaced(1, 30.0)).unwrap();
    assert_eq!(sc.leader.position_m, vec![30.0, 35.5, 41.5]);
    assert_eq!(sc.followers[0].position_m, vec![0.0, 5.0, 11.0]);
    assert_eq!(sc.followers[0].acceleration_mps2, vec![0.0, 8.0, 0.0]);
}

#[test]
fn bad_csv_files_are_refused_with_line_column_and_value() {
    let p = Path::new("bad.csv");
    let e = parse_speed_csv(p, "Time,Speed_1,Speed_2\n0,1,2\n0.1,1,abc\n").unwrap_err().to_string();
    assert_eq!(e, "bad.csv: line 3, column `Speed_2`: value `abc` is not a finite number");
    let e = parse_speed_csv(p, "Time,Speed_1,Speed_2\n0,1,2\n0.1,1,NaN\n").unwrap_err().to_string();
    assert!(e.contains("value `NaN` is not a finite number"), "{e}");
    let e = parse_speed_csv(p, "Time,Velocity\n0,1\n").unwrap_err().to_string();
    assert!(e.contains("header must be"), "{e}");
    let e = parse_speed_csv(p, "Time,Speed_1,Speed_2\n0,1,2\n0.1,1,2\n0.3,1,2\n").unwrap_err().to_string();
    assert!(e.contains("line 4: time step"), "{e}");
    let e = parse_speed_csv(p, "Time,Speed_1,Speed_2\n0,1,2\n0.1,1\n").unwrap_err().to_string();
    assert!(e.contains("bad.csv: line"), "{e}");
}
