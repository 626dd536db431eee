//! Evaluating recorded runs: a bag back into the run's record and reference, the paper's
//! metrics with solver and learner statistics, and the open-loop replay of the residual
//! learner on recorded states and commands.

use std::collections::BTreeMap;

use anyhow::{bail, Context as _};
use platoon_bag::Bag;
use platoon_control::learner::ResidualLearner;
use platoon_control::mpc::SolveStatus;
use platoon_msgs::{LearnerStatus, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection, RosMessage};
use platoon_plant::scenario::{Road, Scenario, Track};
use serde::Serialize;

use crate::pipeline::RunRecord;
use platoon_plant::metrics::{self, percentile, MetricWindow, RunMetrics};

/// A run as its bag holds it.
#[derive(Debug, Clone)]
pub struct RecordedRun {
    pub record: RunRecord,
    /// The reference, rebuilt from the first entry of each step's reference message.
    pub scenario: Scenario,
    /// The residual applied at each step, by step.
    pub residual_by_step: BTreeMap<u64, Vec<f64>>,
    /// Physics commands by step.
    pub command_by_step: BTreeMap<u64, Vec<f64>>,
    /// States left out of the record because their step's reference is not in the bag (a
    /// recording stopped between the two, or a reference lost).
    pub unreferenced_states: usize,
    /// What was run, as the bag says (`platoon run` writes its controller and scenario).
    pub title: Option<String>,
}

/// The one topic of type `M` in `bag` (a bag of several platoons must be split first).
fn decode_only<M: RosMessage + serde::de::DeserializeOwned>(bag: &Bag) -> anyhow::Result<Vec<M>> {
    let topics: Vec<&str> = bag.channels.iter().filter(|c| c.type_name == M::TYPE_NAME).map(|c| c.topic.as_str()).collect();
    match topics.as_slice() {
        [] => Ok(Vec::new()),
        [t] => Ok(bag.decode::<M>(t)?),
        many => bail!("{}: several topics of type {} ({}); give a bag of one platoon", bag.path.display(), M::TYPE_NAME, many.join(", ")),
    }
}

impl RecordedRun {
    pub fn from_bag(bag: &Bag) -> anyhow::Result<Self> {
        let states: Vec<PlatoonState> = decode_only(bag)?;
        if states.is_empty() {
            bail!("{}: no {} messages: not a recording of a platoon run", bag.path.display(), PlatoonState::TYPE_NAME);
        }
        let commands: Vec<PlatoonCommand> = decode_only(bag)?;
        let residuals: Vec<ResidualCorrection> = decode_only(bag)?;
        let statuses: Vec<LearnerStatus> = decode_only(bag)?;
        let references: Vec<PlatoonReference> = decode_only(bag)?;
        let scenario = scenario_of(bag, &references)?;
        let residual_by_step = residuals.iter().map(|r| (r.step, r.residual_mps.clone())).collect();
        let command_by_step = commands.iter().map(|c| (c.step, c.speed_command_mps.clone())).collect();
        let referenced = |s: &PlatoonState| (s.step as usize) < scenario.len() && scenario.followers.iter().all(|f| f.position_m[s.step as usize].is_finite());
        let (states, unreferenced): (Vec<PlatoonState>, Vec<PlatoonState>) = states.into_iter().partition(referenced);
        if states.is_empty() {
            bail!("{}: no state has its step's reference in the bag (step {} the first)", bag.path.display(), unreferenced[0].step);
        }
        let record = RunRecord::from_messages(states, commands, residuals, statuses);
        Ok(Self { record, scenario, residual_by_step, command_by_step, unreferenced_states: unreferenced.len(), title: bag.run_title().map(str::to_owned) })
    }
}

/// Warns that `states` states of the bag `file` were left out for want of their step's
/// reference.
pub fn warn_unreferenced(file: &str, states: usize) {
    if states > 0 {
        let text =
            format!("{file}: {states} states have no reference of their step in the bag (a recording stopped between the two, or a reference lost): left out");
        node_runtime::log::console(node_runtime::log::LogLevel::Warn, "bag", &text);
    }
}

