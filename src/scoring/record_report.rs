//! The scorecard of a recorded run (`scenario --record FILE`): how the twin did on a real
//! plant's record. Scoring code: the record's ground-truth columns (the applied reservoir-valve
//! openings, the tag map's `[truth]`) are read here and only here, after the run; the twin and
//! the trainer never saw them.

use std::fmt::Write as _;

use serde::Serialize;

use crate::scoring::scenario_report::{SCORECARD_SCHEMA_VERSION, Trace};

/// Samples after a valve stops moving before a stretch counts as quiet again: the rig's
/// slowest mode settles in about a minute, and a band is not expected to cover a transient
/// it was not trained on.
pub const SETTLE_S: f64 = 120.0;

/// One reservoir-valve move of the record (ground truth).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ValveMove {
    /// Well, 1-based.
    pub well: u32,
    /// First and last sample time the opening changed [s].
    pub start_t_s: f64,
    pub end_t_s: f64,
    /// Opening before and after [1].
    pub from_v_o: f64,
    pub to_v_o: f64,
    /// First drift trigger at or after the start and before the next move started [s].
    pub detected_t_s: Option<f64>,
    /// detected - start [s].
    pub delay_s: Option<f64>,
    /// What the estimator named between this move's start and the next's: (t_s, well,
    /// estimate), and whether the moved well was among the named.
    pub named: Vec<(f64, u32, f64)>,
    pub named_moved_well: bool,
    /// The node said "unidentified" in the same stretch.
    pub unidentified: bool,
}

/// Coverage of the real measurements by one target's band.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TargetCoverage {
    pub target: String,
    /// Before the first move.
    pub before_moves: Option<f64>,
    pub before_moves_samples: usize,
    /// After the last move has settled (`SETTLE_S`).
    pub after_moves: Option<f64>,
    pub after_moves_samples: usize,
    /// Every stretch without a valve move (both of the above and settled gaps between moves).
    pub quiet: Option<f64>,
    pub quiet_samples: usize,
    /// Every sample with a measurement.
    pub all: Option<f64>,
}

/// The scorecard of one record.
#[derive(Debug, Clone, Serialize)]
pub struct RecordScorecard {
    pub schema_version: u32,
    /// The record's name (the figure's title), and the first moved well and its start, so
    /// that `scenario-figure` draws a record as it draws a scenario.
    pub scenario: String,
    pub well: Option<u32>,
    pub fault_t_s: Option<f64>,
    pub record: String,
    /// Held out of everything tuned on the rig.
    pub held_out: bool,
    pub posterior: String,
    pub physics: String,
    pub samples: usize,
    /// The record has ground-truth openings; without them (the rig's no_RTO record) moves,
    /// false alarms and wrong names cannot be judged and are null.
    pub ground_truth: bool,
    /// Drift triggers before the first move: false alarms on a real plant.
    pub triggers_before_first_move: Option<usize>,
    pub triggers_t_s: Vec<f64>,
    pub moves: Vec<ValveMove>,
    pub moves_detected: usize,
    /// Names of wells whose valve had not moved at the time (confident wrong answers).
    pub wrong_names: Option<Vec<(f64, u32)>>,
    pub swaps_t_s: Vec<f64>,
    pub targets: Vec<TargetCoverage>,
    /// Every target's band as a prediction interval, the first valve move as the fault
    /// ([`crate::scoring::band_score`]).
    pub band: std::collections::BTreeMap<String, crate::scoring::band_score::BandScore>,
    /// The sensors the twin's sensor check isolated (on the rig's records, whose sensors did
    /// not fail, each is a false alarm).
    pub sensor_isolations: Vec<crate::scoring::scenario_report::SensorIsolation>,
    /// The lowest quiet coverage over the targets.
    pub min_quiet_coverage: Option<f64>,
}

/// Moves of one well's opening series `(t_s, v_o)`: maximal runs of changing samples, runs
/// closer than `SETTLE_S` merged (a ramp logged in steps is one move).
fn moves_of(well: u32, series: &[(f64, f64)]) -> Vec<ValveMove> {
    let mut out: Vec<ValveMove> = Vec::new();
    for k in 1..series.len() {
        let (t, v) = series[k];
        let (_, prev) = series[k - 1];
        if (v - prev).abs() <= 1e-9 {
            continue;
        }
        match out.last_mut() {
            Some(m) if t - m.end_t_s <= SETTLE_S => {
                m.end_t_s = t;
                m.to_v_o = v;
            }
            _ => out.push(ValveMove {
                well,
                start_t_s: t,
                end_t_s: t,
                from_v_o: prev,
                to_v_o: v,
                detected_t_s: None,
                delay_s: None,
                named: Vec::new(),
                named_moved_well: false,
                unidentified: false,
            }),
        }
    }
    out
}

