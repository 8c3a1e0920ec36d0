//! The twin's cognitive side: the pure `cognitive` crate (trackers, node, drift-source
//! estimator) wired to bus messages. No IO here either: the daemon hands in what arrived
//! (measurements with their predictions, trainer status, push outcomes) and publishes what
//! comes back (`twin/cognitive` every sample, `twin/retrain` requests).

use std::collections::VecDeque;

use crate::detect::targets::target_samples;
use crate::ensure_field;
use crate::shared::toml_file::FieldError;
use bus::msg::{
    BusMessage, Cognitive, CognitiveEvent, DoeFocus, DoeRequest, Meas, Pred, RetrainData,
    RetrainRequest, Tracker, TrainerState, TrainerStatus,
};
use cognitive::identify::{Identifier, IdentifierConfig};
use cognitive::node::{
    Action, CognitiveNode, Event, EventDetail, Input, NodeConfig, NodeState, RetrainMode, Sample,
};
use cognitive::tracker::TargetStatus;
use plant_sim::PhysicsFile;
use serde::Deserialize;

/// The DoE the twin asks the trainer for when the drift source is identified.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetrainDoe {
    /// Experiments in the design (the paper's offline design has 4000; transfer learning
    /// needs far fewer).
    pub n_experiments: u32,
    /// Duration of each experiment [s].
    pub experiment_s: f64,
    /// Gas-lift injection bounds [sL/min].
    pub q_g_slpm: [f64; 2],
    /// Pump pressure bounds [bar a].
    pub p_pump_bar: [f64; 2],
    /// Seed of the design (the request id is added so that two requests differ).
    pub seed: u64,
    pub noise: bool,
    /// Share of the experiments drawn at pump pressures within `focus_p_pump_bar` of the
    /// measured one (mean of the last minute) instead of over `p_pump_bar` (0: none): the
    /// optimiser reads the retrained networks' steady state where the plant runs, and a
    /// design spread over 1.3-4 bar leaves few experiments there.
    pub focus_share: f64,
    /// Half-width of the focused pump pressure range [bar].
    pub focus_p_pump_bar: f64,
}

impl Default for RetrainDoe {
    fn default() -> Self {
        Self {
            n_experiments: 300,
            experiment_s: 100.0,
            // The offline design's bounds (PLANT_MODEL.md), so that the retrained networks
            // cover the operating envelope the first posterior did.
            q_g_slpm: [1.0, 5.0],
            p_pump_bar: [1.3, 4.0],
            seed: 7,
            noise: true,
            focus_share: 0.5,
            focus_p_pump_bar: 0.15,
        }
    }
}

/// `[cognitive]` in the twin's config file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CognitionSettings {
    /// Run the tracker and node at all (off: the twin only predicts).
    pub enabled: bool,
    /// The node: tracker (MH, sensitivity), identification switch, waits, refractory period,
    /// training timeout.
    pub node: NodeConfig,
    /// The drift-source estimator's tuning (its reference openings and sensor noise come
    /// from the physics file).
    pub identifier: IdentifierConfig,
    /// The physics file the estimator and the retraining DoE run on (`docs/CALIBRATION.md`);
    /// relative to the working directory. Default: the embedded `models/physics/nominal.toml`.
    pub physics: Option<std::path::PathBuf>,
    /// The DoE of an identified-source request.
    pub doe: RetrainDoe,
    /// Lockstep clock: while training, hold this sample's `twin/cognitive` message (the
    /// plant's go-ahead) until the swap or the failure, so that plant time stands still.
    pub lockstep_hold: bool,
    /// The sequential test on the anchored residual (issue #25): a second drift detector
    /// that a slow drift cannot hide from.
    pub sequential: crate::detect::sequential::SequentialSettings,
    /// The model-free check of each sensor (issue #25 item 3): a sensor that froze, got
    /// noisy, spikes or drops out is isolated, and no process model is retrained for it.
    pub sensor_check: crate::detect::sensor_health::SensorCheckSettings,
    /// The meter check (issue #25 item 3): after the sequential test's alarm, a well's output
    /// meter that alone leaves the physics (a bias, a drift) is isolated like a faulty sensor,
    /// and the estimator's naming of that well's valve waits for its verdict.
    pub meter_check: crate::detect::sensor_health::MeterCheckSettings,
}

