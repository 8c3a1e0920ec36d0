//! The cognitive node: from "the plant left the band" to "a new posterior is serving".
//!
//! ```text
//!  tracking ──Z>s──► drift_suspected ──► source_identified ─────────────────► data_ready ──► training
//!     ▲                    │                                                   ▲              │  │
//!     │                    └──► source_unidentified ──► collecting_data ──────┘   swap ──────┘  │
//!     │                                                                                          ▼  │ failed,
//!     └──────────── refractory ◄──────────────────────────────────────── swapped                  │ rejected,
//!     └──────────────────────────────────────────────────────────────────────────────────────────┘ given up
//! ```
//!
//! A well named by the estimator while the node collects process data ends the wait: a slow
//! degradation often crosses the estimator's threshold only after the trackers fired.
//!
//! The node is a pure state machine: the daemon feeds it [`Input`]s (every sample's bands and
//! measurements with the estimator's report, and notifications from the trainer and the
//! twin), and gets back a [`Step`]: the transitions as [`Event`]s (publish them on
//! `twin/cognitive`), the [`Action`]s to carry out (publish a retrain request, cancel one,
//! rebase the estimator) and the tracker counts of the sample. The node owns the trackers, so
//! that a swap, a failure or a plant restart restarts their windows in one place.
//!
//! Two clocks: plant time `t_s` comes with the samples and stamps the events; the caller's
//! monotonic `clock_s` (wall seconds in a live run) comes with every input and tells a silent
//! trainer from a slow one: a training is given up on only when the trainer shows no progress
//! for `trainer_silence_s` (its heartbeats' step count stops growing), never for being slow,
//! because a lockstep run pauses plant time while the trainer works and its result must not
//! depend on the host's load. A request given up for silence is sent again at once.

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, NodeError};
use crate::identify::{IdentificationReport, Parameter, WellEstimate};
use crate::tracker::{TargetSample, TargetStatus, TrackerBank, TrackerConfig};

/// Node states. Transient ones (source_*, data_ready, swapped) are entered and left within
/// one input, but each still gets its events so that the trace reads as the design does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NodeState {
    Tracking,
    DriftSuspected,
    SourceIdentified,
    SourceUnidentified,
    CollectingData,
    DataReady,
    Training,
    Swapped,
    Refractory,
}

impl NodeState {
    /// The state's wire name (as serde writes it), e.g. for `twin/cognitive`'s `state`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Tracking => "tracking",
            Self::DriftSuspected => "drift_suspected",
            Self::SourceIdentified => "source_identified",
            Self::SourceUnidentified => "source_unidentified",
            Self::CollectingData => "collecting_data",
            Self::DataReady => "data_ready",
            Self::Training => "training",
            Self::Swapped => "swapped",
            Self::Refractory => "refractory",
        }
    }
}

/// What the reason of an event that gives up on a retraining for silence says, and ...
pub const GAVE_UP_SILENT: &str = "no progress from the trainer";
/// ... for the plant-time limit: a run's summary lists these events (`is_given_up`).
pub const GAVE_UP_PLANT_TIME: &str = "of plant time (training_limit_plant_s";

/// Whether an event's reason gives up on a retraining (a limit reached), not just a failure
/// the trainer or the twin reported.
pub fn is_given_up(reason: &str) -> bool {
    reason.contains(GAVE_UP_SILENT) || reason.contains(GAVE_UP_PLANT_TIME)
}

/// How many times the failure hold-off doubles for failures in a row (at most 16 times the
/// configured hold-off).
pub const MAX_HOLDOFF_DOUBLINGS: u32 = 4;

/// Node settings. Defaults follow the paper (MH 100, sensitivity 1, 5000 s of process data).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeConfig {
    pub tracker: TrackerConfig,
    /// Use the drift-source estimator; off reproduces the paper's unidentified scenario 2.
    pub identification: bool,
    /// Samples to wait in drift_suspected for the estimator to name a well.
    pub identification_wait_samples: usize,
    /// Samples of process data to collect when the source is unidentified (paper: 5000 s).
    pub data_wait_samples: usize,
    /// After the swap of a process-data retraining, the collection goes on from the same
    /// first sample, and the node retrains again, on everything since the drift, once this
    /// many samples have been collected, and then at each next count: a first posterior from
    /// a few hundred samples serves at once, and is refined as the data comes. Strictly
    /// increasing, each above `data_wait_samples`; empty (the paper) retrains once.
    pub refine_data_samples: Vec<usize>,
    /// Samples after a swap during which the trackers do not trigger.
    pub refractory_samples: usize,
    /// When the estimator names this many wells or more for one drift, the answer is
    /// "unknown", not that many valves: the estimator knows only valves, and a change common
    /// to several wells (the liquid's density, friction, a shared line) reads as each of them
    /// closing at once, which independent valves almost never do. The node then retrains
    /// every well on process data instead of a DoE at valves that did not move. 0 takes the estimator's
    /// answer whatever it names (the paper).
    pub common_cause_wells: usize,
    /// Longest time the trainer may go without progress on the request in flight, on the
    /// caller's clock [s]: from the request to the trainer's acceptance, and between two of its
    /// progress heartbeats whose step count grew. A slow trainer that keeps working is waited
    /// for however long it takes (in lockstep, plant time waits with it, so the host's load
    /// cannot change the result); a dead, stuck or absent one is given up on after this.
    pub trainer_silence_s: f64,
    /// A request given up for silence is sent again at once, as a new request for the same
    /// plan (to whichever trainer takes it), up to this many times in a row; after that it
    /// fails as any training does (the hold-off and its backoff).
    pub silence_retries: u32,
    /// Longest a retraining may take in plant time [s]. In lockstep plant time stands still
    /// while the trainer works, so this never fires there; in real time it bounds how far the
    /// plant may run on under a posterior that is being replaced.
    pub training_limit_plant_s: f64,
    /// Samples after a failed training during which the trackers do not trigger, so that
    /// the drift that is still there does not re-request at once. It doubles with each failure
    /// in a row (a trainer that is down is asked again less and less often), up to
    /// [`MAX_HOLDOFF_DOUBLINGS`] times, and starts over after a swap.
    pub failure_holdoff_samples: usize,
    /// For a continuing degradation, the DoE spans the opening from now to this far ahead
    /// along the estimated slope [s].
    pub doe_horizon_s: f64,
    /// Samples after the refractory period that follows a swap of a DoE retraining in which
    /// a new drift means the retraining at the named source did not bring the coverage back
    /// (a wrong source, or a model that cannot reproduce the plant): the node then retrains on
    /// process data instead of asking the estimator again.
    pub doe_verify_samples: usize,
    /// ... unless the estimator names each of the retrained wells again with an opening
    /// further than this from the range the DoE spanned: then the plant has moved on since
    /// the estimate (a ramp that went on after the estimator saw it as a step) rather than the
    /// retraining having failed, and the node retrains by DoE at the new estimate, once; a
    /// second such drift in a row falls back to process data [1]. 0 always falls back.
    pub doe_moved_on_v_o: f64,
    /// After a swap of a DoE retraining along a continuing degradation, retrain once more at
    /// the settled state as soon as the estimator names those wells again with no slope left
    /// (the degradation stopped): the posterior trained along the slope is a blend of the
    /// openings it spanned, which follows the plant but says little of its response to the
    /// inputs at the one opening it settled at (what the optimiser needs; docs/OPTIMIZER.md
    /// has the runs).
    pub settled_retrain: bool,
    /// The degradation has stopped when the estimator's slope is within this many of its
    /// standard deviations of zero (stricter than its own test for a continuing degradation,
    /// which a curving tail, an exponential's, can fail while the valve still moves).
    pub settled_slope_z: f64,
    /// ... or when the slope of the estimate's flat tail after the ramp (the estimator's
    /// two-line fit), plus `settled_slope_z` of its standard deviations, is below this
    /// fraction of the rate the serving posterior was retrained for: a ramp that stopped,
    /// told about 120 samples after it did instead of once it has left the 600-sample window.
    /// 0 switches this test off.
    pub settled_rate_fraction: f64,
}

