//! Message types for every key (JSON on the wire), with their JSON Schemas.
//!
//! Rules that every type follows:
//! - `schema_version` first; a decoder rejects a message whose version differs from the
//!   type's [`BusMessage::SCHEMA_VERSION`] (bump it on any incompatible change).
//! - Engineering units in field names (`p_pump_bar`, `q_g_slpm`, `t_s`); variable names as in
//!   docs/CONTRACTS.md.
//! - Sample `seq = k` has `t_s = k * dt`; state and sensor values at `t_k`, inputs applied over
//!   `[t_k, t_{k+1})` (CONTRACTS.md, sample timing).
//! - Every number is finite: [`BusMessage::non_finite`] names the first field that is not, and
//!   both the encoder and the decoder refuse such messages.
//!
//! `schemas/*.json` are generated from these types (see `crate::schema`) and checked in.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize, de::DeserializeOwned};

/// A message type carried on one key.
pub trait BusMessage: Serialize + DeserializeOwned + JsonSchema + Send + Sync + 'static {
    /// Schema name in MCAP and in `schemas/<NAME>.json`.
    const NAME: &'static str;
    /// Version of this type's wire format.
    const SCHEMA_VERSION: u32;
    /// The key this type is published on, relative to `gaslift/<site>/`.
    const TOPIC: &'static str;
    /// The version carried by this message.
    fn schema_version(&self) -> u32;
    /// Path of the first non-finite number (`wells[1].q_l_lpm`), or `None`.
    fn non_finite(&self) -> Option<String>;
}

/// Collects the first non-finite field path.
#[derive(Debug, Default)]
struct FiniteCheck(Option<String>);

impl FiniteCheck {
    fn f(&mut self, path: impl FnOnce() -> String, v: f64) -> &mut Self {
        if self.0.is_none() && !v.is_finite() {
            self.0 = Some(path());
        }
        self
    }
    fn o(&mut self, path: impl FnOnce() -> String, v: Option<f64>) -> &mut Self {
        if let Some(v) = v {
            self.f(path, v);
        }
        self
    }
    fn v(&mut self, path: &str, vs: &[f64]) -> &mut Self {
        if self.0.is_none()
            && let Some(i) = vs.iter().position(|x| !x.is_finite())
        {
            self.0 = Some(format!("{path}[{i}]"));
        }
        self
    }
    fn done(&mut self) -> Option<String> {
        self.0.take()
    }
}

macro_rules! bus_message {
    ($t:ty, $name:literal, $version:literal, $topic:literal, |$s:ident, $c:ident| $body:block) => {
        impl BusMessage for $t {
            const NAME: &'static str = $name;
            const SCHEMA_VERSION: u32 = $version;
            const TOPIC: &'static str = $topic;
            fn schema_version(&self) -> u32 {
                self.schema_version
            }
            fn non_finite(&self) -> Option<String> {
                let $s = self;
                let mut $c = FiniteCheck::default();
                $body
                $c.done()
            }
        }
    };
}

// ---------------------------------------------------------------------------------------------
// plant/meas

/// One sample of the plant (`plant/meas`), published every sample with `seq` without gaps.
///
/// `wells` and `p_pump_bar` are what the rig's sensors read, and all that a real data source
/// publishes. `truth` is the virtual plant's ground truth (holdups, valve openings): optional,
/// typed apart, and for scoring only. Nothing that predicts, detects, identifies, retrains or
/// decides reads it: the twin drops it on arrival ([`Meas::into_sensors`]), and
/// `scripts/check_ground_truth.py` (run by the tests) fails if code on those paths names it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Meas {
    /// Wire format version, [`Meas::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Fresh id per plant start: a change tells a subscriber that the plant restarted and
    /// `seq` began again at 0.
    pub run_id: String,
    /// Sample number k, starting at 0 for each run, consecutive.
    pub seq: u64,
    /// Sample time k*dt [s] since the start of the run.
    pub t_s: f64,
    /// Pump outlet pressure PI104 [bar a].
    pub p_pump_bar: f64,
    /// One entry per well, in well order: the sensors.
    pub wells: Vec<WellMeas>,
    /// Ground truth of a virtual plant, for scoring only; absent from a real data source and
    /// from `plant --sensors-only`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<GroundTruth>,
    /// Data-quality flags of a recorded or live data source (absent when every reading is
    /// good; from the simulated plant only under a dropout fault, `missing`). A flagged
    /// reading is not a measurement: the twin does not score it against its band (see
    /// [`Meas::is_flagged`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quality: Option<Quality>,
}

/// Data-quality flags of one sample (`Meas::quality`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Quality {
    /// One entry per flagged reading.
    pub flags: Vec<QualityFlag>,
}

/// One flagged reading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct QualityFlag {
    /// The reading, by its CONTRACTS.md name (`p_pump_bar`, `well2.q_l_lpm`), or `t_s` for a
    /// gap in the record's time.
    pub signal: String,
    /// What is wrong with it.
    pub kind: QualityKind,
}

/// What is wrong with a flagged reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum QualityKind {
    /// No value in the record (empty cell, NaN): the last good value is held in its place.
    Missing,
    /// Outside the tag's plausible range: the last good value is held in its place.
    OutOfRange,
    /// The same value for more samples than the tag map allows: a stuck sensor or a frozen
    /// historian value (the value is published as read).
    Frozen,
    /// The time since the previous sample exceeds 1.5 sampling intervals (`signal` = `t_s`):
    /// the lagged inputs of this sample are older than the model assumes.
    Gap,
    /// The live source's server called the reading bad (an OPC UA Bad status, or a value
    /// that is not a number): the last good value is held in its place.
    Bad,
    /// The live source's server called the reading uncertain (an OPC UA Uncertain status):
    /// published as read, but not a measurement to score.
    Uncertain,
    /// No fresh reading of this tag for longer than the source allows while others kept
    /// coming: the last good value is held in its place.
    Stale,
}

