//! Cognition for the gas-lift twin: notice that the twin no longer describes the plant, find
//! out why, and drive the relearning. Pure and deterministic: plain structs in, events and
//! actions out; no IO, no clock (the caller passes one), no threads.
//!
//! - [`tracker`]: the paper's cognitive tracker. `Z_k` counts the last MH samples whose
//!   measurement left the band; it fires when `Z_k > sensitivity` (MH 100, sensitivity 1).
//!   O(1) per update; windows restart on a gap or a swap.
//! - [`identify`]: drift-source identification, which the paper leaves as future work. An
//!   extended Kalman filter per well on the rig model ([`model`]) with the reservoir valve
//!   opening `v_o` as a random-walk parameter, from the measured Q_l, P_rh, Q_g and P_pump;
//!   names the well whose valve moved, the estimate with its standard deviation, and the
//!   slope of a continuing degradation.
//! - [`node`]: the cognitive node, a state machine (tracking → drift_suspected →
//!   source_identified | source_unidentified → collecting_data → data_ready → training →
//!   swapped → refractory → tracking) whose every transition is a serde [`node::Event`]
//!   with a reason, and whose outputs are [`node::Action`]s for the daemon
//!   (request a retrain with a [`node::RetrainPlan`], cancel one, rebase the estimator).
//!
//! # Wiring, per sample
//!
//! ```
//! use cognitive::identify::{Identifier, IdentifierConfig, RigSample, WellReading};
//! use cognitive::model::PlantParams;
//! use cognitive::node::{Action, CognitiveNode, Input, NodeConfig, Sample};
//! use cognitive::tracker::TargetSample;
//!
//! let mut node = CognitiveNode::new(NodeConfig::default())?.with_posterior_version(1);
//! let mut estimator = Identifier::new(IdentifierConfig::default(), &PlantParams::default())?;
//!
//! // From `plant/meas` (the readings) and `twin/pred` (the bands) of sample 0:
//! let meas = RigSample {
//!     seq: 0,
//!     t_s: 0.0,
//!     p_pump_bar: 1.298,
//!     wells: vec![
//!         WellReading { q_g_slpm: 2.5, q_l_lpm: 7.81, p_rh_bar: 1.0241 },
//!         WellReading { q_g_slpm: 2.5, q_l_lpm: 6.53, p_rh_bar: 1.0210 },
//!         WellReading { q_g_slpm: 2.5, q_l_lpm: 7.39, p_rh_bar: 1.0246 },
//!     ],
//! };
//! let report = estimator.update(&meas)?;
//! let band = TargetSample {
//!     target: "well1.m_l_kg".into(),
//!     measured: 0.9486,
//!     lower: 0.94,
//!     upper: 0.96,
//! };
//! let clock_s = 0.0; // the daemon's monotonic clock
//! let step = node.handle(
//!     clock_s,
//!     &Input::Sample(Sample { seq: 0, t_s: 0.0, targets: vec![band], identification: Some(report), sequential: vec![] }),
//! )?;
//! for event in &step.events {
//!     let _json = serde_json::to_string(event)?; // publish on twin/cognitive
//! }
//! for action in &step.actions {
//!     match action {
//!         Action::RequestRetrain(_plan) => { /* publish on twin/retrain */ }
//!         Action::CancelRetrain { .. } => { /* tell the trainer */ }
//!         Action::SetIdentifierReference { well, v_o } => estimator.set_reference(*well, *v_o)?,
//!     }
//! }
//! assert_eq!(step.trackers[0].z, 0);
//! // Later: Input::RetrainAccepted, RetrainFailed, PosteriorRejected, PosteriorSwapped,
//! // Gap (plant restart: also call estimator.gap()) and Tick (a paused lockstep clock).
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod cusum;
pub mod error;
pub mod identify;
pub mod meter_check;
pub mod model;
pub mod node;
pub mod sensor_check;
pub mod tracker;

pub use error::{ConfigError, IdentifyError, ModelError, NodeError, TrackerError};