fn ratio(inside: usize, n: usize) -> Option<f64> {
    (n > 0).then(|| inside as f64 / n as f64)
}

/// Score a recorded run. `truth[k]` holds the applied openings of wells 1..3 at the sample
/// with seq k (NaN where the record has none).
pub fn record_scorecard(
    trace: &Trace,
    truth: &[[f64; 3]],
    record: &str,
    held_out: bool,
    posterior: &str,
    physics: &str,
) -> RecordScorecard {
    let ground_truth = truth.iter().any(|v| v.iter().any(|x| x.is_finite()));
    let t_of = |k: usize| trace.rows.get(&(k as u64)).map_or(k as f64, |r| r.t_s);
    let mut moves: Vec<ValveMove> = (0..3)
        .flat_map(|i| {
            let series: Vec<(f64, f64)> = truth
                .iter()
                .enumerate()
                .filter(|(_, v)| v[i].is_finite())
                .map(|(k, v)| (t_of(k), v[i]))
                .collect();
            moves_of(i as u32 + 1, &series)
        })
        .collect();
    moves.sort_by(|a, b| a.start_t_s.total_cmp(&b.start_t_s));
    let triggers: Vec<f64> = trace
        .events
        .iter()
        .filter(|e| e.kind == "drift")
        .map(|e| e.t_s)
        .collect();
    let starts: Vec<f64> = moves.iter().map(|m| m.start_t_s).collect();
    let mut wrong_names = Vec::new();
    for e in trace
        .events
        .iter()
        .filter(|e| e.kind == "source_identified")
    {
        let (Some(w), Some(_)) = (e.well, e.value) else {
            continue;
        };
        // Right when the named well's valve started moving at or before the name.
        if !moves.iter().any(|m| m.well == w && m.start_t_s <= e.t_s) {
            wrong_names.push((e.t_s, w));
        }
    }
    for (j, m) in moves.iter_mut().enumerate() {
        let until = starts
            .iter()
            .skip(j + 1)
            .copied()
            .find(|s| *s > m.start_t_s)
            .unwrap_or(f64::INFINITY);
        m.detected_t_s = triggers
            .iter()
            .copied()
            .find(|t| *t >= m.start_t_s && *t < until);
        m.delay_s = m.detected_t_s.map(|t| t - m.start_t_s);
        for e in &trace.events {
            if e.t_s < m.start_t_s || e.t_s >= until {
                continue;
            }
            if e.kind == "source_identified"
                && let (Some(w), Some(v)) = (e.well, e.value)
            {
                m.named.push((e.t_s, w, v));
            }
            if e.kind == "transition" && e.text.contains("-> source_unidentified") {
                m.unidentified = true;
            }
        }
        m.named_moved_well = m.named.iter().any(|(_, w, _)| *w == m.well);
    }
    let first_start = moves
        .iter()
        .map(|m| m.start_t_s)
        .fold(f64::INFINITY, f64::min);
    let last_settled = moves
        .iter()
        .map(|m| m.end_t_s + SETTLE_S)
        .fold(f64::NEG_INFINITY, f64::max);
    let moving = |t: f64| {
        moves
            .iter()
            .any(|m| t >= m.start_t_s && t < m.end_t_s + SETTLE_S)
    };
    let targets = trace
        .target_names
        .iter()
        .map(|name| {
            // (inside, n) before, after, quiet, all.
            let mut c = [(0usize, 0usize); 4];
            for r in trace.rows.values() {
                let Some(tr) = r.targets.get(name) else {
                    continue;
                };
                let Some(inside) = tr.inside else { continue };
                let mut add = |i: usize| {
                    c[i].0 += usize::from(inside);
                    c[i].1 += 1;
                };
                add(3);
                if !ground_truth {
                    continue;
                }
                if r.t_s < first_start {
                    add(0);
                }
                if r.t_s >= last_settled && !moves.is_empty() {
                    add(1);
                }
                if !moving(r.t_s) {
                    add(2);
                }
            }
            TargetCoverage {
                target: name.clone(),
                before_moves: ratio(c[0].0, c[0].1),
                before_moves_samples: c[0].1,
                after_moves: ratio(c[1].0, c[1].1),
                after_moves_samples: c[1].1,
                quiet: ratio(c[2].0, c[2].1),
                quiet_samples: c[2].1,
                all: ratio(c[3].0, c[3].1),
            }
        })
        .collect::<Vec<_>>();
    let min_quiet_coverage = targets
        .iter()
        .filter_map(|t| t.quiet)
        .fold(None, |a: Option<f64>, q| Some(a.map_or(q, |a| a.min(q))));
    let swaps_t_s: Vec<f64> = trace
        .events
        .iter()
        .filter(|e| e.kind == "swapped")
        .map(|e| e.t_s)
        .collect();
    let band = crate::scoring::band_score::band_scores(
        trace,
        moves.first().map(|m| m.start_t_s),
        &swaps_t_s,
        crate::scoring::band_score::DEFAULT_ALPHA,
    );
    RecordScorecard {
        schema_version: SCORECARD_SCHEMA_VERSION,
        scenario: record.to_string(),
        well: moves.first().map(|m| m.well),
        fault_t_s: moves.first().map(|m| m.start_t_s),
        record: record.to_string(),
        held_out,
        posterior: posterior.to_string(),
        physics: physics.to_string(),
        samples: trace.rows.len(),
        ground_truth,
        triggers_before_first_move: ground_truth
            .then(|| triggers.iter().filter(|t| **t < first_start).count()),
        triggers_t_s: triggers,
        moves_detected: moves.iter().filter(|m| m.detected_t_s.is_some()).count(),
        moves,
        wrong_names: ground_truth.then_some(wrong_names),
        band,
        swaps_t_s,
        targets,
        min_quiet_coverage,
        sensor_isolations: crate::scoring::scenario_report::sensor_isolations(trace, None),
    }
}