impl Default for NodeConfig {
    fn default() -> Self {
        Self {
            tracker: TrackerConfig::default(),
            identification: true,
            identification_wait_samples: 60,
            data_wait_samples: 5000,
            refine_data_samples: Vec::new(),
            refractory_samples: 300,
            common_cause_wells: 0,
            trainer_silence_s: 60.0,
            silence_retries: 2,
            training_limit_plant_s: 3600.0,
            failure_holdoff_samples: 300,
            doe_horizon_s: 1800.0,
            doe_verify_samples: 900,
            doe_moved_on_v_o: 0.05,
            settled_retrain: true,
            settled_slope_z: 2.0,
            settled_rate_fraction: 0.25,
        }
    }
}

impl NodeConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.tracker.validate().map_err(|e| e.within("tracker"))?;
        if self.data_wait_samples == 0 {
            return Err(ConfigError::new(
                "data_wait_samples",
                "must be at least 1 sample (got 0)",
            ));
        }
        let mut last = self.data_wait_samples;
        for (i, &n) in self.refine_data_samples.iter().enumerate() {
            if n <= last {
                return Err(ConfigError::new(
                    format!("refine_data_samples[{i}]"),
                    format!(
                        "{n} must be above {last} (data_wait_samples and the counts before it, \
                         strictly increasing)"
                    ),
                ));
            }
            last = n;
        }
        crate::identify::positive("trainer_silence_s", self.trainer_silence_s)?;
        crate::identify::positive("training_limit_plant_s", self.training_limit_plant_s)?;
        if !(self.doe_horizon_s.is_finite() && self.doe_horizon_s >= 0.0) {
            return Err(ConfigError::new(
                "doe_horizon_s",
                format!("must be a finite number >= 0 (got {})", self.doe_horizon_s),
            ));
        }
        crate::identify::positive("settled_slope_z", self.settled_slope_z)?;
        if !(self.doe_moved_on_v_o.is_finite() && self.doe_moved_on_v_o >= 0.0) {
            return Err(ConfigError::new(
                "doe_moved_on_v_o",
                format!(
                    "must be a finite number >= 0 (got {})",
                    self.doe_moved_on_v_o
                ),
            ));
        }
        if !(self.settled_rate_fraction >= 0.0 && self.settled_rate_fraction < 1.0) {
            return Err(ConfigError::new(
                "settled_rate_fraction",
                format!(
                    "must be a number in [0, 1) (got {})",
                    self.settled_rate_fraction
                ),
            ));
        }
        Ok(())
    }
}

/// The state at which the offline instance should generate new DoE data for one well.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DoeState {
    /// Well number, 1-based.
    pub well: usize,
    pub parameter: Parameter,
    /// Estimated opening now [1].
    pub v_o: f64,
    /// Its standard deviation [1].
    pub v_o_std: f64,
    /// Estimated rate of a continuing degradation [1/s]; `None` for a step.
    pub slope_per_s: Option<f64>,
    /// The opening `doe_horizon_s` ahead along the slope (= v_o for a step), within [0, 1].
    pub v_o_end: f64,
}

/// What the trainer should learn from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RetrainMode {
    /// Identified source: a new DoE through the plant model at the estimated state.
    OfflineDoe {
        /// The identified wells' estimated states.
        states: Vec<DoeState>,
        /// Openings of every well (1, 2, 3 in order) to hold in the DoE: the estimate for
        /// the identified wells, the reference (what the serving posterior was trained
        /// at) for the others, which the estimator found unchanged. The DoE request
        /// (`v_o`) takes this.
        v_o: Vec<f64>,
    },
    /// Unidentified source: the recorded process data of samples `from_seq..=to_seq`.
    ProcessData { from_seq: u64, to_seq: u64 },
}

/// A request for online learning (`twin/retrain`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetrainPlan {
    /// Request id, increasing from 1; notifications refer to it.
    pub id: u64,
    /// Sample at which the request was made.
    pub seq: u64,
    pub t_s: f64,
    /// Wells to retrain, 1-based.
    pub wells: Vec<usize>,
    /// Targets whose tracker fired.
    pub targets: Vec<String>,
    /// Posterior version in service when the request was made.
    pub parent_version: Option<u64>,
    pub mode: RetrainMode,
    /// Start the retrained wells' networks from this version's, not the serving one's: a
    /// retraining at the settled state starts from the posterior that served before the
    /// retraining along the degradation (whose networks are a blend of the openings it
    /// spanned, a bias a fine-tune from them keeps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_version: Option<u64>,
    /// The request this one sends again after its trainer went silent: the same plan, so the
    /// daemon seeds its data as it did the first time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retry_of: Option<u64>,
}

/// What the daemon should do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum Action {
    /// Publish this request on `twin/retrain`.
    RequestRetrain(RetrainPlan),
    /// Tell the trainer to drop request `id` (given up on, or overtaken).
    CancelRetrain { id: u64, reason: String },
    /// The serving posterior now describes `well` at opening `v_o`: call
    /// `Identifier::set_reference`.
    SetIdentifierReference { well: usize, v_o: f64 },
}

/// Supporting data of an event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EventDetail {
    /// The trackers that fired.
    Drift {
        fired: Vec<TargetStatus>,
    },
    /// The estimator's verdict for the wells it named.
    Identified {
        estimates: Vec<WellEstimate>,
    },
    RetrainRequested {
        plan: RetrainPlan,
    },
    Swapped {
        version: u64,
        id: Option<u64>,
    },
    Failed {
        id: u64,
        reason: String,
    },
}