/// The reference of each recorded step (entry 0 of its preview); steps without one are NaN.
fn scenario_of(bag: &Bag, references: &[PlatoonReference]) -> anyhow::Result<Scenario> {
    let Some(first) = references.first() else {
        bail!("{}: no {} messages, so no reference to measure errors against", bag.path.display(), PlatoonReference::TYPE_NAME);
    };
    let len = references.iter().map(|r| r.step as usize + 1).max().unwrap_or(0);
    let empty = || Track { position_m: vec![f64::NAN; len], speed_mps: vec![f64::NAN; len], acceleration_mps2: vec![f64::NAN; len] };
    let mut leader = empty();
    let mut followers = vec![empty(); first.followers.len()];
    let road_of = |r: &PlatoonReference| {
        Road::of_reference(r).with_context(|| {
            format!(
                "{}: reference of step {}: ring_length_m {} and vehicle_length_m {} must be lengths (at least 0)",
                bag.path.display(),
                r.step,
                r.ring_length_m,
                r.vehicle_length_m
            )
        })
    };
    let road = road_of(first)?;
    for r in references {
        if r.followers.len() != followers.len() {
            bail!("{}: reference of step {} has {} followers, the first has {}", bag.path.display(), r.step, r.followers.len(), followers.len());
        }
        let this_road = road_of(r)?;
        if this_road != road {
            bail!("{}: reference of step {} is of another road than the first ({this_road:?} against {road:?})", bag.path.display(), r.step);
        }
        let k = r.step as usize;
        for (track, v) in std::iter::once((&mut leader, &r.leader)).chain(followers.iter_mut().zip(&r.followers)) {
            let entry = |x: &[f64]| x.first().copied().unwrap_or(f64::NAN);
            track.position_m[k] = entry(&v.position_m);
            track.speed_mps[k] = entry(&v.speed_mps);
            track.acceleration_mps2[k] = entry(&v.acceleration_mps2);
        }
    }
    Ok(Scenario { source: bag.path.display().to_string(), dt_s: first.dt_s, leader, followers, road })
}

/// What the MPC reported over a run.
#[derive(Debug, Clone, Serialize)]
pub struct SolverStats {
    pub commands: usize,
    /// Solve wall time, median and 99th percentile [s].
    pub solve_time_median_s: f64,
    pub solve_time_p99_s: f64,
    pub mean_iterations: f64,
    pub fallbacks: usize,
    /// Commands of the relaxed problem (the hard one was infeasible).
    pub relaxed: usize,
    /// Follower-steps commanded to brake at a_min, where the plant applies only a residual
    /// that lowers the command (`PlatoonCommand.full_braking`).
    pub full_braking: usize,
    /// Follower-steps commanded to brake harder than a_min, where a_min could not keep the
    /// gap (`PlatoonCommand.emergency_braking`).
    pub emergency_braking: usize,
    /// Follower-steps whose applied command (in the state after) is below the command sent
    /// plus the residual applied: the plant's braking rule lowered it ([`platoon_plant::safety`]),
    /// or, in real time without commands, the hold's ramp.
    pub safety_braking: usize,
    /// Commands per solver status (`STATUS_*` of PlatoonCommand).
    pub statuses: BTreeMap<String, usize>,
}

/// What the residual learner reported over a run.
#[derive(Debug, Clone, Serialize)]
pub struct LearnerStats {
    pub retrains: usize,
    pub accepted: usize,
    pub rejected: usize,
    /// Losses of the last accepted model [(m/s)^2].
    pub last_train_loss: f64,
    pub last_validation_loss: f64,
    pub mean_train_time_s: f64,
    /// Root mean square and largest magnitude of the applied residuals [m/s].
    pub residual_rms_mps: f64,
    pub residual_max_abs_mps: f64,
}

/// `platoon bag eval` of one bag.
#[derive(Debug, Clone, Serialize)]
pub struct BagEvaluation {
    pub file: String,
    pub steps: usize,
    #[serde(flatten)]
    pub metrics: RunMetrics,
    pub solver: SolverStats,
    pub learner: Option<LearnerStats>,
    /// Why the bag does not read to its end (unfinished or truncated: the metrics are those
    /// of what it holds).
    pub finding: Option<platoon_bag::Finding>,
    /// Steps from 0 to the last recorded one without a state in the bag: a recording that
    /// began late or lost messages (the metrics are those of the steps it holds).
    pub missing_steps: u64,
    /// States without their step's reference in the bag, left out of the metrics.
    pub unreferenced_states: usize,
}

