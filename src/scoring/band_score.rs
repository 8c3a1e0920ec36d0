//! The band judged as a prediction interval (issue #31), not by coverage alone: a band covers
//! by being wide, so every scorecard gives, per target and beside the coverage, the band's
//! width against the sensor noise and against the band before the fault, and the interval
//! (Winkler) score, a proper score that a wide band cannot improve
//! ([`twin_core::band::interval_score`]).
//!
//! Scoring code, on the trace of predictions and measurements only: it needs nothing a real
//! rig does not publish.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::scoring::scenario_report::Trace;

pub use twin_core::band::DEFAULT_ALPHA;

/// How long after a swap its band may still be settling before it is judged against the
/// band before the fault [s of plant time] (issue #31's target: within 2x from 300 s on).
pub const SETTLE_S: f64 = 300.0;

/// A width more than this many times the band before the fault is "wide".
pub const WIDE_RATIO: f64 = 2.0;

/// One target's band as a prediction interval.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BandScore {
    /// Samples with a measurement.
    pub n: usize,
    pub coverage: f64,
    /// Mean width upper - lower, in the target's unit.
    pub mean_width: f64,
    /// Mean interval score at [`BandScore::alpha`], in the target's unit (lower is better).
    pub interval_score: f64,
    pub alpha: f64,
    /// The sensor noise's standard deviation, estimated from the measurement alone: 1.4826
    /// times the median absolute sample-to-sample difference over sqrt(2), before the fault;
    /// for a quantised signal whose median difference is 0 (the rig's P_rh: most consecutive
    /// readings repeat), the mean absolute difference times sqrt(pi/2) over sqrt(2).
    pub noise_sd: f64,
    /// `mean_width / noise_sd`: a band that only spans the noise is about 2 z wide (6 at 99.5 %).
    pub width_over_noise: f64,
    /// Mean width before the fault (before the first swap in a run without one).
    pub width_before_fault: f64,
    /// For each swap: the mean width from [`SETTLE_S`] after it to the next swap (or the end),
    /// over `width_before_fault`.
    pub width_ratio_after_swaps: Vec<f64>,
    /// Share of the samples from [`SETTLE_S`] after the first swap whose width is more than
    /// [`WIDE_RATIO`] times `width_before_fault`.
    pub wide_share_after_swaps: Option<f64>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut n, mut s) = (0usize, 0.0);
    for x in v {
        n += 1;
        s += x;
    }
    (n > 0).then(|| s / n as f64)
}

/// Every target's [`BandScore`]: `fault_t` the fault's start (None: no fault), `swaps_t` the
/// plant times of the swaps, `alpha` the nominal miss rate.
pub fn band_scores(
    trace: &Trace,
    fault_t: Option<f64>,
    swaps_t: &[f64],
    alpha: f64,
) -> BTreeMap<String, BandScore> {
    let before_t = fault_t.or_else(|| swaps_t.first().copied());
    let mut out = BTreeMap::new();
    for name in &trace.target_names {
        // (seq, t, y, lower, upper) of every sample with a measurement.
        let pts: Vec<(u64, f64, f64, f64, f64)> = trace
            .rows
            .iter()
            .filter_map(|(&seq, r)| {
                let t = r.targets.get(name)?;
                let y = t.measured.filter(|y| y.is_finite())?;
                (t.lower.is_finite() && t.upper.is_finite())
                    .then_some((seq, r.t_s, y, t.lower, t.upper))
            })
            .collect();
        if pts.is_empty() {
            continue;
        }
        let before = |t: f64| before_t.is_none_or(|b| t < b);
        let diffs: Vec<f64> = pts
            .windows(2)
            .filter(|w| w[1].0 == w[0].0 + 1 && before(w[1].1))
            .map(|w| (w[1].2 - w[0].2).abs())
            .collect();
        let noise_sd = twin_core::band::noise_sd_of_diffs(diffs);
        let n = pts.len();
        let inside = pts.iter().filter(|p| p.2 >= p.3 && p.2 <= p.4).count();
        let mean_width = mean(pts.iter().map(|p| p.4 - p.3)).unwrap_or(f64::NAN);
        let width_before_fault =
            mean(pts.iter().filter(|p| before(p.1)).map(|p| p.4 - p.3)).unwrap_or(f64::NAN);
        let width_ratio_after_swaps = swaps_t
            .iter()
            .enumerate()
            .filter_map(|(i, &s)| {
                let end = swaps_t.get(i + 1).copied().unwrap_or(f64::INFINITY);
                mean(
                    pts.iter()
                        .filter(|p| p.1 >= s + SETTLE_S && p.1 < end)
                        .map(|p| p.4 - p.3),
                )
                .map(|w| w / width_before_fault)
            })
            .collect();
        let settled: Vec<f64> = swaps_t.first().map_or_else(Vec::new, |&s| {
            pts.iter()
                .filter(|p| p.1 >= s + SETTLE_S)
                .map(|p| p.4 - p.3)
                .collect()
        });
        let wide_share_after_swaps = (!settled.is_empty()).then(|| {
            settled
                .iter()
                .filter(|w| **w > WIDE_RATIO * width_before_fault)
                .count() as f64
                / settled.len() as f64
        });
        out.insert(
            name.clone(),
            BandScore {
                n,
                coverage: inside as f64 / n as f64,
                mean_width,
                interval_score: mean(
                    pts.iter()
                        .map(|p| twin_core::band::interval_score(p.2, p.3, p.4, alpha)),
                )
                .unwrap_or(f64::NAN),
                alpha,
                noise_sd,
                width_over_noise: mean_width / noise_sd,
                width_before_fault,
                width_ratio_after_swaps,
                wide_share_after_swaps,
            },
        );
    }
    out
}