/// One transition (or, with `from == to`, a notification the node took note of).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// Event number, increasing from 1.
    pub index: u64,
    /// Latest sample seq (0 before the first sample).
    pub seq: u64,
    /// Plant time of the latest sample [s].
    pub t_s: f64,
    /// Caller's clock at the input [s].
    pub clock_s: f64,
    pub from: NodeState,
    pub to: NodeState,
    pub reason: String,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub detail: Option<EventDetail>,
}

/// One sample as the node sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub seq: u64,
    pub t_s: f64,
    /// Band and measurement of every tracked target.
    pub targets: Vec<TargetSample>,
    /// The estimator's report for this sample, if it runs.
    pub identification: Option<IdentificationReport>,
    /// Targets whose sequential test on the anchored residual fired at this sample
    /// (`cusum`; none when it is off).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sequential: Vec<String>,
}

/// Everything the node reacts to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "input", rename_all = "snake_case")]
pub enum Input {
    Sample(Sample),
    /// The plant restarted (or samples were lost): windows restart, seq may start over.
    Gap {
        reason: String,
    },
    /// The trainer took request `id`.
    RetrainAccepted {
        id: u64,
    },
    /// The trainer's heartbeat on request `id`: `steps` counts the work it has done on it
    /// (stages, epochs, sampler iterations), so a count that grows is progress.
    RetrainProgress {
        id: u64,
        steps: u64,
    },
    /// The trainer gave up on request `id`.
    RetrainFailed {
        id: u64,
        reason: String,
    },
    /// The twin rejected the posterior pushed for request `id`.
    PosteriorRejected {
        id: u64,
        reason: String,
    },
    /// The twin swapped in posterior `version`; `id` is the request it answers, `None` for a
    /// push from elsewhere (an operator).
    PosteriorSwapped {
        version: u64,
        id: Option<u64>,
    },
    /// Time passes without a sample (a paused lockstep clock): lets a silent trainer be given
    /// up on.
    Tick,
    /// The twin's sensor check isolated these sensors (target names): a drift on them alone
    /// was the instrument's, not the process's, and asks for no retraining.
    SensorIsolated {
        sensors: Vec<String>,
    },
}

/// The node's answer to one input.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Step {
    pub events: Vec<Event>,
    pub actions: Vec<Action>,
    /// Tracker counts of this sample (empty for other inputs).
    pub trackers: Vec<TargetStatus>,
}

/// A summary for status messages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeStatus {
    pub state: NodeState,
    pub posterior_version: Option<u64>,
    pub in_flight: Option<RetrainPlan>,
    /// Samples of process data collected so far (collecting_data).
    pub collected_samples: u64,
    /// Samples left in the refractory period or the failure hold-off.
    pub quiet_samples_left: usize,
}

/// The least opening a DoE is planned at: a degradation extrapolated over the DoE horizon can
/// run past a closed valve, and a closed well has no steady state to design around.
pub const MIN_DOE_V_O: f64 = 0.05;

/// A swap of a DoE retraining, watched for a drift that would say it did not work.
#[derive(Debug, Clone, Serialize)]
struct DoeSwap {
    /// The sample it came at.
    seq: u64,
    /// Each well it retrained, with the range of openings its DoE spanned there:
    /// (well, lowest, highest).
    spans: Vec<(usize, f64, f64)>,
}

/// The cognitive node.
#[derive(Debug, Clone, Serialize)]
pub struct CognitiveNode {
    config: NodeConfig,
    trackers: TrackerBank,
    state: NodeState,
    events: u64,
    last_seq: Option<u64>,
    /// Latest sample (seq, t_s), for stamping events of other inputs.
    latest: (u64, f64),
    last_clock_s: Option<f64>,
    posterior_version: Option<u64>,
    next_id: u64,
    /// drift_suspected: the sample that fired and the targets that did.
    drift_seq: u64,
    drift: Vec<TargetStatus>,
    /// collecting_data: first sample of the collection (None until the next sample).
    collect_from: Option<u64>,
    in_flight: Option<RetrainPlan>,
    /// The caller's clock at the request in flight, or at the trainer's last progress on it.
    progress_clock_s: f64,
    /// The trainer's step count on the request in flight (its last progress heartbeat).
    progress_steps: Option<u64>,
    /// Requests given up for silence in a row (sent again while below `silence_retries`).
    silent_in_a_row: u32,
    quiet_left: usize,
    /// Failed trainings since the last swap (the hold-off's backoff).
    failures_in_a_row: u32,
    /// The last swap, when it came from a DoE retraining.
    doe_swap: Option<DoeSwap>,
    /// The DoE retraining in force was itself asked because the plant had moved on after
    /// the one before it (`doe_moved_on_v_o`): a drift soon after it falls back.
    moved_on: bool,
    /// Collecting process data because a DoE retraining failed to restore the coverage: the
    /// estimator's answer is not taken again until a swap.
    doe_failed: bool,
    /// Collecting process data because the estimator named several wells at once
    /// (`common_cause_wells`): its answer is not taken again until a swap or a new drift.
    common_cause: bool,
    /// The wells whose openings the posterior serving was trained along a continuing
    /// degradation (its DoE spanned a range), with the rate it was retrained for [1/s]:
    /// watched for the degradation to stop.
    along_slope: Vec<(usize, f64)>,
    /// The posterior version that served before the first retraining along that degradation:
    /// the settled retraining starts from its networks.
    slope_base: Option<u64>,
    /// `init_version` of the next request (set for a settled retraining).
    next_init: Option<u64>,
    /// The process-data collection that goes on after a retraining on its first samples,
    /// for the next refinement (`refine_data_samples`).
    refine: Option<Refinement>,
}

/// A refinement to come: the node retrains again on the process data since `from_seq` once
/// `at_samples` of it have been collected.
#[derive(Debug, Clone, Serialize)]
struct Refinement {
    from_seq: u64,
    at_samples: usize,
    wells: Vec<usize>,
    /// The drift the collection began with (the request's targets).
    drift: Vec<TargetStatus>,
}

/// Parses the well number of a target named `well{i}.<var>`.
fn well_of(target: &str) -> Option<usize> {
    target.strip_prefix("well")?.split('.').next()?.parse().ok()
}

