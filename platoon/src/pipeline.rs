//! The in-process pipeline: the same cores the nodes run, called directly in lockstep.

use anyhow::bail;
use platoon_control::learner::ResidualLearner;
use platoon_control::mpc::{MpcCore, MpcInput, MpcSolution};
use platoon_msgs::{Header, LearnerStatus, PlatoonCommand, PlatoonReference, PlatoonState, ResidualCorrection, Time};
use platoon_plant::arbiter::{Applied, Decision, ResidualParams, StepArbiter, TimingParams};
use platoon_plant::robots::bridge::{duty, BridgeCore, BridgeParams, CommandTiming, Odometry};
use platoon_plant::robots::emulator::{Emulator, EmulatorConfig};
use platoon_plant::robots::protocol::{Command, MotorMode};
use platoon_plant::SimCore;

/// Everything a run produced, in step order.
#[derive(Debug, Clone, Default)]
pub struct RunRecord {
    /// States of steps 0..steps, the ground truth (over delaying state links the
    /// controller acted on older ones).
    pub states: Vec<PlatoonState>,
    /// MPC results of steps 0..steps.
    pub solutions: Vec<MpcSolution>,
    /// Residuals applied at steps 0..steps (empty without a learner).
    pub residuals: Vec<Vec<f64>>,
    /// The model version behind each residual.
    pub model_versions: Vec<u64>,
    /// Retrains, at the step their outcome took effect.
    pub retrains: Vec<LearnerStatus>,
    /// The commands the simulator's links carried and lost, in one process (a DDS run's
    /// simulator reports them on `/diagnostics`).
    pub commands_sent_lost: (u64, u64),
    /// The same of the states.
    pub states_sent_lost: (u64, u64),
}

impl RunRecord {
    /// The record of messages as a subscriber received them: states, commands and
    /// residuals sorted by step, each step once (a resend repeats a step); retrain reports
    /// as they came.
    pub fn from_messages(
        mut states: Vec<PlatoonState>,
        mut commands: Vec<PlatoonCommand>,
        mut residuals: Vec<ResidualCorrection>,
        retrains: Vec<LearnerStatus>,
    ) -> Self {
        states.sort_by_key(|s| s.step);
        states.dedup_by_key(|s| s.step);
        commands.sort_by_key(|c| c.step);
        commands.dedup_by_key(|c| c.step);
        residuals.sort_by_key(|r| r.step);
        residuals.dedup_by_key(|r| r.step);
        Self {
            states,
            solutions: commands.iter().map(MpcSolution::from_msg).collect(),
            model_versions: residuals.iter().map(|r| r.model_version).collect(),
            residuals: residuals.into_iter().map(|r| r.residual_mps).collect(),
            retrains,
            commands_sent_lost: (0, 0),
            states_sent_lost: (0, 0),
        }
    }
}

/// The controller side of a step: the MPC, plus the learner's residual when there is one.
struct Cores {
    mpc: MpcCore,
    learner: Option<ResidualLearner>,
}

impl Cores {
    /// The physics solution and the residual (none without a learner) for `state`.
    fn step(&mut self, state: &PlatoonState, reference: &PlatoonReference, record: &mut RunRecord) -> anyhow::Result<(MpcSolution, Option<Vec<f64>>)> {
        let input = MpcInput::from_msgs(self.mpc.params(), state, reference)?;
        let solution = self.mpc.solve(&input)?;
        let residual = self.learner.as_mut().map(|l| {
            if let Some(job) = l.observe(state) {
                l.install(job.run());
            }
            let (residual, report) = l.residual(state, &solution.speed_command_mps);
            record.residuals.push(residual.clone());
            record.model_versions.push(l.model_version());
            // Stamped with the step it took effect at, as the node stamps it.
            record.retrains.extend(report.map(|r| LearnerStatus { header: Header { stamp: state.header.stamp.clone(), ..r.header }, ..r }));
            residual
        });
        Ok((solution, residual))
    }
}

/// What the plant's step arbiter applies for a step whose command and residual are there at
/// once, as in-process they always are (virtual time: every offer and poll at `now_s`).
fn arbitrate(
    arbiter: &mut StepArbiter,
    step: u64,
    now_s: f64,
    deadline_s: f64,
    solution: &MpcSolution,
    residual: Option<Vec<f64>>,
    speeds_mps: &[f64],
) -> anyhow::Result<Applied> {
    arbiter.begin(step, now_s, deadline_s);
    arbiter.offer_command(solution.to_msg(Header::default()), now_s)?;
    if let Some(r) = residual {
        arbiter.offer_residual(step, r)?;
    }
    match arbiter.poll(now_s, speeds_mps) {
        Decision::Apply(a) => Ok(a),
        other => bail!("step {step}: the arbiter did not apply a complete step ({other:?})"),
    }
}