/// The sensor readings of one well in a [`Meas`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct WellMeas {
    /// Well number, 1-based (`well1` in variable names).
    pub well: u32,
    /// Gas-lift injection FI10(3+i) [sL/min].
    pub q_g_slpm: f64,
    /// Liquid flow FI10i (reservoir inflow) [L/min].
    pub q_l_lpm: f64,
    /// Riser-head pressure PI10i [bar a].
    pub p_rh_bar: f64,
}

/// What only a virtual plant knows (`Meas::truth`): for scoring code, never for the twin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GroundTruth {
    /// One entry per well, in well order.
    pub wells: Vec<WellTruth>,
}

/// Ground truth of one well.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct WellTruth {
    /// Well number, 1-based.
    pub well: u32,
    /// Gas holdup, a virtual-plant state [kg].
    pub m_g_kg: f64,
    /// Liquid holdup, a virtual-plant state [kg].
    pub m_l_kg: f64,
    /// Reservoir valve opening [1] applied over `[t_k, t_k+1)`: the unmeasured disturbance.
    pub v_o: f64,
}

bus_message!(Meas, "gaslift.Meas", 2, "plant/meas", |s, c| {
    c.f(|| "t_s".into(), s.t_s)
        .f(|| "p_pump_bar".into(), s.p_pump_bar);
    for (i, w) in s.wells.iter().enumerate() {
        c.f(|| format!("wells[{i}].q_g_slpm"), w.q_g_slpm)
            .f(|| format!("wells[{i}].q_l_lpm"), w.q_l_lpm)
            .f(|| format!("wells[{i}].p_rh_bar"), w.p_rh_bar);
    }
    for (i, w) in s.truth.iter().flat_map(|t| t.wells.iter()).enumerate() {
        c.f(|| format!("truth.wells[{i}].m_g_kg"), w.m_g_kg)
            .f(|| format!("truth.wells[{i}].m_l_kg"), w.m_l_kg)
            .f(|| format!("truth.wells[{i}].v_o"), w.v_o);
    }
});

/// Splits a CONTRACTS.md name `well{i}.{var}` into (i, var).
fn well_name(name: &str) -> Option<(u32, &str)> {
    let (well, var) = name.strip_prefix("well")?.split_once('.')?;
    Some((well.parse().ok()?, var))
}

impl Meas {
    /// The value of a measured variable by its CONTRACTS.md name: `t_s`, `p_pump_bar`, or
    /// `well{i}.{q_g_slpm|q_l_lpm|p_rh_bar}`. `None` for an unknown name, a well that is not
    /// in this message, or a ground-truth variable (those are [`GroundTruth::value`]'s).
    pub fn value(&self, name: &str) -> Option<f64> {
        match name {
            "t_s" => return Some(self.t_s),
            "p_pump_bar" => return Some(self.p_pump_bar),
            _ => {}
        }
        let (well, var) = well_name(name)?;
        let w = self.wells.iter().find(|w| w.well == well)?;
        match var {
            "q_g_slpm" => Some(w.q_g_slpm),
            "q_l_lpm" => Some(w.q_l_lpm),
            "p_rh_bar" => Some(w.p_rh_bar),
            _ => None,
        }
    }

    /// The reading of a sensor by its CONTRACTS.md name (`p_pump_bar`,
    /// `well{i}.{q_g_slpm|q_l_lpm|p_rh_bar}`), to overwrite; `None` as for [`Meas::value`]
    /// (and for `t_s`, which is not a reading).
    pub fn sensor_mut(&mut self, name: &str) -> Option<&mut f64> {
        if name == "p_pump_bar" {
            return Some(&mut self.p_pump_bar);
        }
        let (well, var) = well_name(name)?;
        let w = self.wells.iter_mut().find(|w| w.well == well)?;
        match var {
            "q_g_slpm" => Some(&mut w.q_g_slpm),
            "q_l_lpm" => Some(&mut w.q_l_lpm),
            "p_rh_bar" => Some(&mut w.p_rh_bar),
            _ => None,
        }
    }

    /// The per-well variable names [`Meas::value`] knows (the sensors), without the
    /// `well{i}.` prefix.
    pub const WELL_VARS: [&'static str; 3] = ["q_g_slpm", "q_l_lpm", "p_rh_bar"];

    /// Whether `name` is a sensor variable of this message type (whatever the well number):
    /// what a twin may take as a regressor or a target.
    pub fn is_sensor_var(name: &str) -> bool {
        matches!(name, "t_s" | "p_pump_bar")
            || well_name(name).is_some_and(|(_, v)| Self::WELL_VARS.contains(&v))
    }

    /// Whether the reading `name` is flagged missing, out of range, bad, stale (the value in
    /// `wells` is then the last good one, held) or uncertain on this sample: not a
    /// measurement to score.
    pub fn is_flagged(&self, name: &str) -> bool {
        self.quality.as_ref().is_some_and(|q| {
            q.flags.iter().any(|f| {
                f.signal == name
                    && matches!(
                        f.kind,
                        QualityKind::Missing
                            | QualityKind::OutOfRange
                            | QualityKind::Bad
                            | QualityKind::Uncertain
                            | QualityKind::Stale
                    )
            })
        })
    }

    /// Whether the source flagged a gap in time before this sample (`t_s` flagged `gap`):
    /// the readings before it are older than the sampling interval says.
    pub fn has_gap(&self) -> bool {
        self.quality.as_ref().is_some_and(|q| {
            q.flags
                .iter()
                .any(|f| f.signal == "t_s" && f.kind == QualityKind::Gap)
        })
    }

    /// The sample as a real data source would publish it: the ground truth dropped.
    pub fn into_sensors(mut self) -> Self {
        self.truth = None;
        self
    }
}

impl GroundTruth {
    /// A ground-truth variable by its CONTRACTS.md name `well{i}.{m_g_kg|m_l_kg|v_o}`.
    pub fn value(&self, name: &str) -> Option<f64> {
        let (well, var) = well_name(name)?;
        let w = self.wells.iter().find(|w| w.well == well)?;
        match var {
            "m_g_kg" => Some(w.m_g_kg),
            "m_l_kg" => Some(w.m_l_kg),
            "v_o" => Some(w.v_o),
            _ => None,
        }
    }