impl CognitiveNode {
    pub fn new(config: NodeConfig) -> Result<Self, NodeError> {
        config.validate()?;
        Ok(Self {
            trackers: TrackerBank::new(config.tracker)?,
            config,
            state: NodeState::Tracking,
            events: 0,
            last_seq: None,
            latest: (0, 0.0),
            last_clock_s: None,
            posterior_version: None,
            next_id: 1,
            drift_seq: 0,
            drift: Vec::new(),
            collect_from: None,
            in_flight: None,
            progress_clock_s: 0.0,
            progress_steps: None,
            silent_in_a_row: 0,
            quiet_left: 0,
            failures_in_a_row: 0,
            doe_swap: None,
            moved_on: false,
            doe_failed: false,
            common_cause: false,
            along_slope: Vec::new(),
            slope_base: None,
            next_init: None,
            refine: None,
        })
    }

    /// The node with the version of the posterior serving at start.
    pub fn with_posterior_version(mut self, version: u64) -> Self {
        self.posterior_version = Some(version);
        self
    }

    pub fn config(&self) -> &NodeConfig {
        &self.config
    }

    pub fn state(&self) -> NodeState {
        self.state
    }

    pub fn trackers(&self) -> &TrackerBank {
        &self.trackers
    }

    pub fn status(&self) -> NodeStatus {
        NodeStatus {
            state: self.state,
            posterior_version: self.posterior_version,
            in_flight: self.in_flight.clone(),
            collected_samples: match (self.state, self.collect_from) {
                (NodeState::CollectingData, Some(from)) => (self.latest.0 + 1).saturating_sub(from),
                _ => 0,
            },
            quiet_samples_left: self.quiet_left,
        }
    }

    /// Handles one input at the caller's monotonic `clock_s` [s].
    pub fn handle(&mut self, clock_s: f64, input: &Input) -> Result<Step, NodeError> {
        if !clock_s.is_finite() {
            return Err(NodeError::NotFinite {
                field: "clock_s",
                value: clock_s,
            });
        }
        if let Some(last_s) = self.last_clock_s
            && clock_s < last_s
        {
            return Err(NodeError::ClockBackwards { last_s, clock_s });
        }
        let mut step = Step::default();
        if let Input::Sample(s) = input {
            // Validate before anything changes, so a bad sample leaves the node as it was.
            if !s.t_s.is_finite() {
                return Err(NodeError::NotFinite {
                    field: "t_s",
                    value: s.t_s,
                });
            }
            if let Some(last) = self.last_seq
                && s.seq <= last
            {
                return Err(NodeError::SeqNotIncreasing { last, seq: s.seq });
            }
            step.trackers = self.trackers.update(&s.targets)?;
            self.last_seq = Some(s.seq);
            self.latest = (s.seq, s.t_s);
        }
        self.last_clock_s = Some(clock_s);
        self.check_in_flight(clock_s, &mut step);
        match input {
            Input::Sample(s) => self.on_sample(clock_s, s, &mut step),
            Input::Gap { reason } => self.on_gap(clock_s, reason, &mut step),
            Input::RetrainAccepted { id } => {
                if self.is_in_flight(*id) {
                    self.progress_clock_s = clock_s;
                    self.note(clock_s, format!("trainer accepted request {id}"), &mut step);
                } else {
                    self.note(
                        clock_s,
                        format!("ignored: acceptance of request {id}, which is not in flight"),
                        &mut step,
                    );
                }
            }
            // Heartbeats are not events: how many a training takes depends on the host's load,
            // and the event trace must not.
            Input::RetrainProgress { id, steps } => {
                if self.is_in_flight(*id) && self.progress_steps.is_none_or(|s| *steps > s) {
                    self.progress_steps = Some(*steps);
                    self.progress_clock_s = clock_s;
                }
            }
            Input::RetrainFailed { id, reason } => self.on_failure(
                clock_s,
                *id,
                format!("training failed: {reason}"),
                &mut step,
            ),
            Input::PosteriorRejected { id, reason } => self.on_failure(
                clock_s,
                *id,
                format!("twin rejected the new posterior: {reason}"),
                &mut step,
            ),
            Input::PosteriorSwapped { version, id } => {
                self.on_swap(clock_s, *version, *id, &mut step)
            }
            Input::Tick => {}
            Input::SensorIsolated { sensors } => {
                self.on_sensor_isolated(clock_s, sensors, &mut step)
            }
        }
        Ok(step)
    }

    /// A drift whose every target is an isolated sensor is dropped, and process data stops
    /// being collected for it; a retraining already requested goes on (the trainer's result
    /// is judged as any other).
    fn on_sensor_isolated(&mut self, clock_s: f64, sensors: &[String], step: &mut Step) {
        let waiting = matches!(
            self.state,
            NodeState::DriftSuspected
                | NodeState::SourceUnidentified
                | NodeState::CollectingData
                | NodeState::DataReady
        );
        if !waiting
            || self.drift.is_empty()
            || !self.drift.iter().all(|t| sensors.contains(&t.target))
        {
            return;
        }
        let list = self
            .drift
            .iter()
            .map(|t| t.target.as_str())
            .collect::<Vec<_>>()
            .join(", ");
        self.collect_from = None;
        self.drift.clear();
        self.trackers.reset();
        self.go(
            clock_s,
            NodeState::Tracking,
            format!(
                "the drift was on {list} only, which the sensor check isolated: a sensor fault, \
                 not the process; no retraining"
            ),
            None,
            step,
        );
    }

    fn is_in_flight(&self, id: u64) -> bool {
        self.state == NodeState::Training && self.in_flight.as_ref().is_some_and(|p| p.id == id)
    }

    fn go(
        &mut self,
        clock_s: f64,
        to: NodeState,
        reason: String,
        detail: Option<EventDetail>,
        step: &mut Step,
    ) {
        self.events += 1;
        step.events.push(Event {
            index: self.events,
            seq: self.latest.0,
            t_s: self.latest.1,
            clock_s,
            from: self.state,
            to,
            reason,
            detail,
        });
        self.state = to;
    }

    fn note(&mut self, clock_s: f64, reason: String, step: &mut Step) {
        self.go(clock_s, self.state, reason, None, step);
    }

    /// Gives up on the request in flight when its trainer has gone silent (and sends it again,
    /// `silence_retries` times in a row) or when it has taken longer than the plant-time limit.
    fn check_in_flight(&mut self, clock_s: f64, step: &mut Step) {
        if self.state != NodeState::Training {
            return;
        }
        let Some(plan) = self.in_flight.as_ref() else {
            return;
        };
        let silent_s = clock_s - self.progress_clock_s;
        let plant_s = self.latest.1 - plan.t_s;
        let c = &self.config;
        let reason = if silent_s > c.trainer_silence_s {
            format!(
                "{GAVE_UP_SILENT} on request {} for {silent_s:.1} s (trainer_silence_s {} s)",
                plan.id, c.trainer_silence_s
            )
        } else if plant_s > c.training_limit_plant_s {
            format!(
                "training of request {} has run {plant_s:.0} s {GAVE_UP_PLANT_TIME} {} s)",
                plan.id, c.training_limit_plant_s
            )
        } else {
            return;
        };
        let silent = silent_s > c.trainer_silence_s;
        let Some(plan) = self.in_flight.take() else {
            return;
        };
        step.actions.push(Action::CancelRetrain {
            id: plan.id,
            reason: reason.clone(),
        });
        if silent && self.silent_in_a_row < self.config.silence_retries {
            self.silent_in_a_row += 1;
            let again = RetrainPlan {
                id: self.next_id,
                retry_of: Some(plan.retry_of.unwrap_or(plan.id)),
                ..plan
            };
            self.send(clock_s, again, format!("{reason}; sent again"), step);
            return;
        }
        self.fail_to_tracking(
            clock_s,
            &plan,
            format!("{reason}; old posterior keeps serving"),
            step,
        );
    }

