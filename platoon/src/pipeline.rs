//! The in-process pipeline: the same cores the nodes run, called directly in lockstep.

use platoon_mpc_node::{MpcCore, MpcInput, MpcSolution};
use platoon_msgs::{LearnerStatus, PlatoonState};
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