/// Runs `sim` to the end with `mpc` as the controller (physics), plus `learner`'s residual
/// when given (PERL).
pub fn run(mut sim: SimCore, mpc: MpcCore, learner: Option<ResidualLearner>) -> anyhow::Result<RunRecord> {
    let residual = ResidualParams { enabled: learner.is_some(), ..ResidualParams::default() };
    let mut arbiter = StepArbiter::new(TimingParams::default(), residual, sim.scenario().followers.len(), sim.scenario().dt_s)?;
    let mut record = RunRecord::default();
    let mut controller = Cores { mpc, learner };
    while !sim.is_finished() {
        let state = sim.state();
        let received = sim.received_state();
        let (solution, residual) = controller.step(received.as_ref().unwrap_or(&state), &sim.reference(), &mut record)?;
        let applied = arbitrate(&mut arbiter, state.step, 0.0, f64::INFINITY, &solution, residual, &[])?;
        sim.apply_planned(&applied.physics_mps, applied.residual_mps.as_deref(), applied.plan.as_ref())?;
        record.states.push(state);
        record.solutions.push(solution);
    }
    record.commands_sent_lost = sim.commands_sent_lost();
    record.states_sent_lost = sim.states_sent_lost();
    Ok(record)
}

/// Runs the robots of `emulator` through the bridge's computations in virtual time, with
/// the controller of [`run`]: each control period the state from the latest telemetry, the
/// command sent as duties at once, then the emulator advanced by one period with telemetry
/// at its own period. Deterministic for the emulator's and learner's seeds, and as fast as
/// the cores, so the 10-lap experiments take seconds instead of minutes of real time. The
/// links are ideal: no latency, no loss (the DDS run over TCP has both).
pub fn run_robots(bridge: &BridgeParams, emulator: EmulatorConfig, mpc: MpcCore, learner: Option<ResidualLearner>) -> anyhow::Result<RunRecord> {
    if emulator.robots.len() != bridge.robot_start_m.len() {
        bail!("the emulator serves {} robots, robot_bridge_node drives {}", emulator.robots.len(), bridge.robot_start_m.len());
    }
    let ids: Vec<u8> = emulator.robots.iter().map(|r| r.id).collect();
    let mut robots = Emulator::new(emulator)?;
    let mut odometry: Vec<Odometry> = ids
        .iter()
        .zip(&bridge.robot_start_m)
        .map(|(&id, &start)| {
            robots.set_connected(id, true);
            Odometry::new(&robots.hello(id), start, bridge.speed_window_frames, bridge.settled_speed_frames)
        })
        .collect();
    let telemetry_period_s = robots.config.telemetry_period_s;
    let telemetry = |robots: &mut Emulator, odometry: &mut [Odometry]| {
        for (o, &id) in odometry.iter_mut().zip(&ids) {
            o.update(&robots.telemetry(id).expect("a configured robot"));
        }
    };
    telemetry(&mut robots, &mut odometry);
    let mut next_telemetry_s = telemetry_period_s;
    let scenario = bridge.scenario()?;
    let residual = ResidualParams { enabled: learner.is_some(), ..bridge.residual.clone() };
    let mut arbiter = StepArbiter::new(bridge.timing.clone(), residual, ids.len(), bridge.control_period_s)?;
    let mut core = BridgeCore::new(bridge)?;
    let mut controller = Cores { mpc, learner };
    let mut record = RunRecord::default();
    let dt = bridge.control_period_s;
    for k in 0..bridge.steps() {
        let header = Header { stamp: Time::from_nanos((k as f64 * dt * 1e9).round() as i64), frame_id: "ring".into() };
        let views: Vec<(Option<&Odometry>, bool)> = odometry.iter().map(|o| (Some(o), true)).collect();
        let state = PlatoonState { header: header.clone(), step: k as u64, vehicles: core.vehicles(&views, &header.stamp) };
        let (solution, residual) = controller.step(&state, &scenario.reference(k as u64, bridge.reference.preview_steps, header), &mut record)?;
        let now_s = k as f64 * dt;
        let speeds: Vec<f64> = state.vehicles.iter().map(|v| v.speed_mps).collect();
        let applied = arbitrate(&mut arbiter, k as u64, now_s, now_s + dt, &solution, residual, &speeds)?;
        // The telemetry is of this instant, the links are ideal, and the next commands go
        // out a period on.
        let timing = CommandTiming { telemetry_age_s: &vec![0.0; ids.len()], period_s: dt, link_delay_s: 0.0 };
        let speeds = core.apply(&state.vehicles, &applied.physics_mps, applied.residual_mps.as_deref(), timing);
        for (&id, &speed) in ids.iter().zip(speeds) {
            let d = duty(&bridge.motor, speed);
            robots.command(id, Command { seq: k as u32 + 1, mode: MotorMode::Duty, left: d, right: d, watchdog_ms: bridge.watchdog_ms });
        }
        // Half a physics step of slack against rounding of the period sums.
        let end_s = (k + 1) as f64 * dt;
        let slack_s = robots.config.step_s / 2.0;
        while robots.time_s() < end_s - slack_s {
            robots.advance(next_telemetry_s.min(end_s) - robots.time_s());
            if robots.time_s() >= next_telemetry_s - slack_s {
                telemetry(&mut robots, &mut odometry);
                next_telemetry_s += telemetry_period_s;
            }
        }
        record.states.push(state);
        record.solutions.push(solution);
    }
    Ok(record)
}
