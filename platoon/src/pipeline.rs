//! The in-process pipeline: the same cores the nodes run, called directly in lockstep.

use platoon_mpc_node::{MpcCore, MpcInput, MpcSolution};
use platoon_msgs::{LearnerStatus, PlatoonCommand, PlatoonState, ResidualCorrection};
use residual_learner_node::ResidualLearner;
use sim_node::SimCore;

/// Everything a run produced, in step order.
#[derive(Debug, Clone, Default)]
pub struct RunRecord {
    /// States of steps 0..steps, each the one the controller acted on.
    pub states: Vec<PlatoonState>,
    /// MPC results of steps 0..steps.
    pub solutions: Vec<MpcSolution>,
    /// Residuals applied at steps 0..steps (empty without a learner).
    pub residuals: Vec<Vec<f64>>,
    /// Retrains, at the step their outcome took effect.
    pub retrains: Vec<LearnerStatus>,
}

impl RunRecord {
    /// The record of messages as a subscriber received them: states, commands and
    /// residuals sorted by step, each step once (a resend repeats a step); retrain reports
    /// as they came.
    pub fn from_messages(mut states: Vec<PlatoonState>, mut commands: Vec<PlatoonCommand>, mut residuals: Vec<ResidualCorrection>, retrains: Vec<LearnerStatus>) -> Self {
        states.sort_by_key(|s| s.step);
        states.dedup_by_key(|s| s.step);
        commands.sort_by_key(|c| c.step);
        commands.dedup_by_key(|c| c.step);
        residuals.sort_by_key(|r| r.step);
        residuals.dedup_by_key(|r| r.step);
        Self {
            states,
            solutions: commands.iter().map(MpcSolution::from_msg).collect(),
            residuals: residuals.into_iter().map(|r| r.residual_mps).collect(),
            retrains,
        }
    }
}

/// Runs `sim` to the end with `mpc` as the controller (physics), plus `learner`'s residual
/// when given (PERL).
pub fn run(mut sim: SimCore, mut mpc: MpcCore, mut learner: Option<ResidualLearner>) -> anyhow::Result<RunRecord> {
    let mut record = RunRecord::default();
    while !sim.is_finished() {
        let state = sim.state();
        let input = MpcInput::from_msgs(mpc.params(), &state, &sim.reference())?;
        let solution = mpc.solve(&input)?;
        match learner.as_mut() {
            Some(l) => {
                if let Some(job) = l.observe(&state) {
                    l.install(job.run());
                }
                let (residual, report) = l.residual(&state, &solution.speed_command_mps);
                sim.apply(&solution.speed_command_mps, Some(&residual))?;
                record.residuals.push(residual);
                record.retrains.extend(report);
            }
            None => sim.apply(&solution.speed_command_mps, None)?,
        }
        record.states.push(state);
        record.solutions.push(solution);
    }
    Ok(record)
}
