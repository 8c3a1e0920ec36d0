//! The dashboard's server-side state: a scrolling window of what crossed the bus, so that a
//! page (or a reload of it) gets the whole window back at once, then live updates.
//!
//! Everything is placed on one time axis `x` [s of plant time]. A plant restart begins its
//! `t_s` at 0 again; the window continues the axis after the previous run (`x = offset + t_s`)
//! and marks the restart, so that a restart never folds the charts back onto themselves.
//!
//! The window holds updates already serialised as JSON (what the page is sent), trimmed to
//! `window_s` behind the newest `x`. Optimiser decisions (`twin/decision`) are updates on the
//! same axis, so a page that joins late gets the window's decisions in its snapshot. Pure
//! logic: no IO, tested below.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

use bus::msg::{
    Cognitive, CognitiveEvent, Decision, DecisionAction, KeyCounters, Meas, ObjectiveBand,
    PlantEvent, PlantStatus, Pred, RetrainRequest, TargetPred, Tracker, TwinStatus, WellMeas,
};
use serde::Serialize;

use crate::shared::posterior_header::PosteriorInfo;

/// Gap [s] left on the axis between the last sample of a run and the first of the next.
const RESTART_GAP_S: f64 = 1.0;
/// Runs whose offsets are remembered (late messages of an older run are dropped).
const MAX_RUNS: usize = 32;

/// What a marker on the time axis stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MarkerKind {
    /// The tracker fired (drift detected).
    Drift,
    /// The cognitive node identified the drift source.
    Source,
    /// Online learning was requested.
    Retrain,
    /// A new posterior is serving.
    Swap,
    /// A pushed posterior was refused.
    Rejected,
    /// The plant restarted (a new run id).
    Restart,
    /// The twin flagged a gap in the measurements.
    Gap,
    /// The sensor check isolated a sensor, or trusts it again.
    Sensor,
}

/// A moment marked on the time axis of every chart.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Marker {
    /// Position on the axis [s of plant time].
    pub x: f64,
    /// What it is.
    pub kind: MarkerKind,
    /// Text shown with it.
    pub label: String,
}

/// One update sent to pages, tagged with `type` (web/src/dash.js reads the same names).
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Update<'a> {
    /// A plant sample.
    Meas {
        x: f64,
        run_id: &'a str,
        seq: u64,
        t_s: f64,
        p_pump_bar: f64,
        wells: &'a [WellMeas],
    },
    /// A twin prediction.
    Pred {
        x: f64,
        seq: u64,
        posterior_version: u64,
        gap: bool,
        targets: &'a [TargetPred],
    },
    /// The cognitive tracker and node.
    Cognitive {
        x: f64,
        seq: u64,
        state: &'a str,
        posterior_version: u64,
        trackers: &'a [Tracker],
        events: &'a [CognitiveEvent],
    },
    /// A gas-allocation decision of the optimiser (`twin/decision`).
    Decision {
        x: f64,
        seq: u64,
        t_s: f64,
        posterior_version: u64,
        members: u32,
        action: DecisionAction,
        reason: &'a str,
        node_state: &'a str,
        q_g_slpm: &'a [f64],
        optimum_q_g_slpm: Option<&'a [f64]>,
        expected: Option<ObjectiveBand>,
        optimum_expected: Option<ObjectiveBand>,
        measured_objective: Option<f64>,
        active_constraints: &'a [String],
        sent: bool,
        solve_ms: f64,
        curves_ms: f64,
        referenced_wells: &'a [u32],
    },
    /// A marker on the time axis.
    Marker(&'a Marker),
    /// The posterior in force changed.
    Posterior(&'a PosteriorInfo),
}

/// The plant's and twin's latest status and this dashboard's own bus counters.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StatusView {
    /// Last `plant/status` seen.
    pub plant: Option<PlantStatus>,
    /// Scenario of the current run, from its `started` event.
    pub plant_scenario: Option<String>,
    /// Result of the last command (`cmd_accepted` / `cmd_rejected`).
    pub last_cmd: Option<PlantEvent>,
    /// Last `twin/status` seen.
    pub twin: Option<TwinStatus>,
    /// The moves a live source in confirm mode holds for an operator's approval, as last
    /// announced (`cmd_pending`), until answered or the run ends.
    pub pending_moves: Vec<PendingMove>,
    /// This dashboard's decoder counters per key.
    pub counters: Vec<KeyCounters>,
    /// Messages received on `gaslift/<site>/**` since the dashboard started.
    pub messages: u64,
    /// Age of the newest message per source [ms], `null` when never seen.
    pub age_ms: Ages,
    /// Why there is no bus yet ("waiting for the bus (tcp/127.0.0.1:7447)"); `null` once
    /// connected.
    pub bus_waiting: Option<String>,
    /// The band as a prediction interval over the last [`BAND_SAMPLES`] measured samples of
    /// each target (the posterior panel shows it beside the coverage).
    pub band: Vec<BandView>,
}

