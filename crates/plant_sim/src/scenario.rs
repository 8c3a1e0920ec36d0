//! Scenario files (schema: docs/SCENARIOS.md) and the sample-by-sample scenario run with
//! live operator commands.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{InputError, ScenarioError, SimError};
use crate::faults::{FaultSpec, Faults};
use crate::mismatch::Mismatch;
use crate::model::{Inputs, Limits, N_WELLS, PA_PER_BAR};
use crate::params::PlantParams;
use crate::plant::{IntegratorOptions, Plant};
use crate::sensors::{GasLoop, GasLoopConfig, Noise, NoiseLevels, Sample, measure};

/// The schema version this crate reads.
pub const SCHEMA_VERSION: u32 = 1;

/// The operating point the scenario starts from (the plant starts at its steady state).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatingPoint {
    /// Gas-lift setpoints Q_g,i [sL/min].
    pub q_g_slpm: [f64; N_WELLS],
    /// Pump pressure [bar a].
    pub p_pump_bar: f64,
    /// Reservoir valve openings [0..1].
    pub v_o: [f64; N_WELLS],
}

impl OperatingPoint {
    /// As simulator inputs (P_pump in Pa).
    pub fn inputs(&self) -> Inputs {
        Inputs {
            q_g_slpm: self.q_g_slpm,
            p_pump_pa: self.p_pump_bar * PA_PER_BAR,
            v_o: self.v_o,
        }
    }
}

/// Sensor noise of a scenario.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseConfig {
    /// Add noise to the sensor readings.
    pub enabled: bool,
    /// Seed of the noise stream.
    pub seed: u64,
    /// Levels (1 sigma); the rig's by default.
    pub levels: NoiseLevels,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        NoiseConfig {
            enabled: true,
            seed: 0,
            levels: NoiseLevels::default(),
        }
    }
}

/// Cognitive tracker settings the twin reads from the scenario. The default is the shipped
/// one, chosen by the false-alarm analysis (`sensitivity batch`, docs/DETECTION.md): MH 200,
/// sensitivity 20 with the default posterior's 99.5 % band gave no false alarm in 90 days of
/// noisy no-fault plant time with an operator's moves, nor in 30 days at 1.2 x the sensor
/// noise. The paper's are MH 100, sensitivity 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// Moving horizon MH [samples].
    pub mh: usize,
    /// Sensitivity threshold: the tracker fires when more than this many samples in the
    /// horizon fall outside the band.
    pub sensitivity: usize,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            mh: 200,
            sensitivity: 20,
        }
    }
}

/// Which input or plant parameter an event acts on. The parameters are faults of the plant
/// (docs/SCENARIOS.md names the class of real wells each stands for); the twin never sees
/// them, only what they do to the sensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// Reservoir valve opening v_o,i (needs `well`).
    VO,
    /// Gas-lift setpoint Q_g,i [sL/min] (needs `well`).
    QGSlpm,
    /// Pump pressure [bar a] (no `well`).
    PPumpBar,
    /// Riser top-valve constant theta_top,i [m^2] (needs `well`): a restriction or scaling
    /// in the production choke.
    ThetaTopM2,
    /// Reservoir-valve constant theta_res,i [m^2] (needs `well`): a loss of productivity.
    ThetaResM2,
    /// Liquid density [kg/m^3] (no `well`): the water cut changing.
    RhoLKgM3,
    /// Viscosity of the friction term [Pa s] (no `well`): deposits raising the friction.
    MuPaS,
    /// Temperature [K] (no `well`).
    TemperatureK,
    /// Share of a well's gas-lift setpoint that reaches it [0..1] (needs `well`; 1 before any
    /// event): a lift-gas supply drop or a restricted service line.
    GasSupply,
}

impl Target {
    /// Whether the target is one well's (`well` required) rather than common to all.
    pub fn per_well(self) -> bool {
        matches!(
            self,
            Target::VO
                | Target::QGSlpm
                | Target::ThetaTopM2
                | Target::ThetaResM2
                | Target::GasSupply
        )
    }

    /// Whether it is a fault of the plant rather than an input an operator sets (the valve
    /// openings count as faults: the rig's disturbance).
    pub fn is_fault(self) -> bool {
        !matches!(self, Target::QGSlpm | Target::PPumpBar)
    }
}

/// The shape of an event.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// Jump to the end value at `t_s`.
    Step,
    /// Linear from the value at `t_s` to the end value over `duration_s`.
    Ramp,
    /// Exponential approach from the value at `t_s` to the end value with time constant
    /// `tau_s` (continuous degradation).
    Exp,
}

/// One scheduled change of an input. The end value is `value` (absolute, in the target's
/// unit) or `factor` times the value the input has at `t_s`; give exactly one. A later
/// event on the same input starts from whatever value the earlier ones left at its `t_s`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Event {
    /// Start time [s].
    pub t_s: f64,
    /// Which input.
    pub target: Target,
    /// 1-based well number for `v_o` and `q_g_slpm`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub well: Option<usize>,
    /// Shape.
    pub kind: EventKind,
    /// Absolute end value.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<f64>,
    /// End value relative to the value at `t_s` (0.25 = reduced by 75 %).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub factor: Option<f64>,
    /// Ramp duration [s] (ramps only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// Time constant [s] (exp only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tau_s: Option<f64>,
}

