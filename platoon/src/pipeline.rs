//! The in-process pipeline: the same cores the nodes run, called directly in lockstep.

use platoon_mpc_node::{MpcCore, MpcInput, MpcSolution};
use platoon_msgs::PlatoonState;
use sim_node::SimCore;

/// Everything a run produced, in step order.
#[derive(Debug, Clone, Default)]
pub struct RunRecord {
    /// States of steps 0..steps, each the one the controller acted on.
    pub states: Vec<PlatoonState>,
    /// MPC results of steps 0..steps.
    pub solutions: Vec<MpcSolution>,
}

/// Runs `sim` to the end with `mpc` as the controller.
pub fn run_physics(mut sim: SimCore, mut mpc: MpcCore) -> anyhow::Result<RunRecord> {
    let mut record = RunRecord::default();
    while !sim.is_finished() {
        let state = sim.state();
        let input = MpcInput::from_msgs(mpc.params(), &state, &sim.reference())?;
        let solution = mpc.solve(&input)?;
        sim.apply(&solution.speed_command_mps)?;
        record.states.push(state);
        record.solutions.push(solution);
    }
    Ok(record)
}