/// Follower-steps whose command the plant's braking rule lowered, as the next state says
/// (`VehicleState.safety_braked`; over delaying command links the applied command is not
/// the step's, so it cannot be compared with it).
fn lowered_commands(record: &RunRecord) -> usize {
    record.states.iter().map(|s| s.vehicles.iter().filter(|v| v.safety_braked).count()).sum()
}

pub fn solver_stats(record: &RunRecord) -> SolverStats {
    let mut solve: Vec<f64> = record.solutions.iter().map(|s| s.solve_time_s).collect();
    solve.sort_by(f64::total_cmp);
    let n = record.solutions.len();
    let mut statuses = BTreeMap::new();
    for s in &record.solutions {
        *statuses.entry(s.status.name()).or_default() += 1;
    }
    SolverStats {
        commands: n,
        solve_time_median_s: percentile(&solve, 0.5),
        solve_time_p99_s: percentile(&solve, 0.99),
        mean_iterations: record.solutions.iter().map(|s| f64::from(s.iterations)).sum::<f64>() / n.max(1) as f64,
        fallbacks: record.solutions.iter().filter(|s| s.fallback).count(),
        relaxed: record.solutions.iter().filter(|s| s.status == SolveStatus::Relaxed).count(),
        full_braking: record.solutions.iter().map(|s| s.full_braking.iter().filter(|&&b| b).count()).sum(),
        emergency_braking: record.solutions.iter().map(|s| s.emergency_braking.iter().filter(|&&b| b).count()).sum(),
        safety_braking: lowered_commands(record),
        statuses,
    }
}

fn learner_stats(record: &RunRecord) -> Option<LearnerStats> {
    if record.residuals.is_empty() && record.retrains.is_empty() {
        return None;
    }
    let accepted: Vec<&LearnerStatus> = record.retrains.iter().filter(|r| r.accepted).collect();
    let all: Vec<f64> = record.residuals.iter().flatten().copied().collect();
    let trained: Vec<&LearnerStatus> = record.retrains.iter().filter(|r| r.epochs > 0).collect();
    Some(LearnerStats {
        retrains: trained.len(),
        accepted: accepted.len(),
        rejected: trained.len() - accepted.len(),
        last_train_loss: accepted.last().map_or(f64::NAN, |r| r.train_loss),
        last_validation_loss: accepted.last().map_or(f64::NAN, |r| r.validation_loss),
        mean_train_time_s: trained.iter().map(|r| r.train_time_s).sum::<f64>() / trained.len().max(1) as f64,
        residual_rms_mps: (all.iter().map(|x| x * x).sum::<f64>() / all.len().max(1) as f64).sqrt(),
        residual_max_abs_mps: all.iter().fold(0.0, |m, x| m.max(x.abs())),
    })
}

/// The metrics a run printed, from its bag.
pub fn evaluate(bag: &Bag, window: MetricWindow) -> anyhow::Result<BagEvaluation> {
    let run = RecordedRun::from_bag(bag)?;
    let steps: std::collections::BTreeSet<u64> = run.record.states.iter().map(|s| s.step).collect();
    let missing_steps = steps.last().map_or(0, |last| last + 1 - steps.len() as u64);
    Ok(BagEvaluation {
        missing_steps,
        unreferenced_states: run.unreferenced_states,
        file: bag.path.display().to_string(),
        steps: run.record.states.len(),
        metrics: metrics::evaluate(&run.record.states, &run.scenario, window),
        solver: solver_stats(&run.record),
        learner: learner_stats(&run.record),
        finding: bag.finding.clone(),
    })
}