/// A scenario file. Unknown fields and tables are errors; see docs/SCENARIOS.md for the
/// schema and for how to add a table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Must be [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Short name (used in logs and recordings).
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// Length of the run [s]; a multiple of `dt_s`.
    pub duration_s: f64,
    /// Sample interval [s].
    #[serde(default = "one")]
    pub dt_s: f64,
    /// Starting inputs.
    pub operating_point: OperatingPoint,
    /// Sensor noise.
    #[serde(default)]
    pub noise: NoiseConfig,
    /// Gas flow-loop dynamics.
    #[serde(default)]
    pub gas_loop: GasLoopConfig,
    /// Tracker settings for the twin.
    #[serde(default)]
    pub tracker: TrackerConfig,
    /// Model parameter overrides.
    #[serde(default)]
    pub plant: PlantParams,
    /// Integrator settings.
    #[serde(default)]
    pub integrator: IntegratorOptions,
    /// Input ranges.
    #[serde(default)]
    pub limits: Limits,
    /// Scheduled input changes and disturbances.
    #[serde(default)]
    pub events: Vec<Event>,
    /// Faults that are not an input profile: sensors and the gas loop.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<FaultSpec>,
    /// The plant that runs differs from `[plant]` (the twin's model) by a seeded draw.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mismatch: Option<Mismatch>,
    /// Settings of the gas-allocation optimiser for the scenario runner (its presence
    /// switches it on; docs/OPTIMIZER.md). Kept as TOML here: the plant does not optimise,
    /// and the runner checks the table, naming its fields.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub optimizer: Option<toml::Table>,
}

fn one() -> f64 {
    1.0
}

type Invalid = (String, String);

fn invalid(field: impl Into<String>, problem: impl Into<String>) -> Invalid {
    (field.into(), problem.into())
}

impl Scenario {
    /// Parse and validate scenario text.
    pub fn from_toml_str(text: &str) -> Result<Self, ScenarioError> {
        crate::error::parse_validated(text, Scenario::validate)
    }