    fn fail_to_tracking(
        &mut self,
        clock_s: f64,
        plan: &RetrainPlan,
        reason: String,
        step: &mut Step,
    ) {
        let id = plan.id;
        self.in_flight = None;
        self.common_cause = false;
        // A process-data retraining that failed is tried again with more data, at the next
        // refinement count: the old posterior serves meanwhile.
        let next = self.next_refinement(plan);
        let reason = match &next {
            Some(r) => format!(
                "{reason}; retrying on the process data since seq {} once {} samples of it are in",
                r.from_seq, r.at_samples
            ),
            None => reason,
        };
        self.refine = next;
        self.silent_in_a_row = 0;
        self.trackers.reset();
        // Backoff: 1, 2, 4, ... times the configured hold-off for failures in a row.
        let doublings = self.failures_in_a_row.min(MAX_HOLDOFF_DOUBLINGS);
        self.failures_in_a_row = self.failures_in_a_row.saturating_add(1);
        self.quiet_left = self
            .config
            .failure_holdoff_samples
            .saturating_mul(1usize << doublings);
        let detail = EventDetail::Failed {
            id,
            reason: reason.clone(),
        };
        self.go(
            clock_s,
            NodeState::Tracking,
            format!(
                "{reason}; trackers hold off for {} samples",
                self.quiet_left
            ),
            Some(detail),
            step,
        );
    }

    fn on_failure(&mut self, clock_s: f64, id: u64, reason: String, step: &mut Step) {
        if self.is_in_flight(id)
            && let Some(plan) = self.in_flight.clone()
        {
            self.fail_to_tracking(clock_s, &plan, reason, step);
        } else {
            self.note(
                clock_s,
                format!("ignored: failure of request {id}, which is not in flight ({reason})"),
                step,
            );
        }
    }

    fn on_swap(&mut self, clock_s: f64, version: u64, id: Option<u64>, step: &mut Step) {
        let plan = self.in_flight.take();
        let answered = matches!((&plan, id), (Some(p), Some(i)) if p.id == i)
            && self.state == NodeState::Training;
        let reason = if answered {
            format!(
                "posterior version {version} for request {} swapped in",
                id.unwrap_or_default()
            )
        } else {
            if let Some(p) = &plan {
                step.actions.push(Action::CancelRetrain {
                    id: p.id,
                    reason: format!("overtaken by posterior version {version}"),
                });
            }
            format!("posterior version {version} swapped in from outside the node")
        };
        self.doe_failed = false;
        self.common_cause = false;
        self.doe_swap = match &plan {
            Some(RetrainPlan {
                mode: RetrainMode::OfflineDoe { states, .. },
                ..
            }) if answered => Some(DoeSwap {
                seq: self.latest.0,
                spans: states
                    .iter()
                    .map(|d| (d.well, d.v_o.min(d.v_o_end), d.v_o.max(d.v_o_end)))
                    .collect(),
            }),
            _ => None,
        };
        if self.doe_swap.is_none() {
            self.moved_on = false;
        }
        let was_along = !self.along_slope.is_empty();
        self.along_slope = match &plan {
            Some(RetrainPlan {
                mode: RetrainMode::OfflineDoe { states, .. },
                ..
            }) if answered => states
                .iter()
                .filter_map(|d| d.slope_per_s.map(|r| (d.well, r.abs())))
                .collect(),
            _ => Vec::new(),
        };
        // A second retraining along the same degradation keeps the first one's base: the
        // posterior it replaces is already a blend.
        self.slope_base = match (&plan, self.along_slope.is_empty()) {
            (_, true) => None,
            (Some(p), false) if !was_along => p.parent_version,
            (_, false) => self.slope_base,
        };
        if answered
            && let Some(RetrainPlan {
                mode: RetrainMode::OfflineDoe { states, .. },
                ..
            }) = &plan
        {
            step.actions
                .extend(states.iter().map(|s| Action::SetIdentifierReference {
                    well: s.well,
                    v_o: s.v_o,
                }));
        }
        self.posterior_version = Some(version);
        self.collect_from = None;
        self.refine = match &plan {
            Some(p) if answered => self.next_refinement(p),
            _ => None,
        };
        let reason = match (&plan, &self.refine) {
            (
                Some(RetrainPlan {
                    mode: RetrainMode::ProcessData { from_seq, to_seq },
                    ..
                }),
                refine,
            ) if answered => {
                let had = to_seq + 1 - from_seq;
                let next = refine.as_ref().map_or_else(
                    || "; no refinement configured after it".to_string(),
                    |r| {
                        format!(
                            "; refined on the process data since seq {from_seq} once {} samples \
                             of it are in (seq {}, {} samples from now)",
                            r.at_samples,
                            from_seq + r.at_samples as u64 - 1,
                            r.at_samples as u64 - had
                        )
                    },
                );
                format!("{reason}: trained on {had} samples of process data{next}")
            }
            _ => reason,
        };
        self.go(
            clock_s,
            NodeState::Swapped,
            reason,
            Some(EventDetail::Swapped { version, id }),
            step,
        );
        self.trackers.reset();
        self.failures_in_a_row = 0;
        self.silent_in_a_row = 0;
        self.quiet_left = self.config.refractory_samples;
        self.go(
            clock_s,
            NodeState::Refractory,
            format!(
                "trackers restarted; {} samples before they may trigger again",
                self.quiet_left
            ),
            None,
            step,
        );
        if self.quiet_left == 0 {
            self.go(
                clock_s,
                NodeState::Tracking,
                "no refractory period configured".into(),
                None,
                step,
            );
        }
    }

