//! The controller over links that delay and lose states and commands: the plans the MPC
//! sends, and its compensation of the delays (predicting stale states with its model and the
//! inputs it sent, planning ahead over the command latency), against an exact model and on
//! the paper's Scenario 1.

mod common;

use platoon::config::RunConfig;
use platoon::controllers::Controller;
use platoon::nodes::{MPC_NODE, SIM_NODE};
use platoon::pipeline::{run, RunRecord};
use platoon_plant::metrics::{evaluate, MetricWindow};
use platoon_plant::scenario::Scenario;

/// The in-process run of `config` with `controller` and the settings `sets` (node, key,
/// value).
fn run_with(config: &RunConfig, controller: &str, sets: &[(&str, &str, String)]) -> RunRecord {
    run_on(config, controller, sets).0
}

/// [`run_with`], with the run's scenario.
fn run_on(config: &RunConfig, controller: &str, sets: &[(&str, &str, String)]) -> (RunRecord, Scenario) {
    let mut config = config.clone();
    for (node, key, value) in sets {
        config.set(node, key, value);
    }
    let controller = Controller::by_name(controller).unwrap();
    let params = config.prepare(controller).unwrap();
    let learner = controller.learns().then(|| params.learner().unwrap());
    let sim = params.sim().unwrap();
    let scenario = sim.scenario().clone();
    (run(sim, params.mpc().unwrap(), learner).unwrap(), scenario)
}

/// Latency `latency_s` on the state and command links, compensated or not.
fn links(latency_s: f64, compensate: bool) -> Vec<(&'static str, &'static str, String)> {
    vec![
        (SIM_NODE, "sim.channel.state.latency_s", latency_s.to_string()),
        (SIM_NODE, "sim.channel.command.latency_s", latency_s.to_string()),
        (MPC_NODE, "delay_compensation.enabled", compensate.to_string()),
    ]
}

/// The largest difference of any follower's position between two runs over the steps of
/// both [m] (a plan that starts later needs a longer reference preview, which leaves fewer
/// steps).
fn largest_position_difference(a: &RunRecord, b: &RunRecord) -> f64 {
    assert!(a.states.len().abs_diff(b.states.len()) <= 1);
    let pairs = a.states.iter().zip(&b.states).flat_map(|(x, y)| x.vehicles.iter().zip(&y.vehicles));
    pairs.map(|(x, y)| (x.position_m - y.position_m).abs()).fold(0.0, f64::max)
}

#[test]
fn with_an_exact_model_the_mpc_drives_on_states_of_any_age_as_on_current_ones() {
    // An ideal actuator: the MPC's lag model is the plant, so a state predicted from its
    // measurement with the inputs sent since is the state now, and the run is the ideal one.
    let mut config = RunConfig::default();
    config.set(SIM_NODE, "sim.error_model.kind", "none");
    let ideal = run_with(&config, "physics", &[]);
    for latency_s in [0.1, 0.3, 0.7] {
        let state_only = |compensate: bool| {
            let sets = [(SIM_NODE, "sim.channel.state.latency_s", latency_s.to_string()), (MPC_NODE, "delay_compensation.enabled", compensate.to_string())];
            run_with(&config, "physics", &sets)
        };
        let compensated = largest_position_difference(&state_only(true), &ideal);
        assert!(compensated < 1e-6, "{latency_s} s: {compensated} m from the ideal run");
        // Taken as current, the same states are a step or more behind: a different run.
        let uncompensated = largest_position_difference(&state_only(false), &ideal);
        assert!(uncompensated > 0.1, "{latency_s} s uncompensated: {uncompensated} m");
    }
    // Commands a step late: the plan starts a step on, from the predicted state, and the run
    // stays within a few centimetres of the ideal one, closer than without the compensation.
    let late = |compensate: bool| {
        let sets = [(SIM_NODE, "sim.channel.command.latency_s", "0.1".to_string()), (MPC_NODE, "delay_compensation.enabled", compensate.to_string())];
        largest_position_difference(&run_with(&config, "physics", &sets), &ideal)
    };
    let (on, off) = (late(true), late(false));
    assert!(on < 0.05 && on < off / 2.0, "compensated {on} m, uncompensated {off} m from the ideal run");
}

#[test]
fn a_platoon_whose_commands_are_lost_in_bursts_drives_on_its_plans() {
    // Bursts of lost states and commands (10 %, 0.5 s on average) on the built-in
    // scenario, 0.1 s latency each way: every command carries its plan, a step ahead, and
    // the followers keep their gaps within a metre of those over ideal links.
    let mut sets = links(0.1, true);
    for (key, value) in [("good_to_bad", "0.0222"), ("bad_to_good", "0.2")] {
        sets.push((SIM_NODE, ["sim.channel.state.burst.", key].concat().leak(), value.into()));
        sets.push((SIM_NODE, ["sim.channel.command.burst.", key].concat().leak(), value.into()));
    }
    let config = RunConfig::default();
    let record = run_with(&config, "offset_free", &sets);
    let (sent, lost) = record.commands_sent_lost;
    assert!(lost as f64 > 0.05 * sent as f64, "{lost} of {sent} lost");
    assert!(record.solutions.iter().all(|s| s.fallback || s.plan_mps.len() == s.speed_command_mps.len() * 5), "every solution carries its plan");
    assert!(record.solutions.iter().all(|s| s.plan_step == s.step + 1), "planned a step ahead over 0.1 s");
    let ideal = run_with(&config, "offset_free", &[]);
    let gap = |r: &RunRecord| r.states.iter().flat_map(|s| s.vehicles.windows(2).map(|w| w[0].position_m - w[1].position_m)).fold(f64::INFINITY, f64::min);
    assert!(gap(&record) > gap(&ideal) - 1.0, "smallest gap {} m, ideal links {} m", gap(&record), gap(&ideal));
}

