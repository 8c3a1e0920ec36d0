//! What a scenario run saw, and the scorecard computed from it (pure: the runner collects,
//! this module judges). Also the trace files the figure script reads (`trace.csv`,
//! `events.json`, formats in docs/SCENARIOS.md).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use bus::msg::{Cognitive, CognitiveEvent, Meas, Pred};
use serde::Serialize;

/// Schema version of `scorecard.json` (2: `band`, the band as a prediction interval).
pub const SCORECARD_SCHEMA_VERSION: u32 = 3;

/// Schema version of `events.json`, whose form has not changed since 1 (it once followed the
/// scorecard's version, and `scenario-figure` then refused every run's events).
pub const EVENTS_SCHEMA_VERSION: u32 = 1;

/// Coverage over the last MH samples that counts as recovered (issue #6: 95 %).
pub const RECOVERED_COVERAGE: f64 = 0.95;

/// One target's prediction at one sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TargetRow {
    pub measured: Option<f64>,
    pub mean: f64,
    pub lower: f64,
    pub upper: f64,
    pub frozen: Option<f64>,
    pub inside: Option<bool>,
}

/// Everything known about one sample.
#[derive(Debug, Clone, Default)]
pub struct Row {
    pub seq: u64,
    pub t_s: f64,
    pub meas: Option<Meas>,
    pub posterior_version: Option<u64>,
    pub targets: BTreeMap<String, TargetRow>,
    /// Tracker per target: (Z, threshold).
    pub trackers: BTreeMap<String, (u32, u32)>,
}

/// A cognitive event as the figure and the scorecard see it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TraceEvent {
    pub seq: u64,
    pub t_s: f64,
    /// Wall time since the run started when the collector saw it [s].
    pub wall_s: f64,
    /// drift, source_identified, retrain_requested, swapped, rejected, failed, note,
    /// transition, sensor_fault, sensor_cleared.
    pub kind: String,
    pub text: String,
    /// The well, for source_identified.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub well: Option<u32>,
    /// The estimate, for source_identified; the version, for swapped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub value: Option<f64>,
    /// The request id, for retrain_requested.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
    /// The sensor and the check that tripped, for sensor_fault (the sensor, for
    /// sensor_cleared).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor: Option<(String, String)>,
}

/// The run as collected, in seq order.
#[derive(Debug, Default)]
pub struct Trace {
    pub rows: BTreeMap<u64, Row>,
    pub events: Vec<TraceEvent>,
    /// Target names in the order of the posterior.
    pub target_names: Vec<String>,
}

impl Trace {
    fn row(&mut self, seq: u64, t_s: f64) -> &mut Row {
        let r = self.rows.entry(seq).or_default();
        r.seq = seq;
        r.t_s = t_s;
        r
    }

    pub fn add_meas(&mut self, m: &Meas) {
        self.row(m.seq, m.t_s).meas = Some(m.clone());
    }

    pub fn add_pred(&mut self, p: &Pred) {
        if self.target_names.is_empty() {
            self.target_names = p.targets.iter().map(|t| t.name.clone()).collect();
        }
        let r = self.row(p.seq, p.t_s);
        r.posterior_version = Some(p.posterior_version);
        for t in &p.targets {
            r.targets.insert(
                t.name.clone(),
                TargetRow {
                    measured: t.measured,
                    mean: t.mean,
                    lower: t.lower,
                    upper: t.upper,
                    frozen: t.frozen_mean,
                    inside: t.inside,
                },
            );
        }
    }

