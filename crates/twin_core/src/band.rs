//! The coverage region of one target at one step: the ensemble's mean, inf, sup and
//! quantiles, widened by the observation-noise term so that it is a predictive band.

use serde::{Deserialize, Serialize};

use crate::spec::{BandKind, BandSpec};

/// Band statistics in the target's physical unit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Band {
    pub mean: f64,
    /// Inf and sup over the ensemble (epistemic spread only).
    pub min: f64,
    pub max: f64,
    /// The spec's `lower_q` and `upper_q` ensemble quantiles (linear interpolation, numpy's
    /// default).
    pub q_lo: f64,
    pub q_hi: f64,
    /// The predictive band: minmax or quantiles, each side widened by `noise_k * noise_std`.
    pub lower: f64,
    pub upper: f64,
}

impl Band {
    pub fn contains(&self, y: f64) -> bool {
        y >= self.lower && y <= self.upper
    }
    pub fn width(&self) -> f64 {
        self.upper - self.lower
    }
}

/// A sensor's noise standard deviation from its consecutive readings' absolute differences
/// (each difference of two independent readings has sqrt 2 times the sd): 1.4826 times their
/// median over sqrt 2, robust to the steps and ramps of the signal itself; for a quantised
/// signal whose median difference is 0 (most consecutive readings repeat, as the rig's P_rh
/// does), their mean times sqrt(pi/2) over sqrt 2 (E|d| = sd_d sqrt(2/pi)). NaN when there is
/// none.
pub fn noise_sd_of_diffs(mut abs_diffs: Vec<f64>) -> f64 {
    if abs_diffs.is_empty() {
        return f64::NAN;
    }
    let mean = abs_diffs.iter().sum::<f64>() / abs_diffs.len() as f64;
    abs_diffs.sort_by(f64::total_cmp);
    let m = abs_diffs.len() / 2;
    let median = if abs_diffs.len() % 2 == 1 {
        abs_diffs[m]
    } else {
        0.5 * (abs_diffs[m - 1] + abs_diffs[m])
    };
    if median > 0.0 {
        1.4826 * median / std::f64::consts::SQRT_2
    } else {
        mean * (std::f64::consts::PI / 2.0).sqrt() / std::f64::consts::SQRT_2
    }
}

/// [`noise_sd_of_diffs`] of a series of consecutive readings.
pub fn noise_sd(readings: &[f64]) -> f64 {
    noise_sd_of_diffs(readings.windows(2).map(|w| (w[1] - w[0]).abs()).collect())
}

/// The nominal miss rate the interval score is taken at: the shipped posteriors' 99.5 % band
/// (their provenance's `band.target_coverage`). The scorecards and the dashboard both use it.
pub const DEFAULT_ALPHA: f64 = 0.005;

/// The interval (Winkler) score of a central `1 - alpha` prediction interval `[lower, upper]`
/// for the observation `y` (Gneiting and Raftery 2007, eq. 43): its width, plus `2 / alpha`
/// times how far `y` falls outside. A proper score: lower is better, and a band cannot improve
/// it by being wide, as it can its coverage. The same formula as scoringrules'
/// `interval_score` (py/offline_train/tests/test_band_score.py checks the two agree); here
/// because the scorecards are written in Rust, per sample.
pub fn interval_score(y: f64, lower: f64, upper: f64, alpha: f64) -> f64 {
    let below = (lower - y).max(0.0);
    let above = (y - upper).max(0.0);
    (upper - lower) + 2.0 / alpha * (below + above)
}

/// Quantile `q` of `sorted` by linear interpolation between order statistics.
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let n = sorted.len();
    if n == 1 {
        return sorted[0];
    }
    let pos = q * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let frac = pos - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * frac
}

/// Band over `values` (the K member predictions, at least one). `scratch` is reused to avoid
/// an allocation per step.
pub fn band(values: &[f64], spec: &BandSpec, noise_std: f64, scratch: &mut Vec<f64>) -> Band {
    let n = values.len().max(1) as f64;
    let mut sum = 0.0;
    let mut min = f64::INFINITY;
    let mut max = f64::NEG_INFINITY;
    for &v in values {
        sum += v;
        min = min.min(v);
        max = max.max(v);
    }
    scratch.clear();
    scratch.extend_from_slice(values);
    // total_cmp: a NaN member (impossible after validation) sorts last instead of panicking.
    scratch.sort_unstable_by(f64::total_cmp);
    let (q_lo, q_hi) = if scratch.is_empty() {
        (f64::NAN, f64::NAN)
    } else {
        (
            quantile_sorted(scratch, spec.lower_q),
            quantile_sorted(scratch, spec.upper_q),
        )
    };
    let pad = spec.noise_k * noise_std;
    let (lo, hi) = match spec.kind {
        BandKind::Minmax => (min, max),
        BandKind::Quantile => (q_lo, q_hi),
    };
    Band {
        mean: sum / n,
        min,
        max,
        q_lo,
        q_hi,
        lower: lo - pad,
        upper: hi + pad,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_from_differences_plain_and_quantised() {
        // Alternating +-0.01: every |difference| is 0.02.
        let alt: Vec<f64> = (0..100)
            .map(|i| if i % 2 == 0 { 0.01 } else { -0.01 })
            .collect();
        assert!((noise_sd(&alt) - 1.4826 * 0.02 / std::f64::consts::SQRT_2).abs() < 1e-15);
        // Three repeats in four: median difference 0, mean |d| 0.25 x 0.004.
        let q: Vec<f64> = (0..400)
            .map(|i| if i % 4 == 3 { 0.004 } else { 0.0 })
            .collect();
        let want = 0.001 * (std::f64::consts::PI / 2.0).sqrt() / std::f64::consts::SQRT_2;
        assert!((noise_sd_of_diffs(q) - want).abs() < 1e-15);
        assert!(noise_sd(&[1.0]).is_nan());
    }

    #[test]
    fn quantiles_match_numpy_linear() {
        // numpy.quantile([3, 1, 4, 1, 5], [0.1, 0.9]) = [1.0, 4.6]
        let spec = BandSpec {
            kind: BandKind::Quantile,
            lower_q: 0.1,
            upper_q: 0.9,
            noise_k: 2.0,
        };
        let b = band(&[3.0, 1.0, 4.0, 1.0, 5.0], &spec, 0.5, &mut Vec::new());
        assert!((b.q_lo - 1.0).abs() < 1e-15);
        assert!((b.q_hi - 4.6).abs() < 1e-12);
        assert!((b.lower - 0.0).abs() < 1e-15);
        assert!((b.upper - 5.6).abs() < 1e-12);
        assert!((b.mean - 2.8).abs() < 1e-15);
        assert_eq!((b.min, b.max), (1.0, 5.0));
    }

    #[test]
    fn minmax_band_is_padded_by_noise() {
        let spec = BandSpec::default();
        let b = band(&[2.0, -1.0, 0.5], &spec, 0.25, &mut Vec::new());
        assert_eq!(b.lower, -1.5);
        assert_eq!(b.upper, 2.5);
        assert!(b.contains(2.4) && !b.contains(2.6));
    }
}