    /// The per-well names [`GroundTruth::value`] knows.
    pub const WELL_VARS: [&'static str; 3] = ["m_g_kg", "m_l_kg", "v_o"];
}

// ---------------------------------------------------------------------------------------------
// plant/cmd and plant/status

/// A command to the plant (`plant/cmd`). The plant validates it and answers on
/// `plant/status` with [`PlantEvent::CmdAccepted`] or [`PlantEvent::CmdRejected`] carrying `id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlantCmd {
    /// Wire format version, [`PlantCmd::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Caller's id, echoed in the result.
    pub id: String,
    /// What to do, from the next sample on.
    pub action: CmdAction,
}

/// Setpoints and disturbance injections, applied from the next sample on as a new event in
/// the scenario's schedule for that input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CmdAction {
    /// Gas-lift injection setpoint of one well [sL/min].
    GasLift {
        /// Well number, 1-based.
        well: u32,
        /// Setpoint [sL/min].
        q_g_slpm: f64,
    },
    /// Pump outlet pressure [bar a].
    PumpPressure {
        /// Setpoint [bar a].
        p_pump_bar: f64,
    },
    /// Disturbance: step the reservoir valve of one well to a new opening.
    Valve {
        /// Well number, 1-based.
        well: u32,
        /// New opening [1].
        v_o: f64,
    },
    /// Disturbance: ramp the reservoir valve linearly from its current opening.
    ValveRamp {
        /// Well number, 1-based.
        well: u32,
        /// Final opening [1].
        v_o: f64,
        /// Ramp duration [s].
        duration_s: f64,
    },
    /// Disturbance: degrade the reservoir valve exponentially towards an opening
    /// (continuous degradation, as in scenario 3).
    ValveExp {
        /// Well number, 1-based.
        well: u32,
        /// Asymptotic opening [1].
        v_o: f64,
        /// Time constant [s].
        tau_s: f64,
    },
}

bus_message!(PlantCmd, "gaslift.PlantCmd", 1, "plant/cmd", |s, c| {
    match &s.action {
        CmdAction::GasLift { q_g_slpm, .. } => {
            c.f(|| "action.q_g_slpm".into(), *q_g_slpm);
        }
        CmdAction::PumpPressure { p_pump_bar } => {
            c.f(|| "action.p_pump_bar".into(), *p_pump_bar);
        }
        CmdAction::Valve { v_o, .. } => {
            c.f(|| "action.v_o".into(), *v_o);
        }
        CmdAction::ValveRamp {
            v_o, duration_s, ..
        } => {
            c.f(|| "action.v_o".into(), *v_o)
                .f(|| "action.duration_s".into(), *duration_s);
        }
        CmdAction::ValveExp { v_o, tau_s, .. } => {
            c.f(|| "action.v_o".into(), *v_o)
                .f(|| "action.tau_s".into(), *tau_s);
        }
    }
});

/// An operator's answer to a move that waits for approval (`plant/approval`): a live source in
/// `confirm` mode announces each move as [`PlantEvent::CmdPending`] and writes it only when an
/// approval with its id arrives before it expires. Only the `approver` role may put this key
/// (docs/SECURITY.md), so the optimiser cannot approve its own moves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlantApproval {
    /// Wire format version, [`PlantApproval::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// The pending command's id (as in [`PlantCmd::id`]).
    pub id: String,
    /// `true` writes the move; `false` refuses it.
    pub approve: bool,
    /// Who answered, for the log (a name, free text).
    pub by: String,
}

bus_message!(
    PlantApproval,
    "gaslift.PlantApproval",
    1,
    "plant/approval",
    |_s, _c| {}
);

/// Plant status (`plant/status`): lifecycle, command results and a periodic heartbeat.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlantStatus {
    /// Wire format version, [`PlantStatus::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// The run this status belongs to (as in [`Meas::run_id`]).
    pub run_id: String,
    /// Last sample published (0 before the first).
    pub seq: u64,
    /// Its time [s].
    pub t_s: f64,
    /// What happened.
    pub event: PlantEvent,
    /// Messages received per key, with what was dropped and why.
    pub counters: Vec<KeyCounters>,
}

/// What a [`PlantStatus`] reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PlantEvent {
    /// The plant started a run.
    Started {
        /// Scenario file or name.
        scenario: String,
        /// Sample period [s].
        dt_s: f64,
        /// Samples per wall second (`null` for as fast as possible).
        speed: Option<f64>,
    },
    /// Periodic heartbeat (about once a wall second).
    Heartbeat {
        /// Samples published so far in this run.
        samples_published: u64,
        /// Simulated seconds per wall second over the last interval.
        sim_rate: f64,
        /// The run's scenario, as in `started` (repeated so that a late joiner knows it;
        /// absent from plants older than this field).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        scenario: Option<String>,
    },
    /// A command was valid and is applied from the next sample.
    CmdAccepted {
        /// The command's id.
        id: String,
    },
    /// A command waits for an operator's approval on `plant/approval` (a live source in
    /// `confirm` mode): nothing is written until then. Announced when it arrives and again
    /// every few seconds until it is answered, so a late joiner sees it too; it ends as
    /// [`PlantEvent::CmdAccepted`] (approved and written) or [`PlantEvent::CmdRejected`]
    /// (refused, expired, superseded by a newer move of the same setpoint, or a failed write).
    CmdPending {
        /// The command's id, to approve by.
        id: String,
        /// The setpoint it moves, by its CONTRACTS.md name (`well1.q_g_slpm`, `p_pump_bar`).
        setpoint: String,
        /// The value it asks for, in the unit its name says.
        value: f64,
        /// Seconds left before it expires unwritten.
        expires_in_s: f64,
    },
    /// A command was refused; nothing changed.
    CmdRejected {
        /// The command's id (empty if the command could not be decoded).
        id: String,
        /// Why, naming the field.
        reason: String,
        /// The command was let through but its write to a live plant failed (the server
        /// refused it, or the value did not read back): the optimiser holds on it. Absent
        /// (false) for a command refused before anything was written.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        write_failed: bool,
    },
    /// The run ended (duration reached or shutdown requested).
    Stopped {
        /// Samples published in this run.
        samples_published: u64,
    },
    /// The simulation failed and the plant stops.
    Failed {
        /// The error chain.
        reason: String,
    },
}