/// How the learner, replayed open-loop on a bag, predicts the residual the actuator needed.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub file: String,
    /// Vehicle-steps compared (a step counts when the next step's state is recorded).
    pub samples: usize,
    /// The realized residual of a vehicle at step k is `q - s`: the applied command minus
    /// the speed the actuator then achieved (reported in the state of step k+1), the
    /// correction that would have cancelled that step's actuator error.
    /// Mean squared error of the replayed learner's residual against it [(m/s)^2].
    pub mse_replayed_vs_realized: f64,
    /// The same for the residual applied in the recording [(m/s)^2]; `None` for a bag
    /// without residuals (a physics-only run).
    pub mse_recorded_vs_realized: Option<f64>,
    /// The same for no correction at all (the physics model alone) [(m/s)^2].
    pub mse_zero_vs_realized: f64,
    /// Mean squared and largest difference between replayed and recorded residuals:
    /// zero when replaying with the recording's own learner parameters; `None` without
    /// recorded residuals.
    pub mse_replayed_vs_recorded: Option<f64>,
    pub max_abs_replayed_vs_recorded: Option<f64>,
    /// Retrains of the replay, as the node would have reported them.
    pub retrains: Vec<LearnerStatus>,
}

/// Feeds the recorded states and physics commands, in step order, to `learner` and compares
/// its residuals with the realized and the recorded ones.
pub fn replay_learner(bag: &Bag, mut learner: ResidualLearner) -> anyhow::Result<ReplayReport> {
    let run = RecordedRun::from_bag(bag)?;
    if run.command_by_step.is_empty() {
        bail!("{}: no {} messages to replay", bag.path.display(), PlatoonCommand::TYPE_NAME);
    }
    let states = &run.record.states;
    let mut replayed: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    let mut retrains = Vec::new();
    for state in states {
        let Some(command) = run.command_by_step.get(&state.step) else { continue };
        if let Some(job) = learner.observe(state) {
            learner.install(job.run());
        }
        let (residual, report) = learner.residual(state, command);
        retrains.extend(report);
        replayed.insert(state.step, residual);
    }
    let (mut n, mut replay_sq, mut recorded_sq, mut zero_sq) = (0usize, 0.0, 0.0, 0.0);
    let (mut diff_n, mut diff_sq, mut diff_max) = (0usize, 0.0, 0.0f64);
    for pair in states.windows(2) {
        let (now, next) = (&pair[0], &pair[1]);
        let Some(r_hat) = replayed.get(&now.step) else { continue };
        let recorded = run.residual_by_step.get(&now.step);
        if let Some(rec) = recorded {
            for (a, b) in r_hat.iter().zip(rec) {
                diff_n += 1;
                diff_sq += (a - b).powi(2);
                diff_max = diff_max.max((a - b).abs());
            }
        }
        if next.step != now.step + 1 {
            continue;
        }
        for (i, v) in next.vehicles.iter().enumerate() {
            let realized = v.applied_command_mps - v.actuator_speed_mps;
            if v.stale || !realized.is_finite() {
                continue;
            }
            n += 1;
            replay_sq += (r_hat.get(i).copied().unwrap_or(0.0) - realized).powi(2);
            recorded_sq += (recorded.and_then(|r| r.get(i)).copied().unwrap_or(0.0) - realized).powi(2);
            zero_sq += realized * realized;
        }
    }
    if n == 0 {
        bail!("{}: no consecutive recorded steps to compare", bag.path.display());
    }
    let recorded = !run.residual_by_step.is_empty();
    Ok(ReplayReport {
        file: bag.path.display().to_string(),
        samples: n,
        mse_replayed_vs_realized: replay_sq / n as f64,
        mse_recorded_vs_realized: recorded.then(|| recorded_sq / n as f64),
        mse_zero_vs_realized: zero_sq / n as f64,
        mse_replayed_vs_recorded: (diff_n > 0).then(|| diff_sq / diff_n as f64),
        max_abs_replayed_vs_recorded: (diff_n > 0).then_some(diff_max),
        retrains,
    })
}

/// A bag the tools refuse: its contents cannot be trusted.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {finding}")]
pub struct CorruptBag {
    pub path: String,
    pub finding: platoon_bag::Finding,
}

/// Loads a bag for the tools, naming the file in errors: a corrupt one is refused
/// ([`CorruptBag`]), an unfinished or truncated one is read as far as it goes, with a warning.
pub fn open(path: &std::path::Path) -> anyhow::Result<Bag> {
    let bag = Bag::open(path).with_context(|| format!("cannot read the bag {}", path.display()))?;
    match &bag.finding {
        Some(f @ platoon_bag::Finding::Corrupt(_)) => return Err(CorruptBag { path: path.display().to_string(), finding: f.clone() }.into()),
        Some(f) => eprintln!("warning: {}: {f}", path.display()),
        None => {}
    }
    Ok(bag)
}