/// The scorecard as a table, for the terminal.
pub fn format_record_scorecard(s: &RecordScorecard) -> String {
    let pct = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{:.1} %", 100.0 * v));
    let mut out = String::new();
    let _ = writeln!(
        out,
        "record {}{}: {} samples, posterior {}, physics {}",
        s.record,
        if s.held_out { " (held out)" } else { "" },
        s.samples,
        s.posterior,
        s.physics
    );
    let _ = writeln!(
        out,
        "  triggers {:?} (before the first move: {}), swaps {:?}",
        s.triggers_t_s,
        s.triggers_before_first_move
            .map_or("unknown, no ground truth".to_string(), |n| n.to_string()),
        s.swaps_t_s
    );
    for m in &s.moves {
        let _ = writeln!(
            out,
            "  well {} valve {:.2} -> {:.2} from {:.0} to {:.0} s: detected {}, named {:?}{}",
            m.well,
            m.from_v_o,
            m.to_v_o,
            m.start_t_s,
            m.end_t_s,
            m.delay_s
                .map_or("no".to_string(), |d| format!("after {d:.0} s")),
            m.named.iter().map(|(_, w, _)| *w).collect::<Vec<_>>(),
            if m.unidentified {
                ", said unidentified"
            } else {
                ""
            }
        );
    }
    match &s.wrong_names {
        Some(w) if !w.is_empty() => {
            let _ = writeln!(out, "  named wells that had not moved: {w:?}");
        }
        None => {
            let _ = writeln!(
                out,
                "  no ground truth: moves, false alarms and names cannot be judged"
            );
        }
        _ => {}
    }
    let _ = writeln!(
        out,
        "  {:<16} {:>10} {:>10} {:>10} {:>10}",
        "target", "before", "after", "quiet", "all"
    );
    for t in &s.targets {
        let _ = writeln!(
            out,
            "  {:<16} {:>10} {:>10} {:>10} {:>10}",
            t.target,
            pct(t.before_moves),
            pct(t.after_moves),
            pct(t.quiet),
            pct(t.all)
        );
    }
    out.push_str(&crate::scoring::band_score::format_band(&s.band));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ramp_logged_in_steps_is_one_move_and_a_later_one_another() {
        let mut series: Vec<(f64, f64)> = (0..1000).map(|k| (k as f64, 0.8)).collect();
        for (k, s) in series.iter_mut().enumerate().take(400).skip(300) {
            s.1 = 0.8 - 0.005 * (k - 299) as f64;
        }
        for s in series.iter_mut().skip(400) {
            s.1 = 0.3;
        }
        for s in series.iter_mut().skip(800) {
            s.1 = 0.5;
        }
        let m = moves_of(1, &series);
        assert_eq!(m.len(), 2, "{m:?}");
        assert_eq!((m[0].start_t_s, m[0].end_t_s), (300.0, 399.0));
        assert!((m[0].to_v_o - 0.3).abs() < 1e-9 && m[1].start_t_s == 800.0);
    }
}