bus_message!(
    PlantStatus,
    "gaslift.PlantStatus",
    1,
    "plant/status",
    |s, c| {
        c.f(|| "t_s".into(), s.t_s);
        match &s.event {
            PlantEvent::Started { dt_s, speed, .. } => {
                c.f(|| "event.dt_s".into(), *dt_s)
                    .o(|| "event.speed".into(), *speed);
            }
            PlantEvent::Heartbeat { sim_rate, .. } => {
                c.f(|| "event.sim_rate".into(), *sim_rate);
            }
            PlantEvent::CmdPending {
                value,
                expires_in_s,
                ..
            } => {
                c.f(|| "event.value".into(), *value)
                    .f(|| "event.expires_in_s".into(), *expires_in_s);
            }
            _ => {}
        }
    }
);

/// Decoder counters of one key (see `crate::codec::Decoder`).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct KeyCounters {
    /// The key expression.
    pub key: String,
    /// Payloads received.
    pub received: u64,
    /// Decoded and passed on.
    pub decoded: u64,
    /// Not JSON, or not UTF-8.
    pub malformed: u64,
    /// `schema_version` other than the expected one.
    pub schema_mismatch: u64,
    /// A required field absent (including `schema_version`).
    pub missing_field: u64,
    /// A number that is not finite (null, out of range).
    pub non_finite: u64,
    /// Valid JSON of the wrong shape: wrong type, unknown field, unknown variant.
    pub invalid: u64,
}

impl KeyCounters {
    /// Payloads dropped for any reason.
    pub fn dropped(&self) -> u64 {
        self.malformed + self.schema_mismatch + self.missing_field + self.non_finite + self.invalid
    }
}

// ---------------------------------------------------------------------------------------------
// DoE requests (inside a twin/retrain request)

/// A DoE request (a [`RetrainRequest`]'s `data.doe`): a Latin-hypercube design of
/// piecewise-constant inputs that the trainer simulates on the physics file the request names,
/// at a given disturbance state. Nothing on the bus answers one with the scenario's true plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DoeRequest {
    /// Wire format version, [`DoeRequest::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Caller's id, echoed in every reply chunk.
    pub request_id: String,
    /// Number of experiments (the paper: 4000).
    pub n_experiments: u32,
    /// Duration of each experiment [s] (the paper: 100).
    pub experiment_s: f64,
    /// Gas-lift injection bounds [sL/min], `[low, high]`, all wells.
    pub q_g_slpm: [f64; 2],
    /// Pump pressure bounds [bar a], `[low, high]`.
    pub p_pump_bar: [f64; 2],
    /// Valve openings per well [1] held during the design: the identified disturbance state
    /// (the estimator's openings). `null` is refused by the trainer: it knows no plant's
    /// openings but the ones a request names.
    pub v_o: Option<Vec<f64>>,
    /// Openings per well at the end of a continuing degradation: when given, each
    /// experiment's openings are drawn between `v_o` and `v_o_end` (a DoE "along the slope",
    /// scenario 3); `null` holds `v_o`.
    #[serde(default)]
    pub v_o_end: Option<Vec<f64>>,
    /// Seed of the design and of the sensor noise.
    pub seed: u64,
    /// Sensor noise on (the default) or off.
    #[serde(default = "default_true")]
    pub noise: bool,
    /// Unused: the chunk size of the plant's former `plant/doe` service, kept so that the
    /// requests of older twins still parse. The trainer simulates the design in one piece.
    #[serde(default)]
    pub chunk_samples: Option<u32>,
    /// The physics file (`plant_sim::PhysicsFile` TOML text, docs/CALIBRATION.md) the design
    /// runs on: the parameters and sensor noise the requester believes. `null`: the trainer's
    /// nominal rig.
    #[serde(default)]
    pub physics: Option<String>,
    /// A share of the experiments drawn at pump pressures around the operating point (their
    /// own Latin hypercube) instead of over `p_pump_bar`: what the optimiser reads of a
    /// retrained posterior is its steady state where the plant runs. `null`: none.
    #[serde(default)]
    pub focus: Option<DoeFocus>,
}

/// The focused part of a DoE ([`DoeRequest::focus`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DoeFocus {
    /// Pump pressure bounds of the focused experiments [bar a], `[low, high]`.
    pub p_pump_bar: [f64; 2],
    /// Share of the experiments in the focus [0, 1].
    pub share: f64,
    /// The measured pump pressure the focus is drawn around [bar a] (the bounds are clipped to
    /// the design's, so they do not give it back): where the trainer's hold experiments sit.
    /// `null`: the middle of `p_pump_bar`.
    #[serde(default)]
    pub p_pump_now_bar: Option<f64>,
}

fn default_true() -> bool {
    true
}

// No key of its own: a DoE request travels in a RetrainRequest on twin/retrain.
bus_message!(
    DoeRequest,
    "gaslift.DoeRequest",
    1,
    "twin/retrain",
    |s, c| {
        c.v("q_g_slpm", &s.q_g_slpm)
            .v("p_pump_bar", &s.p_pump_bar)
            .f(|| "experiment_s".into(), s.experiment_s);
        if let Some(v) = &s.v_o {
            c.v("v_o", v);
        }
        if let Some(v) = &s.v_o_end {
            c.v("v_o_end", v);
        }
        if let Some(f) = &s.focus {
            c.v("focus.p_pump_bar", &f.p_pump_bar)
                .f(|| "focus.share".into(), f.share)
                .o(|| "focus.p_pump_now_bar".into(), f.p_pump_now_bar);
        }
    }
);

// ---------------------------------------------------------------------------------------------
// twin/pred and twin/forecast