    pub fn add_cognitive(&mut self, c: &Cognitive, wall_s: f64) {
        let r = self.row(c.seq, c.t_s);
        for t in &c.trackers {
            r.trackers.insert(t.name.clone(), (t.outside, t.threshold));
        }
        for e in &c.events {
            let mut ev = TraceEvent {
                seq: c.seq,
                t_s: c.t_s,
                wall_s,
                kind: String::new(),
                text: String::new(),
                well: None,
                value: None,
                request_id: None,
                sensor: None,
            };
            match e {
                CognitiveEvent::Drift { targets } => {
                    ev.kind = "drift".into();
                    ev.text = format!("drift: {}", targets.join(", "));
                }
                CognitiveEvent::SourceIdentified {
                    well,
                    variable,
                    estimate,
                } => {
                    ev.kind = "source_identified".into();
                    ev.text = format!("{variable} = {estimate:.3}");
                    ev.well = Some(*well);
                    ev.value = Some(*estimate);
                }
                CognitiveEvent::RetrainRequested { request_id } => {
                    ev.kind = "retrain_requested".into();
                    ev.text = format!("retrain {request_id}");
                    ev.request_id = Some(request_id.clone());
                }
                CognitiveEvent::Swapped { version } => {
                    ev.kind = "swapped".into();
                    ev.text = format!("posterior v{version}");
                    ev.value = Some(*version as f64);
                }
                CognitiveEvent::Rejected { version, reason } => {
                    ev.kind = "rejected".into();
                    ev.text = format!("v{version} rejected: {reason}");
                }
                CognitiveEvent::Transition { from, to, reason } => {
                    ev.kind = if to == "tracking" && from == "training" {
                        "failed".into()
                    } else {
                        "transition".into()
                    };
                    ev.text = format!("{from} -> {to}: {reason}");
                }
                CognitiveEvent::SensorFault {
                    sensor,
                    check,
                    detail,
                } => {
                    ev.kind = "sensor_fault".into();
                    ev.text = format!("{sensor} isolated ({check}): {detail}");
                    ev.sensor = Some((sensor.clone(), check.clone()));
                }
                CognitiveEvent::SensorCleared { sensor } => {
                    ev.kind = "sensor_cleared".into();
                    ev.text = format!("{sensor} trusted again");
                    ev.sensor = Some((sensor.clone(), String::new()));
                }
                CognitiveEvent::Note { text } => {
                    ev.kind = "note".into();
                    ev.text = text.clone();
                }
            }
            self.events.push(ev);
        }
    }

    /// Write `trace.csv` (one row per sample, unit-named columns).
    pub fn write_csv(&self, path: &Path) -> anyhow::Result<()> {
        let mut s = String::from("seq,t_s,posterior_version,p_pump_bar");
        for i in 1..=3 {
            // The valve opening is the virtual plant's ground truth (scoring and figures only),
            // named so in the column.
            let _ = write!(s, ",well{i}_q_g_slpm,truth_well{i}_v_o");
        }
        let prefixes: Vec<String> = self
            .target_names
            .iter()
            .map(|n| n.replace('.', "_"))
            .collect();
        for p in &prefixes {
            for c in [
                "measured",
                "mean",
                "lower",
                "upper",
                "frozen",
                "z",
                "threshold",
            ] {
                let _ = write!(s, ",{p}_{c}");
            }
        }
        s.push('\n');
        let opt = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:e}"));
        for r in self.rows.values() {
            let _ = write!(
                s,
                "{},{},{},{}",
                r.seq,
                r.t_s,
                r.posterior_version.map_or(String::new(), |v| v.to_string()),
                opt(r.meas.as_ref().map(|m| m.p_pump_bar))
            );
            for i in 0..3 {
                let w = r.meas.as_ref().and_then(|m| m.wells.get(i));
                let truth = r
                    .meas
                    .as_ref()
                    .and_then(|m| m.truth.as_ref())
                    .and_then(|t| t.wells.get(i));
                let _ = write!(
                    s,
                    ",{},{}",
                    opt(w.map(|w| w.q_g_slpm)),
                    opt(truth.map(|w| w.v_o))
                );
            }
            for name in &self.target_names {
                let t = r.targets.get(name);
                let z = r.trackers.get(name);
                let _ = write!(
                    s,
                    ",{},{},{},{},{},{},{}",
                    opt(t.and_then(|t| t.measured)),
                    opt(t.map(|t| t.mean)),
                    opt(t.map(|t| t.lower)),
                    opt(t.map(|t| t.upper)),
                    opt(t.and_then(|t| t.frozen)),
                    z.map_or(String::new(), |z| z.0.to_string()),
                    z.map_or(String::new(), |z| z.1.to_string()),
                );
            }
            s.push('\n');
        }
        std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
    }

    /// Write `events.json`.
    pub fn write_events(&self, path: &Path) -> anyhow::Result<()> {
        let doc = serde_json::json!({
            "schema_version": EVENTS_SCHEMA_VERSION,
            "events": self.events,
        });
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))
    }
}

/// The fault a scenario injects: the first valve event.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    pub t_s: f64,
    /// 1-based; none for a fault common to all wells (density, friction, temperature).
    pub well: Option<usize>,
}