    /// Read, parse and validate a scenario file; errors name the file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ScenarioError> {
        crate::error::read_toml_file(path.as_ref(), Self::from_toml_str)
    }

    /// Number of samples of the run: `duration_s / dt_s`.
    pub fn n_samples(&self) -> u64 {
        (self.duration_s / self.dt_s).round() as u64
    }

    /// Check every value; returns the dotted field path and the problem.
    pub fn validate(&self) -> Result<(), Invalid> {
        if self.schema_version != SCHEMA_VERSION {
            return Err(invalid(
                "schema_version",
                format!(
                    "this build reads schema version {SCHEMA_VERSION}, the file has {}",
                    self.schema_version
                ),
            ));
        }
        if self.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty"));
        }
        if !(self.dt_s.is_finite() && self.dt_s > 0.0) {
            return Err(invalid("dt_s", format!("must be > 0, got {}", self.dt_s)));
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            return Err(invalid(
                "duration_s",
                format!("must be > 0, got {}", self.duration_s),
            ));
        }
        let n = self.duration_s / self.dt_s;
        if (n - n.round()).abs() > 1e-9 * n.max(1.0) {
            return Err(invalid(
                "duration_s",
                format!(
                    "must be a whole number of samples of dt_s = {}, got {}",
                    self.dt_s, self.duration_s
                ),
            ));
        }
        let l = &self.limits;
        for (name, (lo, hi)) in [
            ("limits.q_g_slpm", l.q_g_slpm),
            ("limits.p_pump_bar", l.p_pump_bar),
            ("limits.v_o", l.v_o),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(invalid(
                    name,
                    format!("must be (min, max) with min <= max, got ({lo}, {hi})"),
                ));
            }
        }
        let op = &self.operating_point;
        let check = |field: String, v: f64| -> Result<(), Invalid> {
            l.check(&field, v)
                .map_err(|e| invalid(field, format!("{} is out of range: {}", e.value, e.problem)))
        };
        check("operating_point.p_pump_bar".into(), op.p_pump_bar)?;
        for i in 0..N_WELLS {
            check(format!("operating_point.q_g_slpm[{i}]"), op.q_g_slpm[i])?;
            check(format!("operating_point.v_o[{i}]"), op.v_o[i])?;
        }
        self.noise
            .levels
            .validate()
            .map_err(|(f, p)| invalid(format!("noise.levels.{f}"), p))?;
        if self.gas_loop.enabled && !(self.gas_loop.tau_s.is_finite() && self.gas_loop.tau_s > 0.0)
        {
            return Err(invalid(
                "gas_loop.tau_s",
                format!("must be > 0, got {}", self.gas_loop.tau_s),
            ));
        }
        if self.tracker.mh == 0 {
            return Err(invalid("tracker.mh", "must be >= 1 sample"));
        }
        if self.tracker.sensitivity >= self.tracker.mh {
            return Err(invalid(
                "tracker.sensitivity",
                format!("must be below tracker.mh = {}", self.tracker.mh),
            ));
        }
        self.plant
            .validate()
            .map_err(|(f, p)| invalid(format!("plant.{f}"), p))?;
        let ig = &self.integrator;
        if ig.substeps == 0 {
            return Err(invalid("integrator.substeps", "must be >= 1"));
        }
        // Beyond 2^-30 of a sample a step is below a nanosecond: refinement past it only
        // costs, and layer_levels indexes a shift.
        for (name, v) in [
            ("integrator.layer_levels", ig.layer_levels),
            ("integrator.switch_levels", ig.switch_levels),
        ] {
            if v > 30 {
                return Err(invalid(name, format!("must be <= 30, got {v}")));
            }
        }
        if !(ig.layer_ratio.is_finite() && (1.01..=4.0).contains(&ig.layer_ratio)) {
            return Err(invalid(
                "integrator.layer_ratio",
                format!("must lie in [1.01, 4], got {}", ig.layer_ratio),
            ));
        }
        if !(ig.newton.tol.is_finite() && ig.newton.tol > 0.0) {
            return Err(invalid("integrator.newton.tol", "must be > 0"));
        }
        if ig.newton.max_iter == 0 {
            return Err(invalid("integrator.newton.max_iter", "must be >= 1"));
        }
        // Events: shape fields, and the end values against the limits (by building the
        // schedule, which knows each event's start value).
        for (j, ev) in self.events.iter().enumerate() {
            let f = |name: &str| format!("events[{j}].{name}");
            if !(ev.t_s.is_finite() && ev.t_s >= 0.0 && ev.t_s <= self.duration_s) {
                return Err(invalid(
                    f("t_s"),
                    format!(
                        "must lie in [0, duration_s = {}], got {}",
                        self.duration_s, ev.t_s
                    ),
                ));
            }
            check_event_shape(ev).map_err(|(name, p)| invalid(f(&name), p))?;
        }
        Schedule::new(self.operating_point.inputs(), &self.plant, &self.events, l)
            .map_err(|(j, e)| invalid(format!("events[{j}]"), e.to_string()))?;
        for (j, f) in self.faults.iter().enumerate() {
            crate::faults::validate(f, self.duration_s)
                .map_err(|(name, p)| invalid(format!("faults[{j}].{name}"), p))?;
        }
        if let Some(m) = &self.mismatch {
            m.validate()
                .map_err(|(name, p)| invalid(format!("mismatch.{name}"), p))?;
        }
        Ok(())
    }

    /// The parameters of the plant that runs: `[plant]`, or its `[mismatch]` draw.
    pub fn plant_params(&self) -> PlantParams {
        match &self.mismatch {
            Some(m) => m.draw(&self.plant),
            None => self.plant.clone(),
        }
    }

    /// The first fault of the run: its start and its well (none for a global one), from the
    /// events on fault targets and the `[[faults]]` list. Scoring only.
    pub fn first_fault(&self) -> Option<(f64, Option<usize>)> {
        let events = self
            .events
            .iter()
            .filter(|e| e.target.is_fault())
            .map(|e| (e.t_s, e.well));
        let faults = self.faults.iter().map(|f| {
            (
                f.t_s,
                f.well
                    .or(f.sensor.and_then(|s| (s.well > 0).then_some(s.well))),
            )
        });
        events.chain(faults).min_by(|a, b| a.0.total_cmp(&b.0))
    }
}

/// Shape checks common to scenario events and operator commands; returns the field name.
fn check_event_shape(ev: &Event) -> Result<(), Invalid> {
    match (ev.target.per_well(), ev.well) {
        (false, Some(_)) => {
            return Err(invalid(
                "well",
                format!(
                    "{} is common to all wells: leave `well` out",
                    target_name(ev.target)
                ),
            ));
        }
        (true, None) => {
            return Err(invalid(
                "well",
                format!("required for {} (1, 2 or 3)", target_name(ev.target)),
            ));
        }
        (_, Some(w)) if !(1..=N_WELLS).contains(&w) => {
            return Err(invalid("well", format!("must be 1, 2 or 3, got {w}")));
        }
        _ => {}
    }
    match (ev.value, ev.factor) {
        (Some(_), Some(_)) | (None, None) => {
            return Err(invalid("value", "give exactly one of `value` and `factor`"));
        }
        (None, Some(f)) if !(f.is_finite() && f >= 0.0) => {
            return Err(invalid(
                "factor",
                format!("must be finite and >= 0, got {f}"),
            ));
        }
        _ => {}
    }
    match ev.kind {
        EventKind::Step => {
            if ev.duration_s.is_some() || ev.tau_s.is_some() {
                return Err(invalid("kind", "a step takes neither duration_s nor tau_s"));
            }
        }
        EventKind::Ramp => match ev.duration_s {
            Some(d) if d.is_finite() && d > 0.0 => {}
            Some(d) => return Err(invalid("duration_s", format!("must be > 0, got {d}"))),
            None => return Err(invalid("duration_s", "required for a ramp")),
        },
        EventKind::Exp => match ev.tau_s {
            Some(t) if t.is_finite() && t > 0.0 => {}
            Some(t) => return Err(invalid("tau_s", format!("must be > 0, got {t}"))),
            None => return Err(invalid("tau_s", "required for an exp event")),
        },
    }
    if ev.kind != EventKind::Ramp && ev.duration_s.is_some() {
        return Err(invalid("duration_s", "only ramps take duration_s"));
    }
    if ev.kind != EventKind::Exp && ev.tau_s.is_some() {
        return Err(invalid("tau_s", "only exp events take tau_s"));
    }
    Ok(())
}