    fn on_gap(&mut self, clock_s: f64, reason: &str, step: &mut Step) {
        self.trackers.reset();
        self.last_seq = None;
        if let Some(r) = self.refine.take() {
            self.note(
                clock_s,
                format!(
                    "gap ({reason}): the refinement on the process data since seq {} is dropped \
                     (it must be contiguous)",
                    r.from_seq
                ),
                step,
            );
        }
        match self.state {
            NodeState::DriftSuspected => self.go(
                clock_s,
                NodeState::Tracking,
                format!("gap ({reason}): drift evidence discarded, trackers restarted"),
                None,
                step,
            ),
            NodeState::CollectingData => {
                self.collect_from = None;
                self.note(
                    clock_s,
                    format!("gap ({reason}): process data must be contiguous, collection restarts"),
                    step,
                );
            }
            _ => self.note(clock_s, format!("gap ({reason}): trackers restarted"), step),
        }
    }

    fn on_sample(&mut self, clock_s: f64, s: &Sample, step: &mut Step) {
        match self.state {
            NodeState::Tracking => {
                if self.quiet_left > 0 {
                    self.quiet_left -= 1;
                    return;
                }
                let mut fired: Vec<TargetStatus> =
                    step.trackers.iter().filter(|t| t.fired).cloned().collect();
                let by_band = !fired.is_empty();
                // A target the sequential test fired on that the band did not: a slow drift
                // the band's count absorbed (its current count goes with it).
                for name in &s.sequential {
                    if fired.iter().any(|t| &t.target == name) {
                        continue;
                    }
                    let mut t = step
                        .trackers
                        .iter()
                        .find(|t| &t.target == name)
                        .cloned()
                        .unwrap_or(TargetStatus {
                            target: name.clone(),
                            z: 0,
                            window: 0,
                            outside: false,
                            fired: false,
                            sequential: false,
                        });
                    t.fired = true;
                    t.sequential = true;
                    fired.push(t);
                }
                if fired.is_empty() {
                    if self.refine_if_due(clock_s, s, step) {
                        return;
                    }
                    return self.watch_settling(clock_s, s, step);
                }
                let list = fired
                    .iter()
                    .map(|t| {
                        if t.sequential {
                            format!("{} (sequential test; Z={}/{})", t.target, t.z, t.window)
                        } else {
                            format!("{} Z={}/{}", t.target, t.z, t.window)
                        }
                    })
                    .collect::<Vec<_>>()
                    .join(", ");
                self.drift_seq = s.seq;
                self.common_cause = false;
                self.drift = fired.clone();
                let dropped = self.refine.take().map_or_else(String::new, |r| {
                    format!(
                        " (the refinement on the process data since seq {} is dropped: a new \
                         drift starts its own)",
                        r.from_seq
                    )
                });
                let why = if by_band {
                    format!(
                        "outside the band more than {} times in the horizon: {list}",
                        self.config.tracker.sensitivity
                    )
                } else {
                    format!("the sequential test on the anchored residual fired: {list}")
                };
                let why = why + &dropped;
                self.go(
                    clock_s,
                    NodeState::DriftSuspected,
                    why,
                    Some(EventDetail::Drift { fired }),
                    step,
                );
                let verify = self.config.refractory_samples + self.config.doe_verify_samples;
                // Only a drift of the retrained wells' own targets says that retraining did
                // not work; another well's drift is a new question for the estimator.
                if let Some(DoeSwap { seq: at, spans }) = self.doe_swap.take()
                    && s.seq.saturating_sub(at) <= verify as u64
                    && self
                        .drift
                        .iter()
                        .any(|t| well_of(&t.target).is_some_and(|w| spans.iter().any(|d| d.0 == w)))
                {
                    let wells: Vec<usize> = spans.iter().map(|d| d.0).collect();
                    // The estimator names every retrained well away from what its DoE
                    // spanned: the valve went on moving after the estimate. A new DoE at the
                    // new estimate, once; a model that cannot reproduce the plant at the
                    // state it was trained for falls back to process data.
                    let named = self.named_wells(s);
                    let moved_on = self.config.doe_moved_on_v_o > 0.0
                        && !self.moved_on
                        && spans.iter().all(|(w, lo, hi)| {
                            named.iter().any(|e| {
                                e.well == *w
                                    && (e.estimate < lo - self.config.doe_moved_on_v_o
                                        || e.estimate > hi + self.config.doe_moved_on_v_o)
                            })
                        });
                    if moved_on {
                        let list = spans
                            .iter()
                            .map(|(w, lo, hi)| {
                                let now = named.iter().find(|e| e.well == *w).map(|e| e.estimate);
                                format!(
                                    "well{w} {:.3} (the DoE spanned {lo:.3}..{hi:.3})",
                                    now.unwrap_or(f64::NAN)
                                )
                            })
                            .collect::<Vec<_>>()
                            .join(", ");
                        self.note(
                            clock_s,
                            format!(
                                "drift again {} samples after the DoE retraining at well(s) \
                                 {wells:?}, and the estimator says the plant moved on since: \
                                 {list}; retraining by DoE at the new estimate",
                                s.seq - at
                            ),
                            step,
                        );
                        self.moved_on = true;
                        return self.identified(clock_s, s, named, step);
                    }
                    self.go(
                        clock_s,
                        NodeState::SourceUnidentified,
                        format!(
                            "the DoE retraining at well(s) {wells:?} (swapped at seq {at}) did not \
                             bring the coverage back: drift again {} samples later; falling back \
                             to retraining on process data",
                            s.seq - at
                        ),
                        None,
                        step,
                    );
                    self.doe_failed = true;
                    return self.start_collecting(clock_s, s, step);
                }
                // A drift long after the swap: the retraining before it had held.
                self.moved_on = false;
                self.suspect(clock_s, s, step);
            }
            NodeState::DriftSuspected => self.suspect(clock_s, s, step),
            NodeState::CollectingData => {
                // A slow degradation may cross the estimator's threshold only after the
                // trackers fired: a DoE at the identified state beats waiting for data.
                let named = self.named_wells(s);
                if named.is_empty() || self.doe_failed || self.common_cause {
                    self.collect(clock_s, s, step);
                } else {
                    self.collect_from = None;
                    self.identified(clock_s, s, named, step);
                }
            }
            NodeState::Refractory => {
                self.quiet_left = self.quiet_left.saturating_sub(1);
                if self.quiet_left == 0 {
                    self.trackers.reset();
                    self.go(
                        clock_s,
                        NodeState::Tracking,
                        "refractory period over; trackers restarted".into(),
                        None,
                        step,
                    );
                }
            }
            // Training waits for notifications; the transient states are never at rest.
            _ => {}
        }
    }

    /// The refinement that follows `plan`, a process-data retraining: the first configured
    /// count above the samples it had. None for any other plan.
    fn next_refinement(&self, plan: &RetrainPlan) -> Option<Refinement> {
        let RetrainMode::ProcessData { from_seq, to_seq } = plan.mode else {
            return None;
        };
        let had = (to_seq + 1).saturating_sub(from_seq) as usize;
        let at = self
            .config
            .refine_data_samples
            .iter()
            .copied()
            .find(|&n| n > had)?;
        Some(Refinement {
            from_seq,
            at_samples: at,
            wells: plan.wells.clone(),
            drift: self.drift.clone(),
        })
    }