impl Fault {
    /// The fault of a scenario file: its first event on a fault target or its first
    /// `[[faults]]` entry (none for a no-fault run; operator moves are not faults).
    pub fn of(scenario: &plant_sim::Scenario) -> Option<Self> {
        scenario
            .first_fault()
            .map(|(t_s, well)| Fault { t_s, well })
    }
}

/// The identified source, as the scorecard reports it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Identified {
    pub well: u32,
    pub parameter: String,
    pub estimate: f64,
    pub t_s: f64,
    /// It is the well the scenario degraded.
    pub correct: bool,
}

/// One swap of the run.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SwapRecord {
    pub version: u64,
    pub t_s: f64,
    /// Wall time from the retrain request to the swap [s], if this swap answered one.
    pub retrain_wall_s: Option<f64>,
}

/// MAE per target after the fault.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct MaePair {
    pub twin: f64,
    pub frozen: Option<f64>,
}

/// `scorecard.json`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Scorecard {
    pub schema_version: u32,
    pub scenario: String,
    pub clock: String,
    pub identification: bool,
    /// The degraded well (null for a no-fault run).
    pub well: Option<usize>,
    pub fault_t_s: Option<f64>,
    /// Plant time from the fault to the first drift detection [s].
    pub detection_delay_s: Option<f64>,
    pub identified: Option<Identified>,
    pub retrain_requests: usize,
    pub swaps: Vec<SwapRecord>,
    /// Wall time from the first request to its swap [s].
    pub retrain_wall_s: Option<f64>,
    /// Plant time from the fault until the band again covers at least 95 % of the last MH
    /// samples of the degraded well's targets [s]; 0 if coverage never fell below.
    pub recovery_time_s: Option<f64>,
    /// Coverage of every target before the fault (the whole run without one).
    pub coverage_before_fault: BTreeMap<String, f64>,
    /// Coverage of every target after the first swap.
    pub coverage_after_swap: BTreeMap<String, f64>,
    /// Drift detections before the fault (all of them in a no-fault run).
    pub false_triggers: usize,
    /// Twin and frozen-model MAE per target after the fault.
    pub mae_after_fault: BTreeMap<String, MaePair>,
    pub samples: usize,
    pub wall_s: f64,
    /// The gas-allocation optimiser's score, when it ran (scoring only:
    /// [`crate::scoring::optimizer_score`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub optimizer: Option<crate::scoring::optimizer_score::OptimizerScore>,
    /// Every target's band as a prediction interval: width against the noise and the band
    /// before the fault, the interval score ([`crate::scoring::band_score`]).
    pub band: BTreeMap<String, crate::scoring::band_score::BandScore>,
    /// The sensors the twin's sensor check isolated, in order.
    pub sensor_isolations: Vec<SensorIsolation>,
}

/// The run's sensor isolations (its `sensor_fault` events).
pub fn sensor_isolations(trace: &Trace, fault_t: Option<f64>) -> Vec<SensorIsolation> {
    trace
        .events
        .iter()
        .filter(|e| e.kind == "sensor_fault")
        .filter_map(|e| {
            let (sensor, check) = e.sensor.clone()?;
            Some(SensorIsolation {
                t_s: e.t_s,
                sensor,
                check,
                after_fault_s: fault_t.map(|f| e.t_s - f),
            })
        })
        .collect()
}

/// One isolation of a sensor by the twin's sensor check.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SensorIsolation {
    pub t_s: f64,
    pub sensor: String,
    pub check: String,
    /// Plant time from the fault [s] (negative: before it; null: no fault).
    pub after_fault_s: Option<f64>,
}

fn coverage_of<'a>(rows: impl Iterator<Item = &'a Row>, name: &str) -> Option<f64> {
    let (mut n, mut inside) = (0u64, 0u64);
    for r in rows {
        if let Some(inn) = r.targets.get(name).and_then(|t| t.inside) {
            n += 1;
            inside += u64::from(inn);
        }
    }
    (n > 0).then(|| inside as f64 / n as f64)
}

