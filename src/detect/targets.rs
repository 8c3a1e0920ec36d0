//! A prediction as the cognitive tracker reads it: the twin's node and the sensitivity replay
//! of a recording both feed their trackers this way.

use bus::msg::Pred;
use cognitive::tracker::TargetSample;

/// The tracker's view of a prediction: band and measurement of every target that has a
/// measurement.
pub fn target_samples(p: &Pred) -> Vec<TargetSample> {
    p.targets
        .iter()
        .filter_map(|t| {
            Some(TargetSample {
                target: t.name.clone(),
                measured: t.measured?,
                lower: t.lower,
                upper: t.upper,
            })
        })
        .collect()
}