fn target_name(t: Target) -> &'static str {
    match t {
        Target::VO => "v_o",
        Target::QGSlpm => "q_g_slpm",
        Target::PPumpBar => "p_pump_bar",
        Target::ThetaTopM2 => "theta_top_m2",
        Target::ThetaResM2 => "theta_res_m2",
        Target::RhoLKgM3 => "rho_l_kg_m3",
        Target::MuPaS => "mu_pa_s",
        Target::TemperatureK => "temperature_k",
        Target::GasSupply => "gas_supply",
    }
}

/// Channels: the inputs v_o,i (0..3), Q_g,i (3..6), P_pump (6); then the plant's parameters
/// theta_top,i (7..10), theta_res,i (10..13), rho_l (13), mu (14), T (15), and the gas
/// supply shares (16..19).
const C_INPUTS: usize = 2 * N_WELLS + 1;
const C_TOP: usize = C_INPUTS;
const C_RES: usize = C_TOP + N_WELLS;
const C_RHO: usize = C_RES + N_WELLS;
const C_MU: usize = C_RHO + 1;
const C_TEMP: usize = C_RHO + 2;
const C_SUPPLY: usize = C_RHO + 3;
const N_CHANNELS: usize = C_SUPPLY + N_WELLS;

fn channel(target: Target, well: Option<usize>) -> usize {
    let w = well.unwrap_or(1) - 1;
    match target {
        Target::VO => w,
        Target::QGSlpm => N_WELLS + w,
        Target::PPumpBar => 2 * N_WELLS,
        Target::ThetaTopM2 => C_TOP + w,
        Target::ThetaResM2 => C_RES + w,
        Target::RhoLKgM3 => C_RHO,
        Target::MuPaS => C_MU,
        Target::TemperatureK => C_TEMP,
        Target::GasSupply => C_SUPPLY + w,
    }
}

fn channel_name(c: usize) -> String {
    let well = |base: usize, v: &str| format!("well{}.{v}", c - base + 1);
    match c {
        _ if c < N_WELLS => well(0, "v_o"),
        _ if c < 2 * N_WELLS => well(N_WELLS, "q_g_slpm"),
        _ if c == 2 * N_WELLS => "p_pump_bar".into(),
        _ if c < C_RES => well(C_TOP, "theta_top_m2"),
        _ if c < C_RHO => well(C_RES, "theta_res_m2"),
        C_RHO => "rho_l_kg_m3".into(),
        C_MU => "mu_pa_s".into(),
        C_TEMP => "temperature_k".into(),
        _ => well(C_SUPPLY, "gas_supply"),
    }
}

/// Check an end value: the inputs against the limits, a parameter > 0, a supply share in
/// [0, 1].
fn check_channel(c: usize, x: f64, limits: &Limits) -> Result<(), InputError> {
    let name = channel_name(c);
    let bad = |problem: &str| {
        Err(InputError {
            field: name.clone(),
            value: x,
            problem: problem.into(),
        })
    };
    if c < C_INPUTS {
        limits.check(&name, x)
    } else if c >= C_SUPPLY {
        if x.is_finite() && (0.0..=1.0).contains(&x) {
            Ok(())
        } else {
            bad("must lie in [0, 1]")
        }
    } else if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        bad("must be a finite number > 0")
    }
}

/// A resolved event: start time, start and end value, shape.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Segment {
    t0: f64,
    x0: f64,
    x1: f64,
    kind: EventKind,
    /// Ramp duration or exp time constant.
    width: f64,
}

impl Segment {
    fn at(&self, t: f64) -> f64 {
        let dt = t - self.t0;
        match self.kind {
            EventKind::Step => self.x1,
            EventKind::Ramp => self.x0 + (self.x1 - self.x0) * (dt / self.width).min(1.0),
            EventKind::Exp => self.x1 + (self.x0 - self.x1) * (-dt / self.width).exp(),
        }
    }
}

/// Input profiles over time, built from the events; bar-valued P_pump inside.
#[derive(Clone, Debug, PartialEq)]
struct Schedule {
    base: [f64; N_CHANNELS],
    /// Per channel, segments in start-time order; the latest started one is in force.
    segs: [Vec<Segment>; N_CHANNELS],
}