/// The twin's one-step-ahead prediction of one sample (`twin/pred`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Pred {
    /// Wire format version, [`Pred::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// The plant run the prediction belongs to ([`Meas::run_id`]).
    pub run_id: String,
    /// The sample predicted ([`Meas::seq`]).
    pub seq: u64,
    /// Its time [s].
    pub t_s: f64,
    /// Posterior version in force when this prediction was computed.
    pub posterior_version: u64,
    /// True on the first prediction after missing samples or a plant restart (the regressors
    /// were refilled, so the history behind this prediction is new).
    pub gap: bool,
    /// One entry per predicted variable.
    pub targets: Vec<TargetPred>,
}

/// Prediction of one target variable, in the target's unit (named by `name`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetPred {
    /// Variable name (CONTRACTS.md), e.g. `well1.m_g_kg`.
    pub name: String,
    /// Ensemble mean.
    pub mean: f64,
    /// Lower edge of the predictive band (ensemble band minus the noise term).
    pub lower: f64,
    /// Upper edge of the predictive band.
    pub upper: f64,
    /// The measured value at this sample, when the measurement carries it.
    pub measured: Option<f64>,
    /// Whether `measured` lies in `[lower, upper]` (`null` without a measurement).
    pub inside: Option<bool>,
    /// Prediction of the frozen initial posterior-mean network (the paper's "traditional
    /// model"), for comparison.
    pub frozen_mean: Option<f64>,
}

bus_message!(Pred, "gaslift.Pred", 1, "twin/pred", |s, c| {
    c.f(|| "t_s".into(), s.t_s);
    for (i, t) in s.targets.iter().enumerate() {
        c.f(|| format!("targets[{i}].mean"), t.mean)
            .f(|| format!("targets[{i}].lower"), t.lower)
            .f(|| format!("targets[{i}].upper"), t.upper)
            .o(|| format!("targets[{i}].measured"), t.measured)
            .o(|| format!("targets[{i}].frozen_mean"), t.frozen_mean);
    }
});

/// A free-run forecast from one sample over a horizon with inputs held (`twin/forecast`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Forecast {
    /// Wire format version, [`Forecast::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Plant run ([`Meas::run_id`]).
    pub run_id: String,
    /// The sample the forecast starts from; step j predicts sample `seq + 1 + j`.
    pub seq: u64,
    /// Its time [s].
    pub t_s: f64,
    /// Sample period [s].
    pub dt_s: f64,
    /// Posterior version used.
    pub posterior_version: u64,
    /// One entry per target.
    pub targets: Vec<TargetForecast>,
}

/// Free-run trajectory of one target: arrays of the horizon's length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetForecast {
    /// Variable name (CONTRACTS.md).
    pub name: String,
    /// Ensemble mean per step.
    pub mean: Vec<f64>,
    /// Lower band edge per step.
    pub lower: Vec<f64>,
    /// Upper band edge per step.
    pub upper: Vec<f64>,
}

bus_message!(Forecast, "gaslift.Forecast", 1, "twin/forecast", |s, c| {
    c.f(|| "t_s".into(), s.t_s).f(|| "dt_s".into(), s.dt_s);
    for (i, t) in s.targets.iter().enumerate() {
        c.v(&format!("targets[{i}].mean"), &t.mean)
            .v(&format!("targets[{i}].lower"), &t.lower)
            .v(&format!("targets[{i}].upper"), &t.upper);
    }
});

// ---------------------------------------------------------------------------------------------
// twin/cognitive and twin/retrain

/// Cognitive tracker and node (`twin/cognitive`): published every sample, or on events only,
/// as the twin chooses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Cognitive {
    /// Wire format version, [`Cognitive::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Plant run ([`Meas::run_id`]).
    pub run_id: String,
    /// Sample ([`Meas::seq`]).
    pub seq: u64,
    /// Its time [s].
    pub t_s: f64,
    /// Posterior version serving.
    pub posterior_version: u64,
    /// Node state, e.g. `monitoring`, `collecting`, `awaiting_posterior`, `refractory`
    /// (the cognitive crate owns the state machine; this is its name).
    pub state: String,
    /// Tracker per target.
    pub trackers: Vec<Tracker>,
    /// Events at this sample (often empty).
    pub events: Vec<CognitiveEvent>,
    /// The twin is holding a lockstep clock while it trains: this message reports events and
    /// is not the go-ahead for the next sample (which follows, without it, after the swap).
    #[serde(default)]
    pub clock_held: bool,
    /// Sensors the twin's model-free sensor check holds faulty (CONTRACTS.md names): not
    /// scored, not learnt from, their readings replaced by the twin's estimate until they
    /// clear. A consumer that decides on readings (the optimiser) leaves them out too.
    #[serde(default)]
    pub isolated_sensors: Vec<String>,
}

/// The Heaviside count of one target over the moving horizon.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Tracker {
    /// Variable name (CONTRACTS.md).
    pub name: String,
    /// Z_k: samples in `[k-MH, k]` whose measurement was outside the band.
    pub outside: u32,
    /// MH, the horizon [samples].
    pub horizon: u32,
    /// The sensitivity threshold Z_k is compared with.
    pub threshold: u32,
    /// Whether the tracker fires (Z_k > threshold).
    pub fired: bool,
}

/// Something the cognitive node did or saw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CognitiveEvent {
    /// Trackers fired for these targets.
    Drift {
        /// Target names.
        targets: Vec<String>,
    },
    /// The drift source was identified.
    SourceIdentified {
        /// Well number, 1-based.
        well: u32,
        /// Which input drifted (CONTRACTS.md name, e.g. `well1.v_o`).
        variable: String,
        /// Its estimated value.
        estimate: f64,
    },
    /// Online learning was requested ([`RetrainRequest::request_id`]).
    RetrainRequested {
        /// The request's id.
        request_id: String,
    },
    /// A new posterior is serving.
    Swapped {
        /// Its version.
        version: u64,
    },
    /// A pushed posterior was refused.
    Rejected {
        /// The version it claimed (0 if unreadable).
        version: u64,
        /// Why.
        reason: String,
    },
    /// A transition of the node's state machine, with its reason.
    Transition {
        /// State left.
        from: String,
        /// State entered (the same as `from` for a notification the node took note of).
        to: String,
        /// Why.
        reason: String,
    },
    /// A sensor failed the model-free sensor check (frozen, noise, spikes, dropout): it is
    /// a fault of the instrument, not of the process; the sensor is isolated and no process
    /// model is retrained for it.
    SensorFault {
        /// The sensor (CONTRACTS.md name, e.g. `well2.q_l_lpm`).
        sensor: String,
        /// Which check: `frozen`, `noise`, `spikes` or `dropout`.
        check: String,
        /// The figure that tripped it, in words.
        detail: String,
    },
    /// An isolated sensor has read healthily long enough to be trusted again.
    SensorCleared {
        /// The sensor.
        sensor: String,
    },
    /// Anything else, as text.
    Note {
        /// Free text.
        text: String,
    },
}