impl Default for CognitionSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            node: twin_node_default(),
            identifier: IdentifierConfig::default(),
            physics: None,
            doe: RetrainDoe::default(),
            lockstep_hold: false,
            sequential: crate::detect::sequential::SequentialSettings::default(),
            sensor_check: crate::detect::sensor_health::SensorCheckSettings::default(),
            meter_check: crate::detect::sensor_health::MeterCheckSettings::default(),
        }
    }
}

/// The twin's node: the paper's, but with a fast answer to an unidentified drift (issue #25
/// item 4): a first retraining on the 400 samples since the drift (two of the trainer's
/// 200-sample blocks, its least), fine-tuned from the serving posterior, then refined on
/// everything since the drift at 1200 and 3600 samples, instead of 5000 samples of waiting
/// with decisions held; and several wells named at once are "unknown" (`common_cause_wells`),
/// not as many valves. `data_wait_samples = 5000`, `refine_data_samples = []` and
/// `common_cause_wells = 0` are the paper's.
pub fn twin_node_default() -> NodeConfig {
    NodeConfig {
        data_wait_samples: 400,
        refine_data_samples: vec![1200, 3600],
        common_cause_wells: 2,
        ..NodeConfig::default()
    }
}

/// The physics file the twin ships with: the rig's published parameters, not fitted.
pub const NOMINAL_PHYSICS_TOML: &str = include_str!("../../models/physics/nominal.toml");

impl CognitionSettings {
    /// The physics file named by `physics`, or the embedded nominal one.
    pub fn physics_file(&self) -> anyhow::Result<PhysicsFile> {
        Ok(match &self.physics {
            Some(path) => PhysicsFile::from_file(path)
                .map_err(|e| anyhow::anyhow!("cognitive.physics: {e}"))?,
            None => PhysicsFile::from_toml_str(NOMINAL_PHYSICS_TOML)
                .expect("the embedded nominal physics file is valid (plant_sim tests it)"),
        })
    }

    pub fn validate(&self) -> Result<(), FieldError> {
        self.node
            .validate()
            .map_err(|e| FieldError::from(e).within("cognitive.node"))?;
        self.identifier
            .validate()
            .map_err(|e| FieldError::from(e).within("cognitive.identifier"))?;
        self.sequential.validate()?;
        self.sensor_check.validate()?;
        self.meter_check.validate()?;
        let d = &self.doe;
        ensure_field!(
            d.n_experiments >= 1,
            "cognitive.doe.n_experiments",
            "must be >= 1"
        );
        ensure_field!(
            d.experiment_s.is_finite() && d.experiment_s > 0.0,
            "cognitive.doe.experiment_s",
            "must be > 0, is {}",
            d.experiment_s
        );
        ensure_field!(
            (0.0..=1.0).contains(&d.focus_share),
            "cognitive.doe.focus_share",
            "must be in [0, 1], is {}",
            d.focus_share
        );
        ensure_field!(
            d.focus_p_pump_bar.is_finite() && d.focus_p_pump_bar > 0.0,
            "cognitive.doe.focus_p_pump_bar",
            "must be > 0, is {}",
            d.focus_p_pump_bar
        );
        for (name, b) in [("q_g_slpm", d.q_g_slpm), ("p_pump_bar", d.p_pump_bar)] {
            ensure_field!(
                b[0].is_finite() && b[1].is_finite() && b[0] < b[1],
                format!("cognitive.doe.{name}"),
                "[{}, {}] must be finite with low below high",
                b[0],
                b[1]
            );
        }
        Ok(())
    }
}

/// What one input produced.
#[derive(Debug, Default)]
pub struct CogOutput {
    /// Publish on `twin/cognitive` (every sample; for other inputs only when something
    /// happened).
    pub cognitive: Option<Cognitive>,
    /// Publish on `twin/retrain`.
    pub retrain: Vec<RetrainRequest>,
}