impl Schedule {
    fn new(
        initial: Inputs,
        params: &PlantParams,
        events: &[Event],
        limits: &Limits,
    ) -> Result<Self, (usize, InputError)> {
        let mut base = [0.0; N_CHANNELS];
        base[..N_WELLS].copy_from_slice(&initial.v_o);
        base[N_WELLS..2 * N_WELLS].copy_from_slice(&initial.q_g_slpm);
        base[2 * N_WELLS] = initial.p_pump_pa / PA_PER_BAR;
        for (i, w) in params.wells.iter().enumerate() {
            base[C_TOP + i] = w.theta_top_m2;
            base[C_RES + i] = w.theta_res_m2;
            base[C_SUPPLY + i] = 1.0;
        }
        base[C_RHO] = params.rho_l_kg_m3;
        base[C_MU] = params.mu_pa_s;
        base[C_TEMP] = params.temperature_k;
        let mut s = Schedule {
            base,
            segs: Default::default(),
        };
        let mut order: Vec<usize> = (0..events.len()).collect();
        // Stable: events at the same time apply in file order.
        order.sort_by(|&a, &b| events[a].t_s.total_cmp(&events[b].t_s));
        for j in order {
            s.push(&events[j], limits).map_err(|e| (j, e))?;
        }
        Ok(s)
    }

    fn value(&self, c: usize, t: f64) -> f64 {
        // Segments are sorted by start; the last one started by t is in force.
        match self.segs[c].iter().rev().find(|g| g.t0 <= t) {
            Some(g) => g.at(t),
            None => self.base[c],
        }
    }

    /// Append an event starting at or after every scheduled one on its channel.
    fn push(&mut self, ev: &Event, limits: &Limits) -> Result<(), InputError> {
        let c = channel(ev.target, ev.well);
        let x0 = self.value(c, ev.t_s);
        let x1 = match (ev.value, ev.factor) {
            (Some(v), _) => v,
            (None, Some(f)) => f * x0,
            (None, None) => x0,
        };
        check_channel(c, x1, limits).map_err(|mut e| {
            e.problem = format!("end value of the event at t = {} s {}", ev.t_s, e.problem);
            e
        })?;
        let width = ev.duration_s.or(ev.tau_s).unwrap_or(0.0);
        // Drop segments that would start after this one (a live command overrides the
        // rest of the schedule on its channel from now on).
        self.segs[c].retain(|g| g.t0 <= ev.t_s);
        self.segs[c].push(Segment {
            t0: ev.t_s,
            x0,
            x1,
            kind: ev.kind,
            width,
        });
        Ok(())
    }

    fn inputs(&self, t: f64) -> Inputs {
        let v = |c| self.value(c, t);
        Inputs {
            v_o: std::array::from_fn(v),
            q_g_slpm: std::array::from_fn(|i| v(N_WELLS + i)),
            p_pump_pa: v(2 * N_WELLS) * PA_PER_BAR,
        }
    }

    /// Whether any event acts on a parameter channel (the plant's parameters then follow the
    /// schedule; otherwise they are never touched, and a run is what it was before).
    fn moves_params(&self) -> bool {
        self.segs[C_TOP..C_SUPPLY].iter().any(|s| !s.is_empty())
    }

    /// The plant's parameters at `t`: `plant` with the scheduled ones.
    fn params(&self, t: f64, plant: &PlantParams) -> PlantParams {
        let mut p = plant.clone();
        let changed = |c: usize| !self.segs[c].is_empty();
        for (i, w) in p.wells.iter_mut().enumerate() {
            if changed(C_TOP + i) {
                w.theta_top_m2 = self.value(C_TOP + i, t);
            }
            if changed(C_RES + i) {
                w.theta_res_m2 = self.value(C_RES + i, t);
            }
        }
        if changed(C_RHO) {
            p.rho_l_kg_m3 = self.value(C_RHO, t);
        }
        if changed(C_MU) {
            p.mu_pa_s = self.value(C_MU, t);
        }
        if changed(C_TEMP) {
            p.temperature_k = self.value(C_TEMP, t);
        }
        p
    }

    /// The share of each well's setpoint that reaches it at `t`.
    fn gas_supply(&self, t: f64) -> [f64; N_WELLS] {
        std::array::from_fn(|i| self.value(C_SUPPLY + i, t))
    }
}

/// An operator command applied to a running scenario from the next sample on
/// (the plant daemon's `plant/cmd`). JSON: `{"kind": "set_q_g", "well": 1, "q_g_slpm": 3.0}`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Command {
    /// Set the gas-lift setpoint of a well.
    SetQG {
        /// 1-based well.
        well: usize,
        /// New setpoint [sL/min].
        q_g_slpm: f64,
    },
    /// Set the pump pressure.
    SetPPump {
        /// New pump pressure [bar a].
        p_pump_bar: f64,
    },
    /// Step a reservoir valve to a new opening (a disturbance).
    ValveStep {
        /// 1-based well.
        well: usize,
        /// New opening [0..1].
        v_o: f64,
    },
    /// Ramp a reservoir valve linearly to a new opening.
    ValveRamp {
        /// 1-based well.
        well: usize,
        /// Final opening [0..1].
        v_o: f64,
        /// Ramp duration [s].
        duration_s: f64,
    },
    /// Degrade a reservoir valve exponentially towards a new opening.
    ValveExp {
        /// 1-based well.
        well: usize,
        /// Asymptotic opening [0..1].
        v_o: f64,
        /// Time constant [s].
        tau_s: f64,
    },
}