/// A move waiting for an operator's approval (`plant/status` `cmd_pending`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PendingMove {
    /// The command's id, to approve by.
    pub id: String,
    /// The setpoint it moves.
    pub setpoint: String,
    /// The value it asks for, in the unit its name says.
    pub value: f64,
    /// Seconds left before it expires, when it was last announced.
    pub expires_in_s: f64,
}

/// Samples the posterior panel's band scores are taken over.
pub const BAND_SAMPLES: usize = 600;

/// One target's band over the last [`BAND_SAMPLES`] samples.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BandView {
    pub target: String,
    pub n: usize,
    pub coverage: f64,
    pub mean_width: f64,
    /// Mean interval score at `alpha` (lower is better; a wide band cannot improve it).
    pub interval_score: f64,
    pub alpha: f64,
}

/// Running sums over the last [`BAND_SAMPLES`] of one target: (width, score, inside) each.
#[derive(Debug, Default)]
struct BandRoll {
    last: VecDeque<(f64, f64, bool)>,
    width: f64,
    score: f64,
    inside: usize,
}

impl BandRoll {
    fn add(&mut self, width: f64, score: f64, inside: bool) {
        self.last.push_back((width, score, inside));
        self.width += width;
        self.score += score;
        self.inside += usize::from(inside);
        if self.last.len() > BAND_SAMPLES
            && let Some((w, sc, i)) = self.last.pop_front()
        {
            self.width -= w;
            self.score -= sc;
            self.inside -= usize::from(i);
        }
    }
}

/// Age of the newest message per source [ms].
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Ages {
    pub meas: Option<u64>,
    pub pred: Option<u64>,
    pub cognitive: Option<u64>,
    pub plant_status: Option<u64>,
    pub twin_status: Option<u64>,
    pub decision: Option<u64>,
}

/// The scrolling window.
#[derive(Debug)]
pub struct Window {
    window_s: f64,
    /// `(x, json)` in arrival order; `x` is non-decreasing except for late messages.
    items: VecDeque<(f64, Arc<str>)>,
    /// Axis offset per plant run, most recent last.
    runs: Vec<(String, f64)>,
    /// Newest `x` seen.
    max_x: f64,
    posterior: Option<PosteriorInfo>,
    /// Swap versions already marked (a swap is seen both on `twin/posterior` and as a
    /// cognitive `swapped` event).
    marked_swap: u64,
    /// Retrain request ids already marked (seen on `twin/retrain` and as cognitive events).
    marked_retrain: VecDeque<String>,
    /// Latest statuses (the counters and ages are filled in by the caller).
    pub status: StatusView,
    bands: BTreeMap<String, BandRoll>,
}

impl Window {
    /// An empty window keeping `window_s` seconds of plant time.
    pub fn new(window_s: f64) -> Self {
        Self {
            window_s,
            items: VecDeque::new(),
            runs: Vec::new(),
            max_x: 0.0,
            posterior: None,
            marked_swap: 0,
            marked_retrain: VecDeque::new(),
            status: StatusView::default(),
            bands: BTreeMap::new(),
        }
    }

    /// The newest position on the axis [s].
    pub fn max_x(&self) -> f64 {
        self.max_x
    }

    /// Updates held.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether nothing is held.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// The posterior in force, if known.
    pub fn posterior(&self) -> Option<&PosteriorInfo> {
        self.posterior.as_ref()
    }