bus_message!(
    Cognitive,
    "gaslift.Cognitive",
    3,
    "twin/cognitive",
    |s, c| {
        c.f(|| "t_s".into(), s.t_s);
        for (i, e) in s.events.iter().enumerate() {
            if let CognitiveEvent::SourceIdentified { estimate, .. } = e {
                c.f(|| format!("events[{i}].estimate"), *estimate);
            }
        }
    }
);

/// A request for online learning (`twin/retrain`), answered by a posterior push.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RetrainRequest {
    /// Wire format version, [`RetrainRequest::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Unique id of this request.
    pub request_id: String,
    /// Plant run ([`Meas::run_id`]).
    pub run_id: String,
    /// Sample at which it was made.
    pub seq: u64,
    /// Its time [s].
    pub t_s: f64,
    /// Posterior version serving (the trainer starts from it: transfer learning).
    pub posterior_version: u64,
    /// Wells whose networks should be retrained, 1-based.
    pub wells: Vec<u32>,
    /// Where the training data comes from.
    pub data: RetrainData,
    /// Start the retrained wells' networks from this posterior version's instead of the
    /// serving one's (a retraining at a settled state after one along a degradation, whose
    /// networks are a blend of the openings it spanned); the trainer falls back to the
    /// serving networks, and says so, when it does not hold that version. Absent: the serving
    /// ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_version: Option<u64>,
}

/// Training data of a [`RetrainRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum RetrainData {
    /// DoE data at an identified state (scenarios 1 and 3), which the trainer simulates on the
    /// request's physics file.
    OfflineDoe {
        /// The DoE query to run.
        doe: DoeRequest,
    },
    /// Use collected process data (scenario 2): samples `from_seq..=to_seq` of `run_id`, from
    /// a recording or inline.
    ProcessData {
        /// First sample.
        from_seq: u64,
        /// Last sample.
        to_seq: u64,
        /// An MCAP recording holding them, if any.
        recording: Option<String>,
        /// The samples themselves, if sent inline.
        samples: Option<Vec<Meas>>,
    },
}

bus_message!(
    RetrainRequest,
    "gaslift.RetrainRequest",
    1,
    "twin/retrain",
    |s, c| {
        c.f(|| "t_s".into(), s.t_s);
        match &s.data {
            RetrainData::OfflineDoe { doe } => {
                if let Some(p) = doe.non_finite() {
                    c.0 = Some(format!("data.doe.{p}"));
                }
            }
            RetrainData::ProcessData { samples, .. } => {
                for (i, m) in samples.iter().flatten().enumerate() {
                    if c.0.is_none()
                        && let Some(p) = m.non_finite()
                    {
                        c.0 = Some(format!("data.samples[{i}].{p}"));
                    }
                }
            }
        }
    }
);

/// What the online-learning service (`python -m offline_train serve`) is doing
/// (`trainer/status`): alive, working on a request, done, or failed with the reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TrainerStatus {
    /// Wire format version, [`TrainerStatus::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// The trainer instance.
    pub trainer_id: String,
    /// The [`RetrainRequest::request_id`] this is about (`null` for `ready`).
    pub request_id: Option<String>,
    pub state: TrainerState,
    /// Free text: the stage, or the reason of a failure.
    #[serde(default)]
    pub detail: String,
    /// The accepted posterior version (`pushed`).
    #[serde(default)]
    pub version: Option<u64>,
    /// Wall time from taking the request to this message [s].
    #[serde(default)]
    pub wall_s: Option<f64>,
    /// Work done on the request so far (`progress`): stages, epochs and sampler iterations
    /// counted together. A count that grows tells a slow trainer from a stuck one.
    #[serde(default)]
    pub steps: Option<u64>,
}

/// States of a [`TrainerStatus`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum TrainerState {
    /// Idle and subscribed (repeated while idle).
    Ready,
    /// Took the request and is training.
    Accepted,
    /// Still training the request: a heartbeat every `[service] heartbeat_s`, with the stage in
    /// `detail` and the work done so far in `steps`.
    Progress,
    /// The twin accepted the new posterior.
    Pushed,
    /// Gave up on the request (`detail` says why, including a rejection by the twin).
    Failed,
}

bus_message!(
    TrainerStatus,
    "gaslift.TrainerStatus",
    2,
    "trainer/status",
    |s, c| {
        c.o(|| "wall_s".into(), s.wall_s);
    }
);

// ---------------------------------------------------------------------------------------------
// twin/posterior (queryable reply) and twin/status

/// The twin's answer to a posterior push (`twin/posterior` query reply).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PosteriorReply {
    /// Wire format version, [`PosteriorReply::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Accepted or rejected.
    pub outcome: PushOutcome,
}

/// Outcome of a posterior push.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "status", rename_all = "snake_case", deny_unknown_fields)]
pub enum PushOutcome {
    /// Validated and now serving.
    Accepted {
        /// The version now serving.
        version: u64,
    },
    /// Refused; the previous posterior keeps serving.
    Rejected {
        /// Why, naming the tensor or field.
        reason: String,
    },
}

bus_message!(
    PosteriorReply,
    "gaslift.PosteriorReply",
    1,
    "twin/posterior",
    |_s, _c| {}
);