/// The cognitive node, the estimator and the process-data buffer of one twin.
#[derive(Debug)]
pub struct Cognition {
    settings: CognitionSettings,
    node: CognitiveNode,
    ident: Option<Identifier>,
    /// The meter check, on the readings as they came (None: off).
    meter: Option<cognitive::meter_check::MeterCheck>,
    /// Targets of a drift the node raised since the last sample (the band's count as well as
    /// the sequential test): the meter check is armed by them on the next sample.
    drift_targets: Vec<String>,
    twin_run_id: String,
    /// The current run's recent samples, for process-data requests.
    history: VecDeque<Meas>,
    run_id: String,
    seq: u64,
    t_s: f64,
    version: u64,
    trackers: Vec<Tracker>,
    warned: std::time::Instant,
    /// The physics file, as sent with each DoE request.
    physics_toml: String,
}

impl Cognition {
    pub fn new(
        settings: CognitionSettings,
        twin_run_id: &str,
        version: u64,
    ) -> anyhow::Result<Self> {
        settings.validate()?;
        let node = CognitiveNode::new(settings.node.clone())
            .map_err(|e| anyhow::anyhow!("cognitive node: {e}"))?
            .with_posterior_version(version);
        let physics = settings.physics_file()?;
        let ident = if settings.node.identification {
            Some(
                Identifier::with_physics(settings.identifier.clone(), &physics)
                    .map_err(|e| anyhow::anyhow!("drift-source estimator: {e}"))?,
            )
        } else {
            None
        };
        let meter = (settings.meter_check.enabled && settings.sensor_check.enabled)
            .then(|| {
                cognitive::meter_check::MeterCheck::new(settings.meter_check.check, &physics.plant)
                    .map_err(|e| anyhow::anyhow!("meter check: {e}"))
            })
            .transpose()?;
        Ok(Self {
            node,
            ident,
            meter,
            drift_targets: Vec::new(),
            twin_run_id: twin_run_id.to_string(),
            history: VecDeque::new(),
            run_id: String::new(),
            seq: 0,
            t_s: 0.0,
            version,
            trackers: Vec::new(),
            warned: std::time::Instant::now() - std::time::Duration::from_secs(10),
            physics_toml: physics.to_toml_string(),
            settings,
        })
    }

    pub fn state(&self) -> NodeState {
        self.node.state()
    }

    /// Whether the twin should hold the plant (lockstep) until this training ends.
    pub fn holds_clock(&self) -> bool {
        self.settings.lockstep_hold && self.node.state() == NodeState::Training
    }

    /// The request id on the bus of node request `id`.
    pub fn request_id(&self, id: u64) -> String {
        format!("{}/{id}", self.twin_run_id)
    }

    /// Node request id of a bus request id of this twin.
    fn node_id(&self, request_id: &str) -> Option<u64> {
        let (prefix, id) = request_id.rsplit_once('/')?;
        (prefix == self.twin_run_id).then(|| id.parse().ok())?
    }

    fn warn(&mut self, msg: &str) {
        if self.warned.elapsed() >= std::time::Duration::from_secs(1) {
            self.warned = std::time::Instant::now();
            tracing::warn!("{msg}");
        }
    }