/// The band scores as a table, for the terminal (both scorecards end with it).
pub fn format_band(band: &BTreeMap<String, BandScore>) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "  band as a prediction interval (interval score at alpha {}; width ratios from {SETTLE_S} s after each swap):",
        band.values().next().map_or(DEFAULT_ALPHA, |b| b.alpha)
    );
    let _ = writeln!(
        out,
        "  {:<16} {:>9} {:>11} {:>12} {:>18} {:>10} {:>11}",
        "target",
        "coverage",
        "width/noise",
        "width before",
        "width after/before",
        "wide share",
        "int. score"
    );
    for (name, b) in band {
        let ratios = if b.width_ratio_after_swaps.is_empty() {
            "-".to_string()
        } else {
            b.width_ratio_after_swaps
                .iter()
                .map(|r| format!("{r:.2}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let _ = writeln!(
            out,
            "  {:<16} {:>8.1}% {:>11.1} {:>12.4} {:>18} {:>10} {:>11.4}",
            name,
            100.0 * b.coverage,
            b.width_over_noise,
            b.width_before_fault,
            ratios,
            b.wide_share_after_swaps
                .map_or("-".to_string(), |w| format!("{:.1}%", 100.0 * w)),
            b.interval_score
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scoring::scenario_report::{Row, TargetRow};

    /// A target whose measurement is 0 +- 0.01 (alternating), under a band of half-width
    /// `h(t)`.
    fn trace(h: impl Fn(f64) -> f64) -> Trace {
        let mut t = Trace {
            target_names: vec!["well1.q_l_lpm".into()],
            ..Default::default()
        };
        for k in 0..2000u64 {
            let ts = k as f64;
            let y = if k % 2 == 0 { 0.01 } else { -0.01 };
            let mut r = Row {
                seq: k,
                t_s: ts,
                ..Default::default()
            };
            r.targets.insert(
                "well1.q_l_lpm".into(),
                TargetRow {
                    measured: Some(y),
                    mean: 0.0,
                    lower: -h(ts),
                    upper: h(ts),
                    frozen: None,
                    inside: Some(y.abs() <= h(ts)),
                },
            );
            t.rows.insert(k, r);
        }
        t
    }

    #[test]
    fn a_wide_band_covers_but_scores_badly() {
        // Fault at 500 s, swap at 800 s; after it the band is 10 times as wide.
        let wide = band_scores(
            &trace(|t| if t < 800.0 { 0.05 } else { 0.5 }),
            Some(500.0),
            &[800.0],
            0.01,
        );
        let s = &wide["well1.q_l_lpm"];
        assert_eq!(s.coverage, 1.0);
        assert!((s.width_before_fault - 0.1).abs() < 1e-12);
        assert!((s.width_ratio_after_swaps[0] - 10.0).abs() < 1e-9, "{s:?}");
        assert_eq!(s.wide_share_after_swaps, Some(1.0));
        // The alternating +-0.01 has differences of 0.02: sd 1.4826 * 0.02 / sqrt 2.
        assert!((s.noise_sd - 1.4826 * 0.02 / std::f64::consts::SQRT_2).abs() < 1e-12);
        // A sharp band that misses now and then scores better than the wide one that never does.
        let sharp = band_scores(&trace(|_| 0.009), Some(500.0), &[800.0], 0.01);
        let t = &sharp["well1.q_l_lpm"];
        assert_eq!(t.coverage, 0.0);
        assert!(
            t.interval_score < s.interval_score,
            "{} vs {}",
            t.interval_score,
            s.interval_score
        );
        // Recomputed by hand: width 0.018 plus 2/alpha * 0.001 for every sample.
        assert!((t.interval_score - (0.018 + 200.0 * 0.001)).abs() < 1e-9);
        assert!((t.width_ratio_after_swaps[0] - 1.0).abs() < 1e-9);
        assert_eq!(t.wide_share_after_swaps, Some(0.0));
    }
}