    /// Asks for the refinement once its samples are in: a retraining on every sample since
    /// the collection began, from the serving posterior (the one trained on fewer).
    fn refine_if_due(&mut self, clock_s: f64, s: &Sample, step: &mut Step) -> bool {
        let due = self
            .refine
            .as_ref()
            .is_some_and(|r| s.seq + 1 >= r.from_seq + r.at_samples as u64);
        if !due {
            return false;
        }
        let Some(r) = self.refine.take() else {
            return false;
        };
        self.drift = r.drift;
        self.go(
            clock_s,
            NodeState::DataReady,
            format!(
                "{} samples of process data collected (seq {}..={}): refining the posterior \
                 trained on fewer",
                s.seq + 1 - r.from_seq,
                r.from_seq,
                s.seq
            ),
            None,
            step,
        );
        self.request(
            clock_s,
            s,
            r.wells,
            RetrainMode::ProcessData {
                from_seq: r.from_seq,
                to_seq: s.seq,
            },
            step,
        );
        true
    }

    /// Retrain at the settled state once a degradation the serving posterior was trained
    /// along has stopped: the estimator names those wells (their opening is away from the
    /// reference the swap set) and none of the wells it names is still moving.
    fn watch_settling(&mut self, clock_s: f64, s: &Sample, step: &mut Step) {
        if !self.config.settled_retrain || self.along_slope.is_empty() {
            return;
        }
        let named = self.named_wells(s);
        let z = self.config.settled_slope_z;
        let rate = |well: usize| {
            self.along_slope
                .iter()
                .find(|(w, _)| *w == well)
                .map(|(_, r)| *r)
        };
        let stopped = |w: &WellEstimate| {
            let flat = w.slope_per_s.abs() <= z * w.slope_std_per_s;
            let tail_flat = rate(w.well).is_some_and(|r| {
                w.tail_slope_per_s.abs() + z * w.tail_slope_std_per_s
                    <= self.config.settled_rate_fraction * r
            });
            !w.continuing && (flat || tail_flat)
        };
        let settled = !named.is_empty()
            && named.iter().all(stopped)
            && named.iter().any(|w| rate(w.well).is_some());
        if !settled {
            return;
        }
        let wells: Vec<usize> = std::mem::take(&mut self.along_slope)
            .into_iter()
            .map(|(w, _)| w)
            .collect();
        self.next_init = self.slope_base.take();
        let from = self.next_init.map_or_else(String::new, |v| {
            format!(" from the networks of posterior version {v}, which served before it")
        });
        self.note(
            clock_s,
            format!(
                "the degradation the serving posterior was trained along has stopped (well(s) \
                 {wells:?}): retraining at the settled state{from}"
            ),
            step,
        );
        self.identified(clock_s, s, named, step);
        // Taken by the request, if one went out: not left for a later one.
        self.next_init = None;
    }

    fn suspect(&mut self, clock_s: f64, s: &Sample, step: &mut Step) {
        if !self.config.identification {
            self.go(
                clock_s,
                NodeState::SourceUnidentified,
                "drift-source identification is switched off".into(),
                None,
                step,
            );
            return self.start_collecting(clock_s, s, step);
        }
        let named = self.named_wells(s);
        let n = self.config.common_cause_wells;
        // Wells that drift together and are all named: a well named whose own targets did
        // not fire in this drift is an older change the estimator still sees (a valve that
        // went on moving after its retraining), not part of this one.
        let together: Vec<usize> = named
            .iter()
            .map(|w| w.well)
            .filter(|w| self.drift.iter().any(|t| well_of(&t.target) == Some(*w)))
            .collect();
        if n > 0 && together.len() >= n {
            let wells = together;
            self.go(
                clock_s,
                NodeState::SourceUnidentified,
                format!(
                    "unknown: wells {wells:?} drift together and the estimator names each; a \
                     change common to \
                     several wells (density, friction, a shared line) is likelier than that many \
                     valves moving together, and the estimator knows only valves; retraining \
                     every well on process data"
                ),
                None,
                step,
            );
            self.common_cause = true;
            return self.start_collecting(clock_s, s, step);
        }
        if !named.is_empty() {
            return self.identified(clock_s, s, named, step);
        }
        // The estimator's residual test: where the fitted model cannot explain a well's data,
        // no opening it estimates is an answer, and waiting for one would only delay the
        // process-data retraining.
        if let Some(bad) = s
            .identification
            .as_ref()
            .map(IdentificationReport::unexplained)
            .filter(|b| !b.is_empty())
        {
            self.go(
                clock_s,
                NodeState::SourceUnidentified,
                format!(
                    "unidentified: the fitted model cannot explain the data of well(s) {bad:?} \
                     (median normalised innovation above the estimator's fit_median_nis_max); \
                     retraining on process data"
                ),
                None,
                step,
            );
            return self.start_collecting(clock_s, s, step);
        }
        let waited = s.seq - self.drift_seq;
        if waited as usize >= self.config.identification_wait_samples {
            self.go(
                clock_s,
                NodeState::SourceUnidentified,
                format!("no well identified within {waited} samples of the drift"),
                None,
                step,
            );
            self.start_collecting(clock_s, s, step);
        }
    }

    /// The wells the estimator names in this sample (none when identification is off).
    fn named_wells(&self, s: &Sample) -> Vec<WellEstimate> {
        if !self.config.identification {
            return Vec::new();
        }
        s.identification
            .as_ref()
            .map(|r| r.identified().cloned().collect())
            .unwrap_or_default()
    }

    fn identified(&mut self, clock_s: f64, s: &Sample, named: Vec<WellEstimate>, step: &mut Step) {
        let list = named
            .iter()
            .map(|w| {
                let slope = if w.continuing {
                    format!(
                        ", continuing at {:.3e} ± {:.1e} /s",
                        w.slope_per_s, w.slope_std_per_s
                    )
                } else {
                    String::new()
                };
                format!(
                    "well{} v_o {:.4} ± {:.4} (reference {:.4}, z {:.1}){slope}",
                    w.well, w.estimate, w.std, w.reference, w.z
                )
            })
            .collect::<Vec<_>>()
            .join("; ");
        let states: Vec<DoeState> = named
            .iter()
            .map(|w| {
                let slope = w.continuing.then_some(w.slope_per_s);
                let end = w.estimate + slope.unwrap_or(0.0) * self.config.doe_horizon_s;
                DoeState {
                    well: w.well,
                    parameter: w.parameter,
                    v_o: w.estimate.clamp(MIN_DOE_V_O, 1.0),
                    v_o_std: w.std,
                    slope_per_s: slope,
                    v_o_end: end.clamp(MIN_DOE_V_O, 1.0),
                }
            })
            .collect();
        self.go(
            clock_s,
            NodeState::SourceIdentified,
            list,
            Some(EventDetail::Identified { estimates: named }),
            step,
        );
        self.go(
            clock_s,
            NodeState::DataReady,
            "DoE through the plant model at the estimated state".into(),
            None,
            step,
        );
        let wells = states.iter().map(|d| d.well).collect();
        let v_o = s
            .identification
            .iter()
            .flat_map(|r| &r.wells)
            .map(|w| {
                if w.identified {
                    w.estimate
                } else {
                    w.reference
                }
            })
            .collect();
        self.request(
            clock_s,
            s,
            wells,
            RetrainMode::OfflineDoe { states, v_o },
            step,
        );
    }