/// Twin status (`twin/status`), about once a wall second.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TwinStatus {
    /// Wire format version, [`TwinStatus::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Fresh id per twin start.
    pub twin_run_id: String,
    /// Plant run being followed (empty before the first sample).
    pub plant_run_id: String,
    /// Last sample seen.
    pub seq: u64,
    /// Posterior version serving.
    pub posterior_version: u64,
    /// Ensemble size K serving.
    pub ensemble_size: u32,
    /// Samples received.
    pub samples_in: u64,
    /// Predictions published.
    pub preds_out: u64,
    /// Gaps seen (missing samples or plant restarts).
    pub gaps: u64,
    /// Posterior pushes accepted.
    pub pushes_accepted: u64,
    /// Posterior pushes rejected.
    pub pushes_rejected: u64,
    /// Time from receiving a sample to publishing its prediction.
    pub step_latency: LatencyStats,
    /// Decoder counters per key.
    pub counters: Vec<KeyCounters>,
    /// What the posterior in force is and where it came from, repeated in every status so
    /// that a late joiner (a dashboard started after the last swap) knows its provenance.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub posterior: Option<PosteriorSummary>,
}

/// The posterior in force, as [`TwinStatus`] repeats it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PosteriorSummary {
    /// Element type of the file (`F32`, `F64`).
    pub dtype: String,
    /// Target variables predicted.
    pub targets: Vec<String>,
    /// The spec's free-form `provenance` (training data, sampler, seed, diagnostics,
    /// `retrain_request_id`), untouched.
    pub provenance: serde_json::Value,
    /// How the twin trusted it: "signed by key …", or "UNSIGNED: …" for a model file let in
    /// with `--unsigned-model`.
    pub signature: String,
}

// ---------------------------------------------------------------------------------------------
// twin/decision

/// One gas-allocation decision of the optimiser (`twin/decision`), every decision period.
///
/// The objective is the rig's weighted liquid production, sum of w_i Q_l,i [weight x L/min];
/// its band is over the posterior's members' steady states at the setpoints in force.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Decision {
    /// Wire format version, [`Decision::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// The plant run the decision belongs to ([`Meas::run_id`]).
    pub run_id: String,
    /// The sample it was taken at; the setpoints apply from the next sample on.
    pub seq: u64,
    /// Its time [s].
    pub t_s: f64,
    /// Posterior version the decision was computed with.
    pub posterior_version: u64,
    /// Members used (converged steady states) of the posterior's K.
    pub members: u32,
    /// `moved` (new setpoints) or `held` (the last ones kept).
    pub action: DecisionAction,
    /// Why it moved or held, for people.
    pub reason: String,
    /// The twin's cognitive node state when the decision was taken.
    pub node_state: String,
    /// Gas-lift setpoints in force after this decision [sL/min], wells 1..3.
    pub q_g_slpm: Vec<f64>,
    /// The risk-averse optimum found this period [sL/min] (`null` when none was computed).
    pub optimum_q_g_slpm: Option<Vec<f64>>,
    /// Expected objective at the setpoints in force (`null` before any response curves).
    pub expected: Option<ObjectiveBand>,
    /// Expected objective at the optimum found.
    pub optimum_expected: Option<ObjectiveBand>,
    /// Objective from the latest measured Q_l (noisy), for comparison.
    pub measured_objective: Option<f64>,
    /// Constraints active at the setpoints in force: `gas_limit`, `q_g_min.well2`,
    /// `q_g_max.well1`, `move_limit.well3`.
    pub active_constraints: Vec<String>,
    /// Whether the setpoints were sent on `plant/cmd`.
    pub sent: bool,
    /// Wall time of this decision's solve [ms] (the optimiser only).
    pub solve_ms: f64,
    /// Wall time spent on the members' steady-state curves this period [ms] (0 when cached).
    pub curves_ms: f64,
    /// Wells (1-based) whose response curves were centred on the posterior's steady
    /// reference (the trainer's plant model at the state a retraining identified); the
    /// others' are the members' own.
    #[serde(default)]
    pub referenced_wells: Vec<u32>,
}

/// Moved or held.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum DecisionAction {
    /// New setpoints.
    Moved,
    /// The last setpoints kept.
    Held,
}

/// The objective over the members [weight x L/min].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObjectiveBand {
    /// Members' mean.
    pub mean: f64,
    /// Members' standard deviation.
    pub std: f64,
    /// Lowest member.
    pub lower: f64,
    /// Highest member.
    pub upper: f64,
    /// The risk-averse value the optimiser maximises (mean - lambda std, or the CVaR).
    pub risk_adjusted: f64,
}

bus_message!(Decision, "gaslift.Decision", 1, "twin/decision", |s, c| {
    c.f(|| "t_s".into(), s.t_s)
        .v("q_g_slpm", &s.q_g_slpm)
        .o(|| "measured_objective".into(), s.measured_objective)
        .f(|| "solve_ms".into(), s.solve_ms)
        .f(|| "curves_ms".into(), s.curves_ms);
    if let Some(o) = &s.optimum_q_g_slpm {
        c.v("optimum_q_g_slpm", o);
    }
    for (name, b) in [
        ("expected", s.expected.as_ref()),
        ("optimum_expected", s.optimum_expected.as_ref()),
    ] {
        if let Some(b) = b {
            c.f(|| format!("{name}.mean"), b.mean)
                .f(|| format!("{name}.std"), b.std)
                .f(|| format!("{name}.lower"), b.lower)
                .f(|| format!("{name}.upper"), b.upper)
                .f(|| format!("{name}.risk_adjusted"), b.risk_adjusted);
        }
    }
});

/// Summary of a latency distribution [microseconds].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LatencyStats {
    /// Observations in the window.
    pub count: u64,
    /// Mean [us].
    pub mean_us: f64,
    /// Median [us].
    pub p50_us: f64,
    /// 99th percentile [us].
    pub p99_us: f64,
    /// Maximum [us].
    pub max_us: f64,
}

impl LatencyStats {
    /// Statistics of `samples_us` (any order; sorted in place). All zero for an empty slice.
    pub fn from_samples(samples_us: &mut [f64]) -> Self {
        if samples_us.is_empty() {
            return Self::default();
        }
        samples_us.sort_by(f64::total_cmp);
        let n = samples_us.len();
        let q = |p: f64| samples_us[((p * (n - 1) as f64).round() as usize).min(n - 1)];
        Self {
            count: n as u64,
            mean_us: samples_us.iter().sum::<f64>() / n as f64,
            p50_us: q(0.5),
            p99_us: q(0.99),
            max_us: samples_us[n - 1],
        }
    }
}