    /// Axis position of `t_s` in `run_id`; a new run continues the axis after the newest
    /// point and emits a restart marker. A run so old it was forgotten counts as new.
    fn x_of(&mut self, run_id: &str, t_s: f64, out: &mut Vec<Arc<str>>) -> f64 {
        if let Some((_, off)) = self.runs.iter().find(|(r, _)| r == run_id) {
            return off + t_s;
        }
        let first = self.runs.is_empty();
        let off = if first {
            0.0
        } else {
            self.max_x + RESTART_GAP_S - t_s
        };
        self.runs.push((run_id.to_string(), off));
        if self.runs.len() > MAX_RUNS {
            self.runs.remove(0);
        }
        if !first {
            let short: String = run_id.chars().take(8).collect();
            self.mark(
                off + t_s,
                MarkerKind::Restart,
                format!("plant restart (run {short})"),
                out,
            );
        }
        off + t_s
    }

    fn push(&mut self, x: f64, json: String, out: &mut Vec<Arc<str>>) {
        let json: Arc<str> = json.into();
        if x > self.max_x {
            self.max_x = x;
        }
        self.items.push_back((x, Arc::clone(&json)));
        out.push(json);
        self.trim();
    }

    fn trim(&mut self) {
        let keep_from = self.max_x - self.window_s;
        // Late messages may sit behind newer ones: pop from the front while the front is old,
        // which keeps the deque bounded by the window (plus a few stragglers).
        while let Some((x, _)) = self.items.front() {
            if *x < keep_from {
                self.items.pop_front();
            } else {
                break;
            }
        }
    }

    fn mark(&mut self, x: f64, kind: MarkerKind, label: String, out: &mut Vec<Arc<str>>) {
        let m = Marker { x, kind, label };
        let json = to_json(&Update::Marker(&m));
        self.push(x, json, out);
    }

    /// Add a measurement; returns the updates to broadcast.
    pub fn on_meas(&mut self, m: &Meas) -> Vec<Arc<str>> {
        let mut out = Vec::new();
        let x = self.x_of(&m.run_id, m.t_s, &mut out);
        let json = to_json(&Update::Meas {
            x,
            run_id: &m.run_id,
            seq: m.seq,
            t_s: m.t_s,
            p_pump_bar: m.p_pump_bar,
            wells: &m.wells,
        });
        self.push(x, json, &mut out);
        out
    }

    /// Add a prediction.
    pub fn on_pred(&mut self, p: &Pred) -> Vec<Arc<str>> {
        let mut out = Vec::new();
        let x = self.x_of(&p.run_id, p.t_s, &mut out);
        if p.gap {
            self.mark(
                x,
                MarkerKind::Gap,
                "twin: gap in measurements".into(),
                &mut out,
            );
        }
        let json = to_json(&Update::Pred {
            x,
            seq: p.seq,
            posterior_version: p.posterior_version,
            gap: p.gap,
            targets: &p.targets,
        });
        self.push(x, json, &mut out);
        self.score_band(p);
        out
    }

    /// Fold one prediction's measured targets into the panel's band scores.
    fn score_band(&mut self, p: &Pred) {
        let alpha = twin_core::band::DEFAULT_ALPHA;
        for t in &p.targets {
            let Some(y) = t.measured.filter(|y| y.is_finite()) else {
                continue;
            };
            if !(t.lower.is_finite() && t.upper.is_finite()) {
                continue;
            }
            let score = twin_core::band::interval_score(y, t.lower, t.upper, alpha);
            let inside = y >= t.lower && y <= t.upper;
            self.bands
                .entry(t.name.clone())
                .or_default()
                .add(t.upper - t.lower, score, inside);
        }
    }

    /// The panel's band scores now (built when a status goes out, not per prediction).
    pub fn band_view(&self) -> Vec<BandView> {
        let alpha = twin_core::band::DEFAULT_ALPHA;
        self.bands
            .iter()
            .map(|(name, r)| {
                let n = r.last.len().max(1) as f64;
                BandView {
                    target: name.clone(),
                    n: r.last.len(),
                    coverage: r.inside as f64 / n,
                    mean_width: r.width / n,
                    interval_score: r.score / n,
                    alpha,
                }
            })
            .collect()
    }