/// Judge a run.
pub fn scorecard(
    trace: &Trace,
    scenario: &str,
    fault: Option<Fault>,
    mh: usize,
    clock: &str,
    identification: bool,
    wall_s: f64,
) -> Scorecard {
    let fault_t = fault.map(|f| f.t_s);
    let drifts: Vec<&TraceEvent> = trace.events.iter().filter(|e| e.kind == "drift").collect();
    let (false_triggers, detection) = match fault_t {
        Some(ft) => (
            drifts.iter().filter(|e| e.t_s < ft).count(),
            drifts.iter().find(|e| e.t_s >= ft).map(|e| e.t_s - ft),
        ),
        None => (drifts.len(), None),
    };
    let identified = trace
        .events
        .iter()
        .filter(|e| e.kind == "source_identified")
        .find(|e| fault_t.is_none_or(|ft| e.t_s >= ft))
        .map(|e| {
            let well = e.well.unwrap_or(0);
            Identified {
                well,
                parameter: format!("well{well}.v_o"),
                estimate: e.value.unwrap_or(f64::NAN),
                t_s: e.t_s,
                correct: fault.is_some_and(|f| f.well == Some(well as usize)),
            }
        });
    // Swaps, each paired with the latest request before it.
    let mut swaps = Vec::new();
    let mut last_request: Option<f64> = None;
    let mut requests = 0;
    for e in &trace.events {
        match e.kind.as_str() {
            "retrain_requested" => {
                requests += 1;
                last_request = Some(e.wall_s);
            }
            "swapped" => swaps.push(SwapRecord {
                version: e.value.unwrap_or(0.0) as u64,
                t_s: e.t_s,
                retrain_wall_s: last_request.take().map(|w| e.wall_s - w),
            }),
            _ => {}
        }
    }
    let names = &trace.target_names;
    let swaps_t: Vec<f64> = swaps.iter().map(|s| s.t_s).collect();
    let band = crate::scoring::band_score::band_scores(
        trace,
        fault_t,
        &swaps_t,
        crate::scoring::band_score::DEFAULT_ALPHA,
    );
    let rows: Vec<&Row> = trace.rows.values().collect();
    let before = |r: &&Row| fault_t.is_none_or(|ft| r.t_s < ft);
    let coverage_before_fault = names
        .iter()
        .filter_map(|n| {
            Some((
                n.clone(),
                coverage_of(rows.iter().copied().filter(before), n)?,
            ))
        })
        .collect();
    let first_swap = swaps.first().map(|s| s.t_s);
    let coverage_after_swap = match first_swap {
        Some(ts) => names
            .iter()
            .filter_map(|n| {
                let c = coverage_of(rows.iter().copied().filter(|r| r.t_s > ts), n)?;
                Some((n.clone(), c))
            })
            .collect(),
        None => BTreeMap::new(),
    };
    let well_targets: Vec<&String> = match fault {
        Some(f) => names
            .iter()
            .filter(|n| f.well.is_none_or(|w| n.starts_with(&format!("well{w}."))))
            .collect(),
        None => Vec::new(),
    };
    let recovery_time_s = fault.and_then(|f| recovery(&rows, &well_targets, f.t_s, mh));
    let mut mae_after_fault = BTreeMap::new();
    if let Some(ft) = fault_t {
        for n in names {
            let (mut k, mut e, mut kf, mut ef) = (0u64, 0.0, 0u64, 0.0);
            for r in rows.iter().filter(|r| r.t_s >= ft) {
                let Some(t) = r.targets.get(n) else { continue };
                let Some(m) = t.measured else { continue };
                k += 1;
                e += (t.mean - m).abs();
                if let Some(f) = t.frozen {
                    kf += 1;
                    ef += (f - m).abs();
                }
            }
            if k > 0 {
                mae_after_fault.insert(
                    n.clone(),
                    MaePair {
                        twin: e / k as f64,
                        frozen: (kf > 0).then(|| ef / kf as f64),
                    },
                );
            }
        }
    }
    Scorecard {
        schema_version: SCORECARD_SCHEMA_VERSION,
        scenario: scenario.to_string(),
        clock: clock.to_string(),
        identification,
        well: fault.and_then(|f| f.well),
        fault_t_s: fault_t,
        detection_delay_s: detection,
        identified,
        retrain_requests: requests,
        retrain_wall_s: swaps.iter().find_map(|s| s.retrain_wall_s),
        swaps,
        recovery_time_s,
        coverage_before_fault,
        coverage_after_swap,
        false_triggers,
        mae_after_fault,
        samples: rows.len(),
        wall_s,
        optimizer: None,
        band,
        sensor_isolations: sensor_isolations(trace, fault_t),
    }
}