impl Command {
    /// The equivalent event starting at `t_s`.
    pub fn to_event(&self, t_s: f64) -> Event {
        let ev = |target, well, kind, value, duration_s, tau_s| Event {
            t_s,
            target,
            well,
            kind,
            value: Some(value),
            factor: None,
            duration_s,
            tau_s,
        };
        match *self {
            Command::SetQG { well, q_g_slpm } => ev(
                Target::QGSlpm,
                Some(well),
                EventKind::Step,
                q_g_slpm,
                None,
                None,
            ),
            Command::SetPPump { p_pump_bar } => ev(
                Target::PPumpBar,
                None,
                EventKind::Step,
                p_pump_bar,
                None,
                None,
            ),
            Command::ValveStep { well, v_o } => {
                ev(Target::VO, Some(well), EventKind::Step, v_o, None, None)
            }
            Command::ValveRamp {
                well,
                v_o,
                duration_s,
            } => ev(
                Target::VO,
                Some(well),
                EventKind::Ramp,
                v_o,
                Some(duration_s),
                None,
            ),
            Command::ValveExp { well, v_o, tau_s } => ev(
                Target::VO,
                Some(well),
                EventKind::Exp,
                v_o,
                None,
                Some(tau_s),
            ),
        }
    }
}

/// Overrides for a run.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct RunOptions {
    /// Force the sensor noise on or off (None: as the scenario says).
    pub noise: Option<bool>,
    /// Run this long instead of `duration_s` [s]; `f64::INFINITY` runs until stopped.
    pub duration_s: Option<f64>,
}

/// A scenario being run, one sample at a time.
#[derive(Debug)]
pub struct ScenarioRun {
    plant: Plant,
    schedule: Schedule,
    limits: Limits,
    noise: Option<Noise>,
    gas_loop: Option<GasLoop>,
    /// Index of the next sample.
    k: u64,
    /// Samples to emit (u64::MAX: unbounded).
    n: u64,
    /// Inputs applied over the last emitted sample's interval, to step the plant with.
    pending: Option<Inputs>,
    /// The plant's parameters (the `[mismatch]` draw or `[plant]`) before any event.
    params: PlantParams,
    /// Sensor and gas-loop faults.
    faults: Faults,
}

impl ScenarioRun {
    /// Start `scenario` at the steady state of its operating point.
    pub fn new(scenario: &Scenario, opts: RunOptions) -> Result<Self, SimError> {
        let initial = scenario.operating_point.inputs();
        let params = scenario.plant_params();
        let plant =
            Plant::at_steady_state(params.clone(), initial, scenario.dt_s, scenario.integrator)?;
        let schedule = Schedule::new(initial, &params, &scenario.events, &scenario.limits)
            .map_err(|(_, e)| SimError::InvalidInput(e))?;
        let noise_on = opts.noise.unwrap_or(scenario.noise.enabled);
        let duration = opts.duration_s.unwrap_or(scenario.duration_s);
        let n = if duration.is_infinite() {
            u64::MAX
        } else {
            (duration / scenario.dt_s).round().max(0.0) as u64
        };
        Ok(ScenarioRun {
            plant,
            schedule,
            limits: scenario.limits,
            noise: noise_on.then(|| Noise::new(scenario.noise.levels, scenario.noise.seed)),
            gas_loop: scenario
                .gas_loop
                .enabled
                .then(|| GasLoop::new(&scenario.gas_loop, scenario.dt_s, initial.q_g_slpm)),
            k: 0,
            n,
            pending: None,
            params,
            faults: Faults::new(&scenario.faults, scenario.noise.levels),
        })
    }

    /// The next sample, or `None` when the run is over. Sample k is computed when asked
    /// for: the plant is advanced over [t_k-1, t_k) with the inputs of sample k-1 first,
    /// so a command given between two calls acts on the interval of the next sample.
    pub fn next_sample(&mut self) -> Result<Option<Sample>, SimError> {
        if self.k >= self.n {
            return Ok(None);
        }
        if let Some(u) = self.pending.take() {
            // The parameters in force over the interval, taken at its start like its inputs:
            // a sensor shows a change at the sample after it, as it shows a valve's.
            if self.schedule.moves_params() {
                let p = self.schedule.params(self.plant.t_s(), &self.params);
                if &p != self.plant.params() {
                    self.plant.set_params(p);
                }
            }
            self.plant.step(&u)?;
        }
        let t = self.t_s();
        let setpoints = self.schedule.inputs(t);
        let mut applied = setpoints;
        if let Some(gl) = self.gas_loop.as_mut() {
            applied.q_g_slpm = gl.next(setpoints.q_g_slpm);
        }
        let supply = self.schedule.gas_supply(t);
        if supply != [1.0; N_WELLS] {
            for (q, s) in applied.q_g_slpm.iter_mut().zip(supply) {
                *q *= s;
            }
        }
        if !self.faults.is_empty() {
            applied.q_g_slpm = self.faults.gas(t, applied.q_g_slpm);
        }
        let mut s = measure(&self.plant, self.k, &applied);
        if let Some(n) = self.noise.as_mut() {
            n.apply(&mut s);
        }
        if !self.faults.is_empty() {
            self.faults.apply(t, &mut s);
        }
        self.pending = Some(applied);
        self.k += 1;
        Ok(Some(s))
    }