    /// Add a cognitive message; its events become markers.
    pub fn on_cognitive(&mut self, c: &Cognitive) -> Vec<Arc<str>> {
        let mut out = Vec::new();
        let x = self.x_of(&c.run_id, c.t_s, &mut out);
        for e in &c.events {
            match e {
                CognitiveEvent::Drift { targets } => self.mark(
                    x,
                    MarkerKind::Drift,
                    format!("drift: {}", targets.join(", ")),
                    &mut out,
                ),
                CognitiveEvent::SourceIdentified {
                    variable, estimate, ..
                } => self.mark(
                    x,
                    MarkerKind::Source,
                    format!("source: {variable} = {estimate:.4}"),
                    &mut out,
                ),
                CognitiveEvent::RetrainRequested { request_id } => {
                    self.mark_retrain(x, request_id, &mut out)
                }
                CognitiveEvent::Swapped { version } => self.mark_swap(x, *version, &mut out),
                CognitiveEvent::Rejected { version, reason } => self.mark(
                    x,
                    MarkerKind::Rejected,
                    format!("rejected v{version}: {reason}"),
                    &mut out,
                ),
                CognitiveEvent::SensorFault { sensor, check, .. } => self.mark(
                    x,
                    MarkerKind::Sensor,
                    format!("sensor {sensor} isolated: {check}"),
                    &mut out,
                ),
                CognitiveEvent::SensorCleared { sensor } => self.mark(
                    x,
                    MarkerKind::Sensor,
                    format!("sensor {sensor} trusted again"),
                    &mut out,
                ),
                CognitiveEvent::Note { .. } | CognitiveEvent::Transition { .. } => {}
            }
        }
        let json = to_json(&Update::Cognitive {
            x,
            seq: c.seq,
            state: &c.state,
            posterior_version: c.posterior_version,
            trackers: &c.trackers,
            events: &c.events,
        });
        self.push(x, json, &mut out);
        out
    }

    /// Add an optimiser decision (a point of the decision charts, and the latest decision).
    pub fn on_decision(&mut self, d: &Decision) -> Vec<Arc<str>> {
        let mut out = Vec::new();
        let x = self.x_of(&d.run_id, d.t_s, &mut out);
        let json = to_json(&Update::Decision {
            x,
            seq: d.seq,
            t_s: d.t_s,
            posterior_version: d.posterior_version,
            members: d.members,
            action: d.action,
            reason: &d.reason,
            node_state: &d.node_state,
            q_g_slpm: &d.q_g_slpm,
            optimum_q_g_slpm: d.optimum_q_g_slpm.as_deref(),
            expected: d.expected,
            optimum_expected: d.optimum_expected,
            measured_objective: d.measured_objective,
            active_constraints: &d.active_constraints,
            sent: d.sent,
            solve_ms: d.solve_ms,
            curves_ms: d.curves_ms,
            referenced_wells: &d.referenced_wells,
        });
        self.push(x, json, &mut out);
        out
    }

    /// A retrain request on `twin/retrain`.
    pub fn on_retrain(&mut self, r: &RetrainRequest) -> Vec<Arc<str>> {
        let mut out = Vec::new();
        let x = self.x_of(&r.run_id, r.t_s, &mut out);
        self.mark_retrain(x, &r.request_id, &mut out);
        out
    }

    fn mark_retrain(&mut self, x: f64, id: &str, out: &mut Vec<Arc<str>>) {
        if self.marked_retrain.iter().any(|r| r == id) {
            return;
        }
        self.marked_retrain.push_back(id.to_string());
        if self.marked_retrain.len() > 64 {
            self.marked_retrain.pop_front();
        }
        self.mark(
            x,
            MarkerKind::Retrain,
            format!("retrain requested ({id})"),
            out,
        );
    }

    fn mark_swap(&mut self, x: f64, version: u64, out: &mut Vec<Arc<str>>) {
        if version <= self.marked_swap {
            return;
        }
        self.marked_swap = version;
        self.mark(
            x,
            MarkerKind::Swap,
            format!("posterior v{version} swapped in"),
            out,
        );
    }

    /// The twin announced the posterior it serves (`twin/posterior` put). A version other
    /// than the one in force is a swap: marked, and the posterior panel updated. The first
    /// one seen is in force without a marker (it was not swapped in under our eyes).
    pub fn on_posterior(&mut self, mut info: PosteriorInfo, now_unix_ms: u64) -> Vec<Arc<str>> {
        let mut out = Vec::new();
        if let Some(p) = self.posterior.as_mut()
            && p.version == info.version
        {
            // The version in force, known so far only from twin/status (no dtype, targets or
            // provenance): fill in the details, keep when it came in, mark nothing.
            if p.dtype.is_empty() && !info.dtype.is_empty() {
                info.since_x = p.since_x;
                info.since_unix_ms = p.since_unix_ms;
                out.push(to_json(&Update::Posterior(&info)).into());
                *p = info;
            }
            return out;
        }
        let x = self.max_x;
        if self.posterior.is_some() {
            self.mark_swap(x, info.version, &mut out);
        } else {
            self.marked_swap = self.marked_swap.max(info.version);
        }
        info.since_x = x;
        info.since_unix_ms = now_unix_ms;
        out.push(to_json(&Update::Posterior(&info)).into());
        self.posterior = Some(info);
        out
    }