/// Plant time from the fault until the window coverage of every given target is back at
/// [`RECOVERED_COVERAGE`] after having fallen below it; `Some(0)` if it never fell.
fn recovery(rows: &[&Row], targets: &[&String], fault_t: f64, mh: usize) -> Option<f64> {
    if targets.is_empty() {
        return None;
    }
    let mut windows: Vec<std::collections::VecDeque<bool>> =
        vec![Default::default(); targets.len()];
    let mut lost = false;
    for r in rows {
        for (w, name) in windows.iter_mut().zip(targets) {
            if let Some(inn) = r.targets.get(*name).and_then(|t| t.inside) {
                w.push_back(inn);
                while w.len() > mh.max(1) {
                    w.pop_front();
                }
            }
        }
        if r.t_s < fault_t {
            continue;
        }
        let ok = windows.iter().all(|w| {
            !w.is_empty()
                && w.iter().filter(|&&b| b).count() as f64 / w.len() as f64 >= RECOVERED_COVERAGE
        });
        if !ok {
            lost = true;
        } else if lost {
            return Some(r.t_s - fault_t);
        }
    }
    if lost { None } else { Some(0.0) }
}

/// The scorecard as a table, for the terminal.
pub fn format_scorecard(s: &Scorecard) -> String {
    let mut out = String::new();
    let f = |v: Option<f64>, unit: &str| v.map_or("-".to_string(), |x| format!("{x:.1} {unit}"));
    let _ = writeln!(
        out,
        "scorecard {} (clock {}, identification {}):",
        s.scenario,
        s.clock,
        if s.identification { "on" } else { "off" }
    );
    let _ = writeln!(
        out,
        "  fault: {}   detection delay: {}   false triggers: {}",
        match (s.well, s.fault_t_s) {
            (Some(w), Some(t)) => format!("well {w} at {t:.0} s"),
            _ => "none".into(),
        },
        f(s.detection_delay_s, "s"),
        s.false_triggers
    );
    if !s.sensor_isolations.is_empty() {
        let list: Vec<String> = s
            .sensor_isolations
            .iter()
            .map(|x| match x.after_fault_s {
                Some(d) => format!("{} ({}) at {d:+.0} s", x.sensor, x.check),
                None => format!("{} ({}) at {:.0} s", x.sensor, x.check, x.t_s),
            })
            .collect();
        let _ = writeln!(out, "  sensors isolated: {}", list.join(", "));
    }
    let _ = writeln!(
        out,
        "  identified: {}",
        s.identified.as_ref().map_or("-".to_string(), |i| format!(
            "{} = {:.3} at {:.0} s ({})",
            i.parameter,
            i.estimate,
            i.t_s,
            if i.correct {
                "correct well"
            } else {
                "WRONG well"
            }
        ))
    );
    let _ = writeln!(
        out,
        "  retrain requests: {}   swaps: {}   retrain wall: {}   recovery: {}",
        s.retrain_requests,
        s.swaps.len(),
        f(s.retrain_wall_s, "s"),
        f(s.recovery_time_s, "s")
    );
    let _ = writeln!(
        out,
        "  {:<16} {:>10} {:>10} {:>12} {:>12}",
        "target", "cov<fault", "cov>swap", "mae_twin", "mae_frozen"
    );
    let names: Vec<&String> = s.coverage_before_fault.keys().collect();
    for n in names {
        let pct = |m: &BTreeMap<String, f64>| {
            m.get(n)
                .map_or("-".to_string(), |c| format!("{:.1}%", 100.0 * c))
        };
        let mae = s.mae_after_fault.get(n);
        let _ = writeln!(
            out,
            "  {:<16} {:>10} {:>10} {:>12} {:>12}",
            n,
            pct(&s.coverage_before_fault),
            pct(&s.coverage_after_swap),
            mae.map_or("-".to_string(), |m| format!("{:.3e}", m.twin)),
            mae.and_then(|m| m.frozen)
                .map_or("-".to_string(), |v| format!("{v:.3e}")),
        );
    }
    if let Some(o) = &s.optimizer {
        let _ = writeln!(
            out,
            "  optimizer: {} decisions, {} moves; solve {:.2} ms median, {:.2} ms p99; optimum mean {:.2}",
            o.decisions, o.moves, o.solve_ms_median, o.solve_ms_p99, o.optimum_mean_objective
        );
        let _ = writeln!(
            out,
            "  {:<12} {:>10} {:>10} {:>8} {:>11} {:>8} {:>10}",
            "driver", "mean J", "/optimum", "gain", "after fault", "to 99%", "violations"
        );
        for (name, r) in [
            ("twin", &o.twin),
            ("frozen", &o.frozen),
            ("equal split", &o.equal_split),
        ] {
            let _ = writeln!(
                out,
                "  {:<12} {:>10.2} {:>9.3}% {:>8} {:>11} {:>8} {:>10}",
                name,
                r.mean_objective,
                100.0 * r.ratio_to_optimum,
                r.gain_captured
                    .map_or("-".to_string(), |g| format!("{:.1}%", 100.0 * g)),
                r.ratio_after_fault
                    .map_or("-".to_string(), |g| format!("{:.3}%", 100.0 * g)),
                f(r.back_to_99_s, "s"),
                r.violations
            );
        }
    }
    out.push_str(&crate::scoring::band_score::format_band(&s.band));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seq: u64, inside: bool) -> Row {
        let mut r = Row {
            seq,
            t_s: seq as f64,
            ..Default::default()
        };
        r.targets.insert(
            "well1.m_l_kg".into(),
            TargetRow {
                measured: Some(1.0),
                mean: if inside { 1.0 } else { 1.5 },
                lower: 0.9,
                upper: 1.1,
                frozen: Some(1.5),
                inside: Some(inside),
            },
        );
        r
    }

    #[test]
    fn recovery_counts_from_the_fault_to_regained_coverage() {
        // Inside until 100, outside 100..150, inside again after.
        let rows: Vec<Row> = (0..400).map(|k| row(k, !(100..150).contains(&k))).collect();
        let refs: Vec<&Row> = rows.iter().collect();
        let name = "well1.m_l_kg".to_string();
        // MH 20: at k = 168 the window 149..=168 holds one outside sample (95 %).
        let t = recovery(&refs, &[&name], 100.0, 20).unwrap();
        assert_eq!(t, 68.0);
        // Never lost: 0.
        let ok: Vec<Row> = (0..50).map(|k| row(k, true)).collect();
        let refs: Vec<&Row> = ok.iter().collect();
        assert_eq!(recovery(&refs, &[&name], 10.0, 20), Some(0.0));
        // Never regained: None.
        let bad: Vec<Row> = (0..50).map(|k| row(k, k < 10)).collect();
        let refs: Vec<&Row> = bad.iter().collect();
        assert_eq!(recovery(&refs, &[&name], 10.0, 20), None);
    }

    #[test]
    fn scorecard_pairs_swaps_with_requests_and_counts_false_triggers() {
        let mut t = Trace {
            target_names: vec!["well1.m_l_kg".into()],
            ..Default::default()
        };
        for k in 0..300 {
            let r = row(k, !(100..120).contains(&k));
            t.rows.insert(k, r);
        }
        let ev = |seq: u64, kind: &str, wall: f64, value: Option<f64>| TraceEvent {
            seq,
            t_s: seq as f64,
            wall_s: wall,
            kind: kind.into(),
            text: String::new(),
            well: (kind == "source_identified").then_some(1),
            value,
            request_id: None,
            sensor: None,
        };
        t.events = vec![
            ev(50, "drift", 0.5, None),
            ev(102, "drift", 1.0, None),
            ev(110, "source_identified", 1.1, Some(0.41)),
            ev(110, "retrain_requested", 1.2, None),
            ev(111, "swapped", 21.2, Some(2.0)),
        ];
        let s = scorecard(
            &t,
            "s",
            Some(Fault {
                t_s: 100.0,
                well: Some(1),
            }),
            10,
            "lockstep",
            true,
            30.0,
        );
        assert_eq!(s.false_triggers, 1);
        assert_eq!(s.detection_delay_s, Some(2.0));
        assert!(s.identified.as_ref().unwrap().correct);
        assert_eq!(s.swaps.len(), 1);
        assert!((s.retrain_wall_s.unwrap() - 20.0).abs() < 1e-9);
        assert_eq!(s.coverage_before_fault["well1.m_l_kg"], 1.0);
        assert!(s.coverage_after_swap["well1.m_l_kg"] > 0.95);
        let m = &s.mae_after_fault["well1.m_l_kg"];
        assert!(m.frozen.unwrap() > m.twin);
        assert!(format_scorecard(&s).contains("detection delay: 2.0 s"));
    }
}