    /// One measurement, with the twin's prediction for it when there is one. Always returns
    /// a `twin/cognitive` message: in lockstep mode it is the plant's go-ahead.
    /// One sample: its prediction (none before the history is full) and the targets whose
    /// sequential test fired at it.
    pub fn on_meas(
        &mut self,
        clock_s: f64,
        meas: &Meas,
        pred: Option<&Pred>,
        sequential: &[String],
    ) -> CogOutput {
        let mut out = CogOutput::default();
        let mut events = Vec::new();
        let restarted = !self.run_id.is_empty() && self.run_id != meas.run_id;
        let hole = !restarted && !self.run_id.is_empty() && meas.seq != self.seq + 1;
        if restarted || hole || pred.is_some_and(|p| p.gap) {
            self.history.clear();
            if let Some(id) = &mut self.ident {
                id.gap();
            }
            let reason = if restarted {
                "the plant restarted"
            } else {
                "samples were lost"
            };
            self.feed(
                clock_s,
                &Input::Gap {
                    reason: reason.into(),
                },
                &mut out,
                &mut events,
            );
        }
        self.run_id = meas.run_id.clone();
        self.seq = meas.seq;
        self.t_s = meas.t_s;
        // Process-data requests send the sensors only, whatever the caller handed in.
        self.history.push_back(meas.clone().into_sensors());
        let n = &self.settings.node;
        let keep = n
            .refine_data_samples
            .iter()
            .copied()
            .fold(n.data_wait_samples, usize::max)
            + 64;
        while self.history.len() > keep {
            self.history.pop_front();
        }
        let report = match &mut self.ident {
            Some(id) => match id.update(&crate::detect::sensor_health::rig_sample(meas)) {
                Ok(mut r) => {
                    // A well whose meter the meter check is still weighing against the
                    // process (or has named) is not named: a biased flow meter reads as a valve
                    // that moved for the first samples, before the other output shows it did not.
                    if let Some(m) = &self.meter {
                        for w in r.wells.iter_mut().filter(|w| m.holds(w.well)) {
                            w.identified = false;
                        }
                    }
                    Some(r)
                }
                Err(e) => {
                    self.warn(&format!("drift-source estimator at seq {}: {e}", meas.seq));
                    None
                }
            },
            None => None,
        };
        if let Some(p) = pred {
            self.version = p.posterior_version;
            let input = Input::Sample(Sample {
                seq: meas.seq,
                t_s: meas.t_s,
                targets: target_samples(p),
                identification: report,
                sequential: sequential.to_vec(),
            });
            if let Some(trackers) = self.feed(clock_s, &input, &mut out, &mut events) {
                self.trackers = trackers.iter().map(|s| self.tracker(s)).collect();
            }
        }
        out.cognitive = Some(self.message(events));
        out
    }

    /// One sample as read, before the sensor guard changed it (`sequential`: the targets whose
    /// sequential test fired at it; `isolated`: the sensors the model-free check holds
    /// faulty). The meter check's changes; call before [`Self::on_meas`] of the same sample,
    /// whose estimator answer then waits for a verdict still pending.
    pub fn on_raw(
        &mut self,
        raw: &Meas,
        sequential: &[String],
        isolated: &[String],
    ) -> Vec<cognitive::meter_check::MeterEvent> {
        let Some(m) = self.meter.as_mut() else {
            return Vec::new();
        };
        let mut fired = std::mem::take(&mut self.drift_targets);
        fired.extend(sequential.iter().cloned());
        match m.update(
            &crate::detect::sensor_health::rig_sample(raw),
            &fired,
            isolated,
        ) {
            Ok(ev) => ev,
            Err(e) => {
                m.gap();
                self.warn(&format!("meter check at seq {}: {e}", raw.seq));
                Vec::new()
            }
        }
    }

    /// The meters the meter check names now.
    pub fn named_meters(&self) -> Vec<String> {
        self.meter
            .as_ref()
            .map(cognitive::meter_check::MeterCheck::named)
            .unwrap_or_default()
    }

    /// A trainer's status about one of this twin's requests.
    pub fn on_trainer(&mut self, clock_s: f64, st: &TrainerStatus) -> CogOutput {
        let mut out = CogOutput::default();
        let Some(id) = st.request_id.as_deref().and_then(|r| self.node_id(r)) else {
            return out;
        };
        let input = match st.state {
            TrainerState::Accepted => Input::RetrainAccepted { id },
            TrainerState::Progress => Input::RetrainProgress {
                id,
                steps: st.steps.unwrap_or(0),
            },
            TrainerState::Failed => Input::RetrainFailed {
                id,
                reason: if st.detail.is_empty() {
                    "the trainer gave no reason".into()
                } else {
                    st.detail.clone()
                },
            },
            TrainerState::Ready | TrainerState::Pushed => return out,
        };
        self.notify(clock_s, &input, &mut out);
        out
    }

    /// A push was accepted: `version` serves now; `request_id` from its provenance.
    pub fn on_swap(&mut self, clock_s: f64, version: u64, request_id: Option<&str>) -> CogOutput {
        let mut out = CogOutput::default();
        self.version = version;
        let id = request_id.and_then(|r| self.node_id(r));
        self.notify(clock_s, &Input::PosteriorSwapped { version, id }, &mut out);
        out
    }