    /// Plant status: kept for the status panel; a command result is remembered.
    pub fn on_plant_status(&mut self, s: PlantStatus) {
        match &s.event {
            PlantEvent::Started { scenario, .. }
            | PlantEvent::Heartbeat {
                scenario: Some(scenario),
                ..
            } => self.status.plant_scenario = Some(scenario.clone()),
            PlantEvent::CmdAccepted { id } | PlantEvent::CmdRejected { id, .. } => {
                self.status.pending_moves.retain(|m| &m.id != id);
                self.status.last_cmd = Some(s.event.clone())
            }
            PlantEvent::CmdPending {
                id,
                setpoint,
                value,
                expires_in_s,
            } => {
                let m = PendingMove {
                    id: id.clone(),
                    setpoint: setpoint.clone(),
                    value: *value,
                    expires_in_s: *expires_in_s,
                };
                match self.status.pending_moves.iter_mut().find(|p| &p.id == id) {
                    Some(p) => *p = m,
                    None => self.status.pending_moves.push(m),
                }
            }
            PlantEvent::Stopped { .. } | PlantEvent::Failed { .. } => {
                self.status.pending_moves.clear()
            }
            _ => {}
        }
        if matches!(s.event, PlantEvent::Started { .. }) {
            self.status.pending_moves.clear();
        }
        self.status.plant = Some(s);
    }

    /// Twin status: kept; without an announcement it also tells the version and K in force.
    pub fn on_twin_status(&mut self, s: TwinStatus, now_unix_ms: u64) -> Vec<Arc<str>> {
        let mut out = Vec::new();
        let known = self.posterior.as_ref().map(|p| p.version);
        if known.is_none_or(|v| s.posterior_version > v) && s.posterior_version > 0 {
            let info = PosteriorInfo {
                version: s.posterior_version,
                k: u64::from(s.ensemble_size),
                dtype: String::new(),
                targets: Vec::new(),
                provenance: serde_json::Value::Null,
                since_x: 0.0,
                since_unix_ms: 0,
                signature: String::new(),
            };
            out = self.on_posterior(info, now_unix_ms);
        }
        // The status repeats the summary of the posterior in force: a late joiner learns its
        // dtype, targets and provenance without having seen the announcement.
        if let Some(sum) = &s.posterior
            && let Some(p) = self.posterior.as_ref()
            && p.version == s.posterior_version
            && p.dtype.is_empty()
        {
            let info = PosteriorInfo {
                version: p.version,
                k: p.k,
                dtype: sum.dtype.clone(),
                targets: sum.targets.clone(),
                provenance: sum.provenance.clone(),
                since_x: p.since_x,
                since_unix_ms: p.since_unix_ms,
                signature: format!("{}, as the twin reports it", sum.signature),
            };
            out.extend(self.on_posterior(info, now_unix_ms));
        }
        self.status.twin = Some(s);
        out
    }