#[test]
fn the_compensation_lowers_offset_free_cae_p_on_scenario_1_at_100_and_200_ms() {
    let Some(data) = common::reference_data() else { return };
    let repo = common::repo();
    for model in ["affine", "quadratic"] {
        let mut config = RunConfig { param_files: vec![repo.join(format!("params/paper/scenario1_{model}.yaml"))], ..Default::default() };
        config.set(SIM_NODE, "scenario.reference_csv", &data.join("IDM_trajectory_1.csv").display().to_string());
        for latency_s in [0.1, 0.2] {
            let cae_p = |compensate: bool| -> f64 {
                (1..=3)
                    .map(|seed| {
                        let mut sets = links(latency_s, compensate);
                        sets.push((SIM_NODE, "sim.seed", seed.to_string()));
                        let (record, scenario) = run_on(&config, "offset_free", &sets);
                        evaluate(&record.states, &scenario, MetricWindow::default()).total.cae_p
                    })
                    .sum::<f64>()
                    / 3.0
            };
            let (on, off) = (cae_p(true), cae_p(false));
            assert!(on < off, "{model}, {latency_s} s: CAE_p {on:.1} compensated, {off:.1} without");
        }
    }
}

#[test]
fn offset_free_stays_string_stable_on_the_sinusoid_with_100_and_200_ms_compensated() {
    let mut config = RunConfig::default();
    config.set(SIM_NODE, "scenario.manoeuvre.profile", "sinusoid");
    for latency_s in [0.1, 0.2] {
        let (record, scenario) = run_on(&config, "offset_free", &links(latency_s, true));
        let metrics = evaluate(&record.states, &scenario, MetricWindow::default());
        let gain = metrics.string_stability.head_to_tail_l2.unwrap();
        assert!(gain <= 1.0, "{latency_s} s: head-to-tail L2 gain {gain}");
        assert_eq!(metrics.collisions, 0);
    }
}

#[test]
fn over_late_links_only_the_commands_the_plants_rule_lowered_count_as_its_braking() {
    // Over a command link that delays and loses, a follower applies an older command or its
    // plan's entry, not the step's: that is no braking by the plant. offset_free on the
    // sinusoid keeps gaps of 17 m or more, far from the rule's 2 m: nothing to lower (an
    // earlier count took every applied command below the step's, 1198 follower-steps).
    // The uncorrected physics MPC closes in to 1.5 m, and there the rule brakes it (134).
    let mut config = RunConfig::default();
    config.set(SIM_NODE, "scenario.manoeuvre.profile", "sinusoid");
    let links = platoon::road_table::late_links();
    let late: Vec<(&str, &str, String)> = links.iter().map(|(n, k, v)| (*n, k.as_str(), v.to_string())).collect();
    for (controller, braked) in [("offset_free", false), ("physics", true)] {
        let (record, scenario) = run_on(&config, controller, &late);
        let metrics = evaluate(&record.states, &scenario, MetricWindow::default());
        let counted = platoon::bag_eval::solver_stats(&record).safety_braking;
        assert_eq!(counted > 0, braked, "{controller}: {counted} follower-steps, smallest gap {} m", metrics.min_gap_m);
        assert_eq!(metrics.min_gap_m < 10.0, braked, "{controller}: smallest gap {} m", metrics.min_gap_m);
        assert_eq!(metrics.collisions, 0);
    }
}

#[test]
fn the_readmes_road_tables_are_a_fresh_runs() {
    let Some(data) = common::reference_data() else { return };
    let out = std::process::Command::new(common::bin("platoon"))
        .args(["--data", data.to_str().unwrap(), "road-table", "--check", "README.md", "--jobs", "2"])
        .current_dir(common::repo())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr).lines().filter(|l| !l.starts_with("warning")).collect::<Vec<_>>().join("\n"));
    // A table changed by hand is found.
    let dir = common::scratch("links_road_table");
    let readme = std::fs::read_to_string(common::repo().join("README.md")).unwrap();
    let edited = readme.replacen("| offset_free | ", "| offset_free | 1 + ", 1);
    assert_ne!(edited, readme);
    std::fs::write(dir.join("README.md"), edited).unwrap();
    let out = std::process::Command::new(common::bin("platoon"))
        .args(["--data", data.to_str().unwrap(), "road-table", "--check", dir.join("README.md").to_str().unwrap()])
        .current_dir(common::repo())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("the road tables differ from a fresh run") && err.contains("| offset_free | 1 + "), "{err}");
    std::fs::remove_dir_all(&dir).ok();
    // What they show, ideal links and 0.1 s with bursty loss alike: no controller comes closer
    // than d_min - 1 m (the laws: their own d0 - 1 m) on any manoeuvre but the uncorrected
    // physics MPC, whose actuator runs 4.8 m/s faster than it is told at 100 km/h.
    let tables = &readme[readme.find(platoon::road_table::BEGIN).unwrap()..readme.find(platoon::road_table::COMPENSATION_TITLE).unwrap()];
    let mut rows = 0;
    for line in tables.lines().filter(|l| l.starts_with("| ") && !l.starts_with("| controller")) {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let (controller, gaps) = (cells[1], cells[4]);
        let floor = if controller == "consensus" { 15.0 - 1.0 } else { 5.0 - 1.0 };
        for gap in gaps.split('/').map(|g| g.trim().parse::<f64>().unwrap()) {
            assert!(controller == "physics" || gap >= floor, "{controller}: smallest gap {gap} m in {line}");
        }
        rows += 1;
    }
    assert_eq!(rows, 4 * platoon::controllers::CONTROLLERS.len());
}
