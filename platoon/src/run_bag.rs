//! A bag of an in-process run: the messages the nodes would have published, so that `bag
//! eval`, `bag plot` and `bag replay-learner` work on the fast, deterministic runs too.

use std::collections::BTreeMap;

use node_runtime::TopicKind;
use platoon_bag::{BagError, BagWriter, RecordedQos};
use platoon_msgs::{PlatoonReference, ResidualCorrection};
use platoon_plant::scenario::Scenario;

use crate::launch::Recording;
use crate::pipeline::RunRecord;

/// Writes `record` (measured against `scenario`, each reference with `preview_steps` rows)
/// to `to` (an existing file only with its `overwrite`), in step order, logged at the states'
/// stamps, with its title; returns the counts per topic.
pub fn write(to: &Recording, record: &RunRecord, scenario: &Scenario, preview_steps: usize) -> Result<BTreeMap<String, u64>, BagError> {
    let mut bag = BagWriter::create(&to.path, platoon_bag::WriterOptions { overwrite: to.overwrite, ..Default::default() })?;
    if !to.title.is_empty() {
        bag.write_run_title(&to.title)?;
    }
    let data = RecordedQos::of(&TopicKind::Data.qos());
    let latched = RecordedQos::of(&TopicKind::Latched.qos());
    let mut retrains = record.retrains.iter().peekable();
    for (k, state) in record.states.iter().enumerate() {
        let header = state.header.clone();
        let t = header.stamp.to_nanos().max(0) as u64;
        let reference: PlatoonReference = scenario.reference(state.step, preview_steps, header.clone());
        bag.write("/platoon/reference", data, &reference, t)?;
        bag.write("/platoon/state", data, state, t)?;
        if let Some(solution) = record.solutions.get(k) {
            bag.write("/platoon/physics_command", data, &solution.to_msg(header.clone()), t)?;
        }
        if let (Some(residual), Some(&model_version)) = (record.residuals.get(k), record.model_versions.get(k)) {
            bag.write(
                "/platoon/residual",
                data,
                &ResidualCorrection { header: header.clone(), step: state.step, residual_mps: residual.clone(), model_version },
                t,
            )?;
        }
        while let Some(r) = retrains.next_if(|r| r.header.stamp.to_nanos().max(0) as u64 <= t) {
            bag.write("/platoon/learner_status", latched, r, t)?;
        }
    }
    bag.finish()
}