    /// A push was rejected; it answers the request in flight if its provenance says so.
    pub fn on_rejected(
        &mut self,
        clock_s: f64,
        version: u64,
        request_id: Option<&str>,
        reason: &str,
    ) -> CogOutput {
        let mut out = CogOutput::default();
        let mut events = vec![CognitiveEvent::Rejected {
            version,
            reason: reason.to_string(),
        }];
        if let Some(id) = request_id.and_then(|r| self.node_id(r)) {
            let input = Input::PosteriorRejected {
                id,
                reason: reason.to_string(),
            };
            self.feed(clock_s, &input, &mut out, &mut events);
        }
        out.cognitive = Some(self.message(events));
        out
    }

    /// The sensor check isolated `sensors` (all of them, now): the node drops a drift on them
    /// alone. The events go out with this sample's message (a message of their own would be
    /// a lockstep plant's go-ahead).
    pub fn on_sensor_isolated(&mut self, clock_s: f64, sensors: &[String]) -> Vec<CognitiveEvent> {
        let mut out = CogOutput::default();
        let mut events = Vec::new();
        let input = Input::SensorIsolated {
            sensors: sensors.to_vec(),
        };
        self.feed(clock_s, &input, &mut out, &mut events);
        events
    }

    /// Time passes without a sample (a held lockstep clock): a training may time out.
    pub fn tick(&mut self, clock_s: f64) -> CogOutput {
        let mut out = CogOutput::default();
        self.notify(clock_s, &Input::Tick, &mut out);
        out
    }

    fn notify(&mut self, clock_s: f64, input: &Input, out: &mut CogOutput) {
        let mut events = Vec::new();
        self.feed(clock_s, input, out, &mut events);
        if !events.is_empty() {
            out.cognitive = Some(self.message(events));
        }
    }

    /// Feed the node; turn its events into bus events and its actions into requests.
    fn feed(
        &mut self,
        clock_s: f64,
        input: &Input,
        out: &mut CogOutput,
        events: &mut Vec<CognitiveEvent>,
    ) -> Option<Vec<TargetStatus>> {
        let step = match self.node.handle(clock_s, input) {
            Ok(s) => s,
            Err(e) => {
                self.warn(&format!("cognitive node: {e}"));
                return None;
            }
        };
        for e in &step.events {
            events.extend(self.bus_events(e));
            if let Some(EventDetail::Drift { fired }) = &e.detail {
                self.drift_targets
                    .extend(fired.iter().map(|t| t.target.clone()));
            }
        }
        for a in step.actions {
            match a {
                Action::RequestRetrain(plan) => {
                    let request_id = self.request_id(plan.id);
                    let data = match &plan.mode {
                        RetrainMode::OfflineDoe { states, v_o } => {
                            let mut end = v_o.clone();
                            for s in states {
                                if let Some(x) = end.get_mut(s.well.wrapping_sub(1)) {
                                    *x = s.v_o_end;
                                }
                            }
                            let d = &self.settings.doe;
                            RetrainData::OfflineDoe {
                                doe: DoeRequest {
                                    schema_version: DoeRequest::SCHEMA_VERSION,
                                    request_id: request_id.clone(),
                                    n_experiments: d.n_experiments,
                                    experiment_s: d.experiment_s,
                                    q_g_slpm: d.q_g_slpm,
                                    p_pump_bar: d.p_pump_bar,
                                    v_o_end: (end != *v_o).then_some(end),
                                    v_o: Some(v_o.clone()),
                                    // A retry asks for the data its first request did.
                                    seed: d.seed.wrapping_add(plan.retry_of.unwrap_or(plan.id)),
                                    noise: d.noise,
                                    chunk_samples: None,
                                    physics: Some(self.physics_toml.clone()),
                                    focus: self.doe_focus(),
                                },
                            }
                        }
                        RetrainMode::ProcessData { from_seq, to_seq } => {
                            let samples: Vec<Meas> = self
                                .history
                                .iter()
                                .filter(|m| (*from_seq..=*to_seq).contains(&m.seq))
                                .cloned()
                                .collect();
                            RetrainData::ProcessData {
                                from_seq: *from_seq,
                                to_seq: *to_seq,
                                recording: None,
                                samples: Some(samples),
                            }
                        }
                    };
                    out.retrain.push(RetrainRequest {
                        schema_version: RetrainRequest::SCHEMA_VERSION,
                        request_id,
                        run_id: self.run_id.clone(),
                        seq: plan.seq,
                        t_s: plan.t_s,
                        posterior_version: plan.parent_version.unwrap_or(self.version),
                        wells: plan.wells.iter().map(|&w| w as u32).collect(),
                        data,
                        init_version: plan.init_version,
                    });
                }
                Action::CancelRetrain { id, reason } => events.push(CognitiveEvent::Note {
                    text: format!(
                        "retrain request {} cancelled: {reason}",
                        self.request_id(id)
                    ),
                }),
                Action::SetIdentifierReference { well, v_o } => {
                    if let Some(id) = &mut self.ident
                        && let Err(e) = id.set_reference(well, v_o)
                    {
                        tracing::warn!("rebasing the estimator on well {well}: {e}");
                    }
                }
            }
        }
        Some(step.trackers)
    }