    /// Apply an operator command from the next sample on. Out-of-range values and
    /// malformed commands are rejected, leaving the schedule unchanged.
    pub fn command(&mut self, cmd: &Command) -> Result<(), InputError> {
        let ev = cmd.to_event(self.t_s());
        check_event_shape(&ev).map_err(|(field, problem)| InputError {
            field,
            value: ev.well.map(|w| w as f64).unwrap_or(f64::NAN),
            problem,
        })?;
        self.schedule.push(&ev, &self.limits)
    }

    /// Time of the next sample [s].
    pub fn t_s(&self) -> f64 {
        self.k as f64 * self.plant.dt_s()
    }

    /// Index of the next sample.
    pub fn seq(&self) -> u64 {
        self.k
    }

    /// Samples in the whole run (`u64::MAX` when unbounded).
    pub fn n_samples(&self) -> u64 {
        self.n
    }

    /// The scheduled setpoints at time `t_s` (before the gas-loop dynamics).
    pub fn scheduled_inputs(&self, t_s: f64) -> Inputs {
        self.schedule.inputs(t_s)
    }

    /// The plant (its state is at the last emitted sample, or one interval behind once
    /// the interval's inputs are pending).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
schema_version = 1
name = "t"
duration_s = 20.0
[operating_point]
q_g_slpm = [2.5, 2.5, 2.5]
p_pump_bar = 1.6
v_o = [0.8, 0.4, 0.6]
"#;

    #[test]
    fn schedule_composes_events_from_current_value() {
        let text = format!(
            "{MINIMAL}\n[[events]]\nt_s = 5.0\ntarget = \"v_o\"\nwell = 2\nkind = \"ramp\"\nfactor = 0.5\nduration_s = 10.0\n\
             [[events]]\nt_s = 10.0\ntarget = \"v_o\"\nwell = 2\nkind = \"step\"\nvalue = 0.1\n"
        );
        let s = Scenario::from_toml_str(&text).unwrap();
        let sch =
            Schedule::new(s.operating_point.inputs(), &s.plant, &s.events, &s.limits).unwrap();
        assert_eq!(sch.inputs(4.0).v_o[1], 0.4);
        assert!((sch.inputs(7.5).v_o[1] - 0.35).abs() < 1e-12);
        assert_eq!(sch.inputs(10.0).v_o[1], 0.1);
        assert_eq!(sch.inputs(15.0).v_o[0], 0.8);
    }

    #[test]
    fn run_emits_duration_over_dt_samples_with_commands() {
        let s = Scenario::from_toml_str(MINIMAL).unwrap();
        let mut run = ScenarioRun::new(
            &s,
            RunOptions {
                noise: Some(false),
                duration_s: None,
            },
        )
        .unwrap();
        let first = run.next_sample().unwrap().unwrap();
        assert_eq!(first.seq, 0);
        run.command(&Command::SetQG {
            well: 1,
            q_g_slpm: 4.0,
        })
        .unwrap();
        let bad = run
            .command(&Command::ValveStep { well: 2, v_o: 1.5 })
            .unwrap_err();
        assert!(bad.field.contains("well2.v_o"), "{bad}");
        let bad = run
            .command(&Command::ValveStep { well: 4, v_o: 0.5 })
            .unwrap_err();
        assert!(bad.field.contains("well"), "{bad}");
        let second = run.next_sample().unwrap().unwrap();
        assert_eq!(second.wells[0].q_g_slpm, 4.0);
        // The command acts on [t_1, t_2): the state at t_1 is still the steady state (to
        // rounding: the steady state's derivatives are zero only to ~1e-16 relative).
        let drift = (second.wells[0].m_l_kg / first.wells[0].m_l_kg - 1.0).abs();
        assert!(
            drift < 1e-12,
            "m_l moved by {drift:e} before the command acted"
        );
        let mut n = 2;
        while let Some(x) = run.next_sample().unwrap() {
            assert_eq!(x.seq, n);
            n += 1;
        }
        assert_eq!(n, 20);
    }

    /// The error of a scenario text that must not parse.
    fn refused(text: &str) -> String {
        Scenario::from_toml_str(text).unwrap_err().to_string()
    }

    fn quiet(text: &str) -> Vec<Sample> {
        let s = Scenario::from_toml_str(text).unwrap();
        let mut run = ScenarioRun::new(
            &s,
            RunOptions {
                noise: Some(false),
                duration_s: None,
            },
        )
        .unwrap();
        std::iter::from_fn(|| run.next_sample().unwrap()).collect()
    }