bus_message!(
    TwinStatus,
    "gaslift.TwinStatus",
    2,
    "twin/status",
    |s, c| {
        let l = &s.step_latency;
        c.f(|| "step_latency.mean_us".into(), l.mean_us)
            .f(|| "step_latency.p50_us".into(), l.p50_us)
            .f(|| "step_latency.p99_us".into(), l.p99_us)
            .f(|| "step_latency.max_us".into(), l.max_us);
    }
);

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn meas(seq: u64) -> Meas {
        let mut m = crate::testing::meas("r1", seq, 3);
        m.p_pump_bar = 1.298;
        for w in &mut m.wells {
            w.q_l_lpm = 7.0 + w.well as f64;
        }
        m.truth = Some(GroundTruth {
            wells: (1..=3)
                .map(|w| WellTruth {
                    well: w,
                    m_g_kg: 4.3e-4,
                    m_l_kg: 0.94,
                    v_o: 0.1 * w as f64,
                })
                .collect(),
        });
        m
    }

    #[test]
    fn flagged_readings_are_named_and_only_missing_or_out_of_range_count() {
        let mut m = meas(1);
        assert!(!m.is_flagged("well1.q_l_lpm"));
        m.quality = Some(Quality {
            flags: vec![
                QualityFlag {
                    signal: "well1.q_l_lpm".into(),
                    kind: QualityKind::Missing,
                },
                QualityFlag {
                    signal: "well2.p_rh_bar".into(),
                    kind: QualityKind::Frozen,
                },
            ],
        });
        assert!(m.is_flagged("well1.q_l_lpm"));
        assert!(
            !m.is_flagged("well2.p_rh_bar"),
            "a frozen reading is still published as read"
        );
        assert!(!m.is_flagged("well3.q_l_lpm"));
        let text = serde_json::to_string(&m).unwrap();
        assert!(text.contains(r#""kind":"missing""#), "{text}");
        assert_eq!(serde_json::from_str::<Meas>(&text).unwrap(), m);
    }

    #[test]
    fn value_reads_contract_names() {
        let m = meas(7);
        assert_eq!(m.value("t_s"), Some(7.0));
        assert_eq!(m.value("p_pump_bar"), Some(1.298));
        assert_eq!(m.value("well2.q_l_lpm"), Some(9.0));
        assert_eq!(m.value("well4.q_l_lpm"), None);
        assert_eq!(m.value("well1.bogus"), None);
        assert_eq!(m.value("q_l_lpm"), None);
        let mut w = m.clone();
        *w.sensor_mut("well2.q_l_lpm").unwrap() = 4.0;
        *w.sensor_mut("p_pump_bar").unwrap() = 2.0;
        assert_eq!(w.value("well2.q_l_lpm"), Some(4.0));
        assert_eq!(w.value("p_pump_bar"), Some(2.0));
        assert!(w.sensor_mut("t_s").is_none());
        assert!(w.sensor_mut("well4.q_l_lpm").is_none());
        assert!(w.sensor_mut("well1.v_o").is_none());
        // Ground truth is not a measurement, even when the message carries it.
        assert_eq!(m.value("well3.v_o"), None);
        assert_eq!(m.value("well1.m_l_kg"), None);
        let truth = m.truth.as_ref().unwrap();
        assert_eq!(truth.value("well3.v_o"), Some(0.1 * 3.0));
        assert_eq!(truth.value("well1.m_l_kg"), Some(0.94));
        assert_eq!(truth.value("well1.q_l_lpm"), None);
        assert!(Meas::is_sensor_var("well2.p_rh_bar") && Meas::is_sensor_var("p_pump_bar"));
        assert!(!Meas::is_sensor_var("well2.m_g_kg") && !Meas::is_sensor_var("well1.v_o"));
        assert_eq!(m.into_sensors().truth, None);
    }

    #[test]
    fn the_truth_part_is_optional_on_the_wire() {
        let m = meas(3);
        let json = serde_json::to_string(&m.clone().into_sensors()).unwrap();
        assert!(!json.contains("truth"), "{json}");
        let back: Meas = serde_json::from_str(&json).unwrap();
        assert_eq!(back, m.clone().into_sensors());
        let json = serde_json::to_string(&m).unwrap();
        assert_eq!(serde_json::from_str::<Meas>(&json).unwrap(), m);
    }

    #[test]
    fn non_finite_names_the_field() {
        let mut m = meas(0);
        assert_eq!(m.non_finite(), None);
        m.truth.as_mut().unwrap().wells[2].v_o = f64::NAN;
        assert_eq!(m.non_finite().as_deref(), Some("truth.wells[2].v_o"));
        m.wells[1].p_rh_bar = f64::NAN;
        assert_eq!(m.non_finite().as_deref(), Some("wells[1].p_rh_bar"));
        let mut f = Forecast {
            schema_version: 1,
            run_id: "r".into(),
            seq: 0,
            t_s: 0.0,
            dt_s: 1.0,
            posterior_version: 1,
            targets: vec![TargetForecast {
                name: "well1.m_g_kg".into(),
                mean: vec![1.0, 2.0],
                lower: vec![0.0, f64::INFINITY],
                upper: vec![2.0, 3.0],
            }],
        };
        assert_eq!(f.non_finite().as_deref(), Some("targets[0].lower[1]"));
        f.targets[0].lower[1] = 1.0;
        assert_eq!(f.non_finite(), None);
    }

    #[test]
    fn latency_stats_quantiles() {
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let s = LatencyStats::from_samples(&mut v);
        assert_eq!(s.count, 100);
        assert_eq!(s.max_us, 100.0);
        assert!((s.p50_us - 50.0).abs() <= 1.0);
        assert!((s.p99_us - 99.0).abs() <= 1.0);
        assert!((s.mean_us - 50.5).abs() < 1e-12);
    }
}