/// The exit code for what the tools found in `findings`: the gravest one's, 0 for none.
pub fn exit_code<'a>(findings: impl IntoIterator<Item = Option<&'a platoon_bag::Finding>>) -> i32 {
    findings.into_iter().flatten().map(platoon_bag::Finding::exit_code).max().unwrap_or(0)
}

/// `x` in fixed point with `SIGNIFICANT` significant digits (0.0305, 0.0000612).
fn significant(x: f64) -> String {
    const SIGNIFICANT: i32 = 3;
    if x == 0.0 || !x.is_finite() {
        return format!("{x:.1}");
    }
    let decimals = (SIGNIFICANT - 1 - x.abs().log10().floor() as i32).clamp(0, 12) as usize;
    format!("{x:.decimals$}")
}

/// The evaluations side by side, one column per bag; with several bags, Gap rows give how
/// far each is above the best of them (the paper's Gap, 0.0 for the best).
pub fn render(evals: &[BagEvaluation]) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let name = |e: &BagEvaluation| std::path::Path::new(&e.file).file_stem().map_or_else(|| e.file.clone(), |s| s.to_string_lossy().into_owned());
    let mut row = |label: &str, cells: Vec<String>| {
        write!(out, "{label:<24}").unwrap();
        for c in cells {
            write!(out, " {c:>22}").unwrap();
        }
        out.push('\n');
    };
    row("", evals.iter().map(name).collect());
    row("steps", evals.iter().map(|e| e.steps.to_string()).collect());
    type Format = fn(f64) -> String;
    type Metric = fn(&metrics::ErrorMetrics) -> f64;
    let (one, two): (Format, Format) = (|x| format!("{x:.1}"), |x| format!("{x:.2}"));
    let totals: [(&str, Metric, Format); 6] = [
        ("CAE_p [m]", |m| m.cae_p, one),
        ("CAE_v [m/s]", |m| m.cae_v, one),
        ("MAE_p (max|e_p|) [m]", |m| m.max_e_p, two),
        ("MAE_v (max|e_v|) [m/s]", |m| m.max_e_v, two),
        // Robot runs have MSEs of 1e-5 m^2/s^2: three significant digits, whatever the scale.
        ("MSE_p [m^2]", |m| m.mse_p, significant),
        ("MSE_v [m^2/s^2]", |m| m.mse_v, significant),
    ];
    for (label, pick, format) in totals {
        row(label, evals.iter().map(|e| format(pick(&e.metrics.total))).collect());
    }
    if evals.len() > 1 {
        for (label, pick, _) in &totals[..4] {
            let best = evals.iter().map(|e| pick(&e.metrics.total)).fold(f64::INFINITY, f64::min);
            let label = format!("Gap {} [%]", label.split(' ').next().unwrap_or_default());
            row(&label, evals.iter().map(|e| format!("{:.1}", metrics::gap_percent(pick(&e.metrics.total), best))).collect());
        }
    }
    row("min gap [m]", evals.iter().map(|e| format!("{:.2}", e.metrics.min_gap_m)).collect());
    row("below d_min", evals.iter().map(|e| format!("{} (d_min {} m)", e.metrics.below_gap_min, e.metrics.gap_min_m)).collect());
    row("collisions", evals.iter().map(|e| format!("{} (gap <= {} m)", e.metrics.collisions, e.metrics.vehicle_length_m)).collect());
    row("min time to collision [s]", evals.iter().map(|e| e.metrics.min_time_to_collision_s.map_or_else(|| "-".into(), |t| format!("{t:.2}"))).collect());
    row("spacing L2 gains", evals.iter().map(|e| e.metrics.string_stability.gains_text()).collect());
    row("spacing L2 head to tail", evals.iter().map(|e| e.metrics.string_stability.head_to_tail_text()).collect());
    row("RMS acceleration [m/s^2]", evals.iter().map(|e| format!("{:.3}", e.metrics.rms_acceleration_mps2)).collect());
    row("RMS jerk [m/s^3]", evals.iter().map(|e| format!("{:.3}", e.metrics.rms_jerk_mps3)).collect());
    let vehicles = evals.iter().map(|e| e.metrics.per_vehicle.len()).max().unwrap_or(0);
    // Per vehicle: CAE as Table 2 reports it, MSE as Table 4 does.
    for i in 0..vehicles {
        for (label, pick, format) in [&totals[0], &totals[1], &totals[4], &totals[5]] {
            let cell = |e: &BagEvaluation| e.metrics.per_vehicle.get(i).map_or_else(|| "-".into(), |m| format(pick(m)));
            row(&format!("vehicle {} {label}", i + 1), evals.iter().map(cell).collect());
        }
    }
    row("solve median [us]", evals.iter().map(|e| format!("{:.0}", e.solver.solve_time_median_s * 1e6)).collect());
    row("solve p99 [us]", evals.iter().map(|e| format!("{:.0}", e.solver.solve_time_p99_s * 1e6)).collect());
    row("solver iterations", evals.iter().map(|e| format!("{:.1}", e.solver.mean_iterations)).collect());
    row("relaxed solves", evals.iter().map(|e| e.solver.relaxed.to_string()).collect());
    row("full braking", evals.iter().map(|e| e.solver.full_braking.to_string()).collect());
    row("emergency braking", evals.iter().map(|e| e.solver.emergency_braking.to_string()).collect());
    row("braked by the plant", evals.iter().map(|e| e.solver.safety_braking.to_string()).collect());
    row("fallback commands", evals.iter().map(|e| e.solver.fallbacks.to_string()).collect());
    let learner = |f: fn(&LearnerStats) -> String| evals.iter().map(|e| e.learner.as_ref().map_or_else(|| "-".into(), f)).collect::<Vec<_>>();
    row("retrains (accepted)", learner(|l| format!("{} ({})", l.retrains, l.accepted)));
    row("last val. loss", learner(|l| format!("{:.3e}", l.last_validation_loss)));
    row("mean train time [ms]", learner(|l| format!("{:.2}", l.mean_train_time_s * 1e3)));
    row("residual RMS [m/s]", learner(|l| format!("{:.4}", l.residual_rms_mps)));
    for e in evals.iter().filter(|e| e.finding.is_some()) {
        writeln!(out, "note: {}: {}", e.file, e.finding.as_ref().map(ToString::to_string).unwrap_or_default()).unwrap();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use platoon_plant::metrics::ErrorMetrics;

    #[test]
    fn mses_keep_three_significant_digits_at_any_scale() {
        assert_eq!(significant(0.030549), "0.0305");
        assert_eq!(significant(6.123e-5), "0.0000612");
        assert_eq!(significant(1.2345), "1.23");
        assert_eq!(significant(1234.5), "1234");
        assert_eq!(significant(0.0), "0.0");
    }

    fn evaluation(file: &str, cae_p: f64) -> BagEvaluation {
        let total = ErrorMetrics { cae_p, cae_v: 10.0, max_e_p: 1.0, max_e_v: 1.0, mse_p: 0.1, mse_v: 0.1 };
        BagEvaluation {
            missing_steps: 0,
            unreferenced_states: 0,
            file: file.into(),
            steps: 100,
            metrics: RunMetrics {
                total,
                per_vehicle: vec![total],
                first_step: 2,
                last_step: 99,
                min_gap_m: 4.0,
                collisions: 0,
                below_gap_min: 1,
                gap_min_m: 5.0,
                vehicle_length_m: 0.0,
                ..Default::default()
            },
            solver: solver_stats(&RunRecord::default()),
            learner: None,
            finding: None,
        }
    }

    #[test]
    fn gap_rows_measure_each_bag_against_the_best() {
        let table = render(&[evaluation("bags/physics.mcap", 400.0), evaluation("bags/perl.mcap", 100.0)]);
        let gap = table.lines().find(|l| l.starts_with("Gap CAE_p")).unwrap();
        let cells: Vec<&str> = gap.split_whitespace().skip(3).collect();
        // (400 - 100) / 400 = 75 %; the best bag has 0.
        assert_eq!(cells, ["75.0", "0.0"], "{table}");
        assert!(table.lines().next().unwrap().contains("physics") && table.contains("vehicle 1 CAE_p [m]") && table.contains("vehicle 1 MSE_v [m^2/s^2]"));
        assert!(!render(&[evaluation("one.mcap", 1.0)]).contains("Gap"));
    }
}