    fn bus_events(&self, e: &Event) -> Vec<CognitiveEvent> {
        let mut v = vec![CognitiveEvent::Transition {
            from: e.from.as_str().to_string(),
            to: e.to.as_str().to_string(),
            reason: e.reason.clone(),
        }];
        match &e.detail {
            Some(EventDetail::Drift { fired }) => v.push(CognitiveEvent::Drift {
                targets: fired.iter().map(|s| s.target.clone()).collect(),
            }),
            Some(EventDetail::Identified { estimates }) => {
                v.extend(estimates.iter().map(|w| CognitiveEvent::SourceIdentified {
                    well: w.well as u32,
                    variable: format!("well{}.v_o", w.well),
                    estimate: w.estimate,
                }))
            }
            Some(EventDetail::RetrainRequested { plan }) => {
                v.push(CognitiveEvent::RetrainRequested {
                    request_id: self.request_id(plan.id),
                })
            }
            Some(EventDetail::Swapped { version, .. }) => {
                v.push(CognitiveEvent::Swapped { version: *version })
            }
            Some(EventDetail::Failed { .. }) | None => {}
        }
        v
    }

    fn tracker(&self, s: &TargetStatus) -> Tracker {
        Tracker {
            name: s.target.clone(),
            outside: s.z as u32,
            horizon: self.settings.node.tracker.horizon_samples as u32,
            threshold: self.settings.node.tracker.sensitivity as u32,
            fired: s.fired,
        }
    }

    /// Bring a held message up to date (state and version after a held training).
    pub fn restamp(&self, msg: &mut Cognitive) {
        msg.state = self.node.state().as_str().to_string();
        msg.posterior_version = self.version;
    }

    fn message(&self, events: Vec<CognitiveEvent>) -> Cognitive {
        Cognitive {
            schema_version: Cognitive::SCHEMA_VERSION,
            run_id: self.run_id.clone(),
            seq: self.seq,
            t_s: self.t_s,
            posterior_version: self.version,
            state: self.node.state().as_str().to_string(),
            trackers: self.trackers.clone(),
            events,
            clock_held: false,
            isolated_sensors: Vec::new(),
        }
    }
}

impl Cognition {
    /// The focus of a retraining DoE: pump pressures around the measured one (the mean of the
    /// last minute of samples), within the design's bounds.
    fn doe_focus(&self) -> Option<DoeFocus> {
        let d = &self.settings.doe;
        let last: Vec<f64> = self
            .history
            .iter()
            .rev()
            .take(FOCUS_SAMPLES)
            .map(|m| m.p_pump_bar)
            .filter(|p| p.is_finite())
            .collect();
        if d.focus_share <= 0.0 || last.is_empty() {
            return None;
        }
        let p = last.iter().sum::<f64>() / last.len() as f64;
        let lo = (p - d.focus_p_pump_bar).max(d.p_pump_bar[0]);
        let hi = (p + d.focus_p_pump_bar).min(d.p_pump_bar[1]);
        (lo < hi).then_some(DoeFocus {
            p_pump_bar: [lo, hi],
            share: d.focus_share,
            p_pump_now_bar: Some(p),
        })
    }
}

/// Samples whose pump pressure sets a DoE's focus (a minute at 1 Hz).
const FOCUS_SAMPLES: usize = 60;