    #[test]
    fn a_parameter_event_changes_the_plant_and_only_from_its_start() {
        let base = quiet(MINIMAL);
        // A production-choke restriction of well 2 at t = 5 s: its riser pressure rises, from
        // the sample after the interval it started in, and the other wells barely move.
        let choke = quiet(&format!(
            "{MINIMAL}\n[[events]]\nt_s = 5.0\ntarget = \"theta_top_m2\"\nwell = 2\nkind = \"step\"\nfactor = 0.7\n"
        ));
        for k in 0..=5 {
            assert_eq!(base[k], choke[k], "sample {k} moved before the fault acted");
        }
        let dp = choke[15].wells[1].p_rh_bar - base[15].wells[1].p_rh_bar;
        assert!(dp > 0.01, "riser pressure rose by {dp} bar only");
        // A density change is common to all wells, and a well is not allowed on it.
        let dense = quiet(&format!(
            "{MINIMAL}\n[[events]]\nt_s = 2.0\ntarget = \"rho_l_kg_m3\"\nkind = \"ramp\"\nfactor = 1.1\nduration_s = 10.0\n"
        ));
        assert!(
            dense[19]
                .wells
                .iter()
                .zip(&base[19].wells)
                .all(|(a, b)| a.p_rh_bar != b.p_rh_bar)
        );
        let e = refused(&format!(
            "{MINIMAL}\n[[events]]\nt_s = 2.0\ntarget = \"rho_l_kg_m3\"\nwell = 1\nkind = \"step\"\nfactor = 1.1\n"
        ));
        assert!(
            e.contains("events[0].well") && e.contains("rho_l_kg_m3"),
            "{e}"
        );
        let e = refused(&format!(
            "{MINIMAL}\n[[events]]\nt_s = 2.0\ntarget = \"gas_supply\"\nwell = 1\nkind = \"step\"\nvalue = 1.5\n"
        ));
        assert!(e.contains("gas_supply") && e.contains("[0, 1]"), "{e}");
    }

    #[test]
    fn a_gas_supply_drop_reaches_the_gas_meter_and_a_sensor_fault_only_its_sensor() {
        let base = quiet(MINIMAL);
        let drop = quiet(&format!(
            "{MINIMAL}\n[[events]]\nt_s = 5.0\ntarget = \"gas_supply\"\nwell = 3\nkind = \"step\"\nvalue = 0.5\n"
        ));
        assert_eq!(drop[4].wells[2].q_g_slpm, 2.5);
        assert_eq!(drop[5].wells[2].q_g_slpm, 1.25);
        assert!(drop[15].wells[2].p_rh_bar != base[15].wells[2].p_rh_bar);
        let bias = quiet(&format!(
            "{MINIMAL}\n[[faults]]\nt_s = 5.0\nkind = \"sensor_bias\"\nsensor = \"well1.p_rh_bar\"\nvalue = 0.01\n"
        ));
        for k in 0..20 {
            let mut b = bias[k];
            if k >= 5 {
                b.wells[0].p_rh_bar -= 0.01;
            }
            // To rounding: (x + 0.01) - 0.01 is x within an ulp of 0.01.
            assert!((b.wells[0].p_rh_bar - base[k].wells[0].p_rh_bar).abs() < 1e-15);
            b.wells[0].p_rh_bar = base[k].wells[0].p_rh_bar;
            assert_eq!(
                b, base[k],
                "sample {k}: the plant moved with a sensor fault"
            );
        }
        let e = refused(&format!(
            "{MINIMAL}\n[[faults]]\nt_s = 5.0\nkind = \"sensor_bias\"\nsensor = \"well1.v_o\"\nvalue = 0.01\n"
        ));
        assert!(e.contains("well1.v_o") && e.contains("not a sensor"), "{e}");
    }

    #[test]
    fn a_mismatched_plant_is_drawn_and_the_model_stays_the_scenarios() {
        let text = format!(
            "{MINIMAL}\n[mismatch]\nseed = 3\ntheta_top_rel = 0.03\ntheta_res_rel = 0.02\n"
        );
        let s = Scenario::from_toml_str(&text).unwrap();
        assert_eq!(s.plant, PlantParams::default());
        let drawn = s.plant_params();
        assert_ne!(drawn, s.plant);
        let (base, off) = (quiet(MINIMAL), quiet(&text));
        assert!(off[0].wells[0].q_l_lpm != base[0].wells[0].q_l_lpm);
        assert_eq!(
            s.first_fault(),
            None,
            "a mismatch is not a fault of the run"
        );
        let e =
            Scenario::from_toml_str(&format!("{MINIMAL}\n[mismatch]\nseed = 3\nmu_rel = 2.0\n"))
                .unwrap_err()
                .to_string();
        assert!(e.contains("mismatch.mu_rel"), "{e}");
    }

    #[test]
    fn command_json_shape() {
        let c: Command =
            serde_json::from_str(r#"{"kind":"valve_ramp","well":3,"v_o":0.3,"duration_s":60}"#)
                .unwrap();
        assert_eq!(
            c,
            Command::ValveRamp {
                well: 3,
                v_o: 0.3,
                duration_s: 60.0
            }
        );
    }
}