    fn start_collecting(&mut self, clock_s: f64, s: &Sample, step: &mut Step) {
        // The samples since the drift fired are already post-fault process data.
        self.collect_from = Some(self.drift_seq);
        self.go(
            clock_s,
            NodeState::CollectingData,
            format!(
                "collecting {} samples of process data from seq {}",
                self.config.data_wait_samples, self.drift_seq
            ),
            None,
            step,
        );
        self.collect(clock_s, s, step);
    }

    fn collect(&mut self, clock_s: f64, s: &Sample, step: &mut Step) {
        let from = *self.collect_from.get_or_insert(s.seq);
        let collected = s.seq - from + 1;
        if collected < self.config.data_wait_samples as u64 {
            return;
        }
        self.go(
            clock_s,
            NodeState::DataReady,
            format!(
                "{collected} samples of process data collected (seq {from}..={})",
                s.seq
            ),
            None,
            step,
        );
        let mut wells: Vec<usize> = self
            .drift
            .iter()
            .filter_map(|t| well_of(&t.target))
            .collect();
        // A change common to several wells is every well's: one whose band still holds the
        // plant has moved too, and its free run no longer reproduces it.
        if self.common_cause {
            wells.extend(
                s.identification
                    .iter()
                    .flat_map(|r| r.wells.iter().map(|w| w.well)),
            );
        }
        wells.sort_unstable();
        wells.dedup();
        self.request(
            clock_s,
            s,
            wells,
            RetrainMode::ProcessData {
                from_seq: from,
                to_seq: s.seq,
            },
            step,
        );
    }

    fn request(
        &mut self,
        clock_s: f64,
        s: &Sample,
        wells: Vec<usize>,
        mode: RetrainMode,
        step: &mut Step,
    ) {
        let plan = RetrainPlan {
            id: self.next_id,
            seq: s.seq,
            t_s: s.t_s,
            wells,
            targets: self.drift.iter().map(|t| t.target.clone()).collect(),
            parent_version: self.posterior_version,
            mode,
            init_version: self.next_init.take(),
            retry_of: None,
        };
        self.send(clock_s, plan, String::new(), step);
    }

    /// Puts `plan` in flight and asks for it; `why` opens the event's reason (a retry's cause).
    fn send(&mut self, clock_s: f64, plan: RetrainPlan, why: String, step: &mut Step) {
        self.next_id = plan.id + 1;
        self.progress_clock_s = clock_s;
        self.progress_steps = None;
        self.in_flight = Some(plan.clone());
        step.actions.push(Action::RequestRetrain(plan.clone()));
        let c = &self.config;
        let sent = format!(
            "retrain request {} sent; given up after {} s without progress from the trainer, or {} s of plant time",
            plan.id, c.trainer_silence_s, c.training_limit_plant_s
        );
        self.go(
            clock_s,
            NodeState::Training,
            if why.is_empty() {
                sent
            } else {
                format!("{why}: {sent}")
            },
            Some(EventDetail::RetrainRequested { plan }),
            step,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_names_are_the_serde_names() {
        use NodeState::*;
        for s in [
            Tracking,
            DriftSuspected,
            SourceIdentified,
            SourceUnidentified,
            CollectingData,
            DataReady,
            Training,
            Swapped,
            Refractory,
        ] {
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
    }

    #[test]
    fn a_drift_on_an_isolated_sensor_alone_is_dropped() {
        let sample = |seq: u64, sequential: Vec<String>| {
            Input::Sample(Sample {
                seq,
                t_s: seq as f64,
                targets: vec![crate::tracker::TargetSample {
                    target: "well1.p_rh_bar".into(),
                    measured: 1.0,
                    lower: 0.9,
                    upper: 1.1,
                }],
                identification: None,
                sequential,
            })
        };
        for (isolated, back) in [("well1.p_rh_bar", true), ("well2.p_rh_bar", false)] {
            let mut n = CognitiveNode::new(NodeConfig::default()).unwrap();
            n.handle(0.0, &sample(0, vec![])).unwrap();
            n.handle(1.0, &sample(1, vec!["well1.p_rh_bar".into()]))
                .unwrap();
            assert_eq!(n.state(), NodeState::DriftSuspected);
            let step = n
                .handle(
                    2.0,
                    &Input::SensorIsolated {
                        sensors: vec![isolated.into()],
                    },
                )
                .unwrap();
            if back {
                assert_eq!(n.state(), NodeState::Tracking);
                assert_eq!(step.events.len(), 1);
                assert!(
                    step.events[0].reason.contains("sensor fault"),
                    "{:?}",
                    step.events
                );
            } else {
                // Another sensor's isolation says nothing of this drift.
                assert_eq!(n.state(), NodeState::DriftSuspected);
                assert!(step.events.is_empty());
            }
        }
    }

    #[test]
    fn well_numbers_parse_from_target_names() {
        assert_eq!(well_of("well2.m_l_kg"), Some(2));
        assert_eq!(well_of("well10.q_l_lpm"), Some(10));
        assert_eq!(well_of("p_pump_bar"), None);
    }

    #[test]
    fn bad_config_names_the_nested_field() {
        let mut c = NodeConfig::default();
        c.tracker.horizon_samples = 0;
        let err = c.validate().unwrap_err();
        assert_eq!(err.field, "tracker.horizon_samples");
        let c = NodeConfig {
            trainer_silence_s: f64::NAN,
            ..NodeConfig::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "trainer_silence_s");
        let c = NodeConfig {
            training_limit_plant_s: 0.0,
            ..NodeConfig::default()
        };
        assert_eq!(c.validate().unwrap_err().field, "training_limit_plant_s");
        let parsed: Result<NodeConfig, _> = serde_json::from_str(r#"{"refractory": 10}"#);
        assert!(parsed.unwrap_err().to_string().contains("refractory"));
    }
}