    /// Everything a new page needs: the window's updates in order and the latest panels, as
    /// one JSON object `{"type":"snapshot", ...}`.
    pub fn snapshot_json(&self) -> String {
        let mut s =
            String::with_capacity(64 + self.items.iter().map(|(_, j)| j.len() + 1).sum::<usize>());
        s.push_str(r#"{"type":"snapshot","window_s":"#);
        s.push_str(&json_num(self.window_s));
        s.push_str(r#","posterior":"#);
        s.push_str(&serde_json::to_string(&self.posterior).unwrap_or_else(|_| "null".into()));
        s.push_str(r#","status":"#);
        s.push_str(&self.status_json());
        s.push_str(r#","items":["#);
        for (i, (_, j)) in self.items.iter().enumerate() {
            if i > 0 {
                s.push(',');
            }
            s.push_str(j);
        }
        s.push_str("]}");
        s
    }

    /// The status panel as `{"type":"status", ...}`.
    pub fn status_json(&self) -> String {
        #[derive(Serialize)]
        struct Tagged<'a> {
            r#type: &'static str,
            #[serde(flatten)]
            status: &'a StatusView,
            max_x: f64,
        }
        serde_json::to_string(&Tagged {
            r#type: "status",
            status: &self.status,
            max_x: self.max_x,
        })
        .unwrap_or_else(|_| r#"{"type":"status"}"#.into())
    }
}

fn json_num(v: f64) -> String {
    serde_json::to_string(&v).unwrap_or_else(|_| "null".into())
}

/// Serialise an update. The bus decoder has already refused non-finite numbers, so this
/// cannot fail on data from the bus; a failure would be a bug, reported as an `error` update.
fn to_json(u: &Update<'_>) -> String {
    serde_json::to_string(u).unwrap_or_else(|e| {
        serde_json::json!({"type": "error", "reason": format!("serialising an update: {e}")})
            .to_string()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::msg::BusMessage;

    fn meas(run: &str, seq: u64) -> Meas {
        bus::testing::meas(run, seq, 1)
    }

    fn xs(w: &Window) -> Vec<f64> {
        w.items.iter().map(|(x, _)| *x).collect()
    }

    #[test]
    fn window_keeps_only_window_s_of_plant_time() {
        let mut w = Window::new(10.0);
        for k in 0..100 {
            w.on_meas(&meas("a", k));
        }
        let x = xs(&w);
        assert_eq!(x.first().copied(), Some(89.0));
        assert_eq!(x.last().copied(), Some(99.0));
        assert_eq!(w.len(), 11);
    }

    #[test]
    fn a_late_joiner_learns_the_posterior_and_scenario_from_periodic_status() {
        let mut w = Window::new(1000.0);
        let status = |posterior| TwinStatus {
            schema_version: 1,
            twin_run_id: "t".into(),
            plant_run_id: "r".into(),
            seq: 9,
            posterior_version: 3,
            ensemble_size: 50,
            samples_in: 10,
            preds_out: 9,
            gaps: 0,
            pushes_accepted: 2,
            pushes_rejected: 0,
            step_latency: bus::msg::LatencyStats::default(),
            counters: vec![],
            posterior,
        };
        // An older twin's status (no summary): version and K only.
        w.on_twin_status(status(None), 1);
        assert_eq!(w.posterior.as_ref().unwrap().dtype, "");
        // The summary fills in dtype, targets and provenance, without a swap marker.
        let sum = bus::msg::PosteriorSummary {
            dtype: "F32".into(),
            targets: vec!["well1.q_l_lpm".into()],
            provenance: serde_json::json!({"retrain_request_id": "rq-1"}),
            signature: "signed by key 0707…".into(),
        };
        let out = w.on_twin_status(status(Some(sum)), 2);
        let p = w.posterior.as_ref().unwrap();
        assert_eq!((p.version, p.dtype.as_str()), (3, "F32"));
        assert_eq!(p.provenance["retrain_request_id"], "rq-1");
        assert!(out.iter().all(|u| !u.contains("swapped in")), "{out:?}");
        // The plant's heartbeat names the scenario for a dashboard that missed `started`.
        w.on_plant_status(PlantStatus {
            schema_version: 1,
            run_id: "r".into(),
            seq: 9,
            t_s: 9.0,
            event: bus::msg::PlantEvent::Heartbeat {
                samples_published: 10,
                sim_rate: 1.0,
                scenario: Some("scenarios/scenario1.toml".into()),
            },
            counters: vec![],
        });
        assert_eq!(
            w.status.plant_scenario.as_deref(),
            Some("scenarios/scenario1.toml")
        );
    }

    #[test]
    fn restart_continues_the_axis_and_is_marked() {
        let mut w = Window::new(1000.0);
        for k in 0..5 {
            w.on_meas(&meas("a", k));
        }
        let out = w.on_meas(&meas("b", 0));
        // The restart marker, then the sample, both one gap after the last point of run a.
        assert_eq!(out.len(), 2);
        assert!(out[0].contains(r#""kind":"restart""#), "{}", out[0]);
        assert!(out[1].contains(r#""x":5.0"#), "{}", out[1]);
        // A late prediction of run a still lands on run a's part of the axis.
        let p = Pred {
            schema_version: 1,
            run_id: "a".into(),
            seq: 4,
            t_s: 4.0,
            posterior_version: 1,
            gap: false,
            targets: vec![],
        };
        let out = w.on_pred(&p);
        assert!(out[0].contains(r#""x":4.0"#), "{}", out[0]);
        assert_eq!(w.max_x(), 5.0);
    }

    #[test]
    fn swaps_are_marked_once_and_the_first_posterior_is_not_a_swap() {
        let mut w = Window::new(100.0);
        w.on_meas(&meas("a", 3));
        let info = |v| PosteriorInfo {
            version: v,
            k: 8,
            dtype: "F64".into(),
            targets: vec![],
            provenance: serde_json::Value::Null,
            since_x: 0.0,
            since_unix_ms: 0,
            signature: String::new(),
        };
        let out = w.on_posterior(info(1), 10);
        assert_eq!(out.len(), 1);
        assert!(out[0].contains(r#""type":"posterior""#));
        let out = w.on_posterior(info(2), 20);
        assert_eq!(out.len(), 2);
        assert!(
            out[0].contains(r#""kind":"swap""#) && out[0].contains("v2"),
            "{}",
            out[0]
        );
        assert_eq!(
            w.posterior().map(|p| (p.version, p.since_x)),
            Some((2, 3.0))
        );
        // The same swap reported as a cognitive event is not marked again.
        let c = Cognitive {
            schema_version: Cognitive::SCHEMA_VERSION,
            run_id: "a".into(),
            seq: 4,
            t_s: 4.0,
            posterior_version: 2,
            state: "refractory".into(),
            trackers: vec![],
            events: vec![
                CognitiveEvent::Swapped { version: 2 },
                CognitiveEvent::RetrainRequested {
                    request_id: "r1".into(),
                },
            ],
            clock_held: false,
            isolated_sensors: Vec::new(),
        };
        let out = w.on_cognitive(&c);
        assert_eq!(out.len(), 2, "{out:?}");
        assert!(out[0].contains(r#""kind":"retrain""#));
        assert!(out[1].contains(r#""type":"cognitive""#));
        let snap = w.snapshot_json();
        let v: serde_json::Value = serde_json::from_str(&snap).unwrap();
        assert_eq!(v["posterior"]["version"], 2);
        let kinds: Vec<&str> = v["items"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|i| i["kind"].as_str())
            .collect();
        assert_eq!(kinds, ["swap", "retrain"]);
    }

    #[test]
    fn decisions_join_the_run_axis_and_the_snapshot() {
        let mut w = Window::new(100.0);
        for k in 0..5 {
            w.on_meas(&meas("a", k));
        }
        let band = ObjectiveBand {
            mean: 300.0,
            std: 4.0,
            lower: 292.0,
            upper: 307.0,
            risk_adjusted: 296.0,
        };
        let d = Decision {
            schema_version: Decision::SCHEMA_VERSION,
            run_id: "a".into(),
            seq: 3,
            t_s: 3.0,
            posterior_version: 1,
            members: 8,
            action: DecisionAction::Moved,
            reason: "improves the risk-adjusted objective".into(),
            node_state: "monitoring".into(),
            q_g_slpm: vec![2.0, 2.5, 3.0],
            optimum_q_g_slpm: Some(vec![2.0, 2.5, 3.0]),
            expected: Some(band),
            optimum_expected: None,
            measured_objective: Some(301.5),
            active_constraints: vec!["gas_limit".into()],
            sent: true,
            solve_ms: 1.5,
            curves_ms: 0.0,
            referenced_wells: vec![3],
        };
        let out = w.on_decision(&d);
        assert_eq!(out.len(), 1, "{out:?}");
        let v: serde_json::Value = serde_json::from_str(&out[0]).unwrap();
        assert_eq!(v["type"], "decision");
        assert_eq!(v["x"], 3.0);
        assert_eq!(v["action"], "moved");
        assert_eq!(v["q_g_slpm"][2], 3.0);
        assert_eq!(v["expected"]["lower"], 292.0);
        assert!(v["optimum_expected"].is_null());
        assert_eq!(v["active_constraints"][0], "gas_limit");
        assert_eq!(v["referenced_wells"][0], 3);
        // A late-joining page gets it in the snapshot.
        let snap: serde_json::Value = serde_json::from_str(&w.snapshot_json()).unwrap();
        let n = snap["items"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|i| i["type"] == "decision")
            .count();
        assert_eq!(n, 1);
    }
}
