//! The cognitive tracker: how often the plant left the twin's band in the last MH samples.
//!
//! `Z_k = sum_{j = k-MH+1}^{k} H(y_j outside [lower_j, upper_j])`, the number of the last MH
//! samples (sample k included) whose measurement lies outside the band. The paper prints the
//! Heaviside sum with its signs reversed (it would count samples *inside*); the intended count,
//! and the one implemented, is "outside". The threshold fires when `Z_k > sensitivity`.
//! A ring buffer and a running count make every update O(1).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, TrackerError};

/// Tracker settings (the paper: MH = 100, sensitivity 1; the default: docs/DETECTION.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// MH: the moving horizon, in samples (`mh` in scenario files).
    #[serde(alias = "mh")]
    pub horizon_samples: usize,
    /// The threshold fires when more than this many samples of the horizon are outside.
    pub sensitivity: usize,
}

impl Default for TrackerConfig {
    /// The shipped default, one fact kept in one place: plant_sim's scenario default (chosen
    /// by the false-alarm analysis, docs/DETECTION.md).
    fn default() -> Self {
        plant_sim::TrackerConfig::default().into()
    }
}

impl From<plant_sim::TrackerConfig> for TrackerConfig {
    /// The tracker settings of a scenario file's `[tracker]` table.
    fn from(c: plant_sim::TrackerConfig) -> Self {
        Self {
            horizon_samples: c.mh,
            sensitivity: c.sensitivity,
        }
    }
}

impl TrackerConfig {
    /// The paper's tracker: MH = 100, sensitivity 1.
    pub const PAPER: TrackerConfig = TrackerConfig {
        horizon_samples: 100,
        sensitivity: 1,
    };

    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.horizon_samples == 0 {
            return Err(ConfigError::new(
                "horizon_samples",
                "must be at least 1 sample (got 0)",
            ));
        }
        if self.sensitivity >= self.horizon_samples {
            return Err(ConfigError::new(
                "sensitivity",
                format!(
                    "must be below horizon_samples ({}) or the tracker can never fire (got {})",
                    self.horizon_samples, self.sensitivity
                ),
            ));
        }
        Ok(())
    }
}

/// The tracker's answer for one sample of one target.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TargetStatus {
    /// Target variable, e.g. `well1.m_g_kg`.
    pub target: String,
    /// Z_k: samples outside the band in the window.
    pub z: usize,
    /// Samples in the window so far (MH once filled; less after a reset).
    pub window: usize,
    /// This sample's measurement was outside the band.
    pub outside: bool,
    /// Z_k > sensitivity, or (with `sequential`) the sequential test fired.
    pub fired: bool,
    /// It was the sequential test on the anchored residual (`cusum`) that fired, not the
    /// band's count.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub sequential: bool,
}

/// One target's band and measurement at one sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetSample {
    /// Target variable, e.g. `well1.m_g_kg`.
    pub target: String,
    /// Measured value, in the target's unit.
    pub measured: f64,
    /// Lower edge of the predictive band.
    pub lower: f64,
    /// Upper edge of the predictive band.
    pub upper: f64,
}

/// Whether the sample's measurement lies outside its band (the edges count as inside);
/// an error for non-finite values or an inverted band.
pub fn is_outside(sample: &TargetSample) -> Result<bool, TrackerError> {
    for (field, value) in [
        ("measured", sample.measured),
        ("lower", sample.lower),
        ("upper", sample.upper),
    ] {
        if !value.is_finite() {
            return Err(TrackerError::NotFinite {
                target: sample.target.clone(),
                field,
                value,
            });
        }
    }
    if sample.lower > sample.upper {
        return Err(TrackerError::InvertedBand {
            target: sample.target.clone(),
            lower: sample.lower,
            upper: sample.upper,
        });
    }
    Ok(sample.measured < sample.lower || sample.measured > sample.upper)
}

/// Cognitive tracker of one target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tracker {
    config: TrackerConfig,
    /// Outside flags of the window, a ring of length MH; `head` is the next slot to write.
    ring: Vec<bool>,
    head: usize,
    filled: usize,
    /// Running count of `true` in the filled part of the ring.
    count: usize,
}

impl Tracker {
    pub fn new(config: TrackerConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self::validated(config))
    }

    /// A tracker for a config that has passed `validate` (a zero horizon would divide by 0).
    fn validated(config: TrackerConfig) -> Self {
        Self {
            config,
            ring: vec![false; config.horizon_samples],
            head: 0,
            filled: 0,
            count: 0,
        }
    }

    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// Adds one sample's outside flag; returns (Z_k, fired).
    pub fn push(&mut self, outside: bool) -> (usize, bool) {
        if self.filled == self.ring.len() {
            // The slot being overwritten is the oldest sample of the window.
            self.count -= usize::from(self.ring[self.head]);
        } else {
            self.filled += 1;
        }
        self.ring[self.head] = outside;
        self.count += usize::from(outside);
        self.head = (self.head + 1) % self.ring.len();
        (self.count, self.fired())
    }

    /// Checks the band and the measurement, then adds the sample.
    pub fn update(&mut self, sample: &TargetSample) -> Result<TargetStatus, TrackerError> {
        let outside = is_outside(sample)?;
        Ok(self.push_status(&sample.target, outside))
    }

    fn push_status(&mut self, target: &str, outside: bool) -> TargetStatus {
        let (z, fired) = self.push(outside);
        TargetStatus {
            target: target.to_owned(),
            z,
            window: self.filled,
            outside,
            fired,
            sequential: false,
        }
    }

    /// Z_k of the current window.
    pub fn z(&self) -> usize {
        self.count
    }

    /// Samples in the current window.
    pub fn window(&self) -> usize {
        self.filled
    }

    pub fn fired(&self) -> bool {
        self.count > self.config.sensitivity
    }

    /// Restarts the window (after a plant restart or a posterior swap).
    pub fn reset(&mut self) {
        self.ring.fill(false);
        self.head = 0;
        self.filled = 0;
        self.count = 0;
    }
}

/// Trackers of many targets with one config, created on a target's first sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackerBank {
    config: TrackerConfig,
    trackers: BTreeMap<String, Tracker>,
}

impl TrackerBank {
    pub fn new(config: TrackerConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self {
            config,
            trackers: BTreeMap::new(),
        })
    }

    /// Updates every target of one sample. All samples are checked before any tracker
    /// changes, so a bad value leaves the bank as it was.
    pub fn update(&mut self, samples: &[TargetSample]) -> Result<Vec<TargetStatus>, TrackerError> {
        let flags = samples
            .iter()
            .map(is_outside)
            .collect::<Result<Vec<_>, _>>()?;
        let config = self.config;
        Ok(samples
            .iter()
            .zip(flags)
            .map(|(s, outside)| {
                self.trackers
                    .entry(s.target.clone())
                    .or_insert_with(|| Tracker::validated(config))
                    .push_status(&s.target, outside)
            })
            .collect())
    }

    pub fn get(&self, target: &str) -> Option<&Tracker> {
        self.trackers.get(target)
    }

    /// Restarts every window.
    pub fn reset(&mut self) {
        self.trackers.values_mut().for_each(Tracker::reset);
    }
}

/// Replays a sequence of outside flags through a tracker and returns the indices of the
/// samples where it starts firing (rising edges of `Z_k > sensitivity`). For sensitivity
/// analyses over (MH, sensitivity): the first edge after a fault gives the detection delay,
/// edges before it are false triggers.
pub fn rising_edges(
    config: TrackerConfig,
    outside: impl IntoIterator<Item = bool>,
) -> Result<Vec<usize>, ConfigError> {
    let mut t = Tracker::new(config)?;
    let mut was = false;
    let mut edges = Vec::new();
    for (k, flag) in outside.into_iter().enumerate() {
        let (_, fired) = t.push(flag);
        if fired && !was {
            edges.push(k);
        }
        was = fired;
    }
    Ok(edges)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(measured: f64) -> TargetSample {
        TargetSample {
            target: "well1.m_g_kg".into(),
            measured,
            lower: -1.0,
            upper: 1.0,
        }
    }

    /// Z recomputed from scratch over the last `mh` flags, the definition itself.
    fn brute_z(flags: &[bool], mh: usize) -> usize {
        flags[flags.len().saturating_sub(mh)..]
            .iter()
            .filter(|f| **f)
            .count()
    }

    #[test]
    fn running_count_equals_the_windowed_sum() {
        let mut t = Tracker::new(TrackerConfig {
            horizon_samples: 7,
            sensitivity: 2,
        })
        .unwrap();
        let mut flags = Vec::new();
        // A deterministic, irregular pattern of outside samples.
        for k in 0..200u64 {
            let outside = (k * 2_654_435_761) % 5 < 2 || (40..55).contains(&k);
            flags.push(outside);
            let (z, fired) = t.push(outside);
            assert_eq!(z, brute_z(&flags, 7), "k = {k}");
            assert_eq!(fired, z > 2);
        }
    }

    #[test]
    fn rising_edges_mark_where_firing_starts() {
        let config = TrackerConfig {
            horizon_samples: 5,
            sensitivity: 1,
        };
        // Outside at 2, 3 (fires at 3, stays while both are in the window: 3..=6), then
        // again at 10, 11 (fires at 11).
        let flags = (0..20).map(|k| [2, 3, 10, 11].contains(&k));
        assert_eq!(rising_edges(config, flags).unwrap(), vec![3, 11]);
        let bad = TrackerConfig {
            horizon_samples: 5,
            sensitivity: 5,
        };
        assert!(rising_edges(bad, [true]).is_err());
    }

    #[test]
    fn band_edges_count_as_inside() {
        let mut t = Tracker::new(TrackerConfig::default()).unwrap();
        assert!(!t.update(&sample(1.0)).unwrap().outside);
        assert!(!t.update(&sample(-1.0)).unwrap().outside);
        assert!(t.update(&sample(1.0 + 1e-12)).unwrap().outside);
    }

    #[test]
    fn fires_only_above_the_sensitivity_with_the_papers_settings() {
        let mut t = Tracker::new(TrackerConfig::PAPER).unwrap();
        let s = t.update(&sample(2.0)).unwrap();
        assert_eq!((s.z, s.fired), (1, false));
        for _ in 0..98 {
            t.update(&sample(0.0)).unwrap();
        }
        // Two outside samples 100 apart: both still in the window of 100 -> Z = 2 > 1.
        let s = t.update(&sample(2.0)).unwrap();
        assert_eq!((s.z, s.window, s.fired), (2, 100, true));
        // One more inside sample pushes the first outside one out.
        let s = t.update(&sample(0.0)).unwrap();
        assert_eq!((s.z, s.fired), (1, false));
    }

    #[test]
    fn reset_restarts_the_window() {
        let mut t = Tracker::new(TrackerConfig::PAPER).unwrap();
        for _ in 0..5 {
            t.update(&sample(3.0)).unwrap();
        }
        assert!(t.fired());
        t.reset();
        assert_eq!((t.z(), t.window(), t.fired()), (0, 0, false));
        assert_eq!(t.update(&sample(3.0)).unwrap().z, 1);
    }

    #[test]
    fn bad_config_names_the_field() {
        let err = Tracker::new(TrackerConfig {
            horizon_samples: 0,
            sensitivity: 0,
        })
        .unwrap_err();
        assert_eq!(err.field, "horizon_samples");
        let err = TrackerConfig {
            horizon_samples: 10,
            sensitivity: 10,
        }
        .validate()
        .unwrap_err();
        assert_eq!(err.field, "sensitivity");
        assert!(err.to_string().contains("never fire"), "{err}");
        let alias: TrackerConfig = serde_json::from_str(r#"{"mh": 50, "sensitivity": 3}"#).unwrap();
        assert_eq!((alias.horizon_samples, alias.sensitivity), (50, 3));
        let scenario = TrackerConfig::from(plant_sim::TrackerConfig {
            mh: 60,
            sensitivity: 2,
        });
        assert_eq!((scenario.horizon_samples, scenario.sensitivity), (60, 2));
        let parsed: Result<TrackerConfig, _> =
            serde_json::from_str(r#"{"horizon_samples": 50, "sensitivty": 3}"#);
        assert!(parsed.unwrap_err().to_string().contains("sensitivty"));
    }

    #[test]
    fn bad_samples_are_errors_and_leave_the_bank_unchanged() {
        let mut bank = TrackerBank::new(TrackerConfig::default()).unwrap();
        bank.update(&[sample(5.0)]).unwrap();
        let nan = TargetSample {
            target: "well2.m_l_kg".into(),
            measured: f64::NAN,
            lower: 0.0,
            upper: 1.0,
        };
        let err = bank.update(&[sample(5.0), nan]).unwrap_err();
        assert!(err.to_string().contains("well2.m_l_kg"), "{err}");
        assert!(err.to_string().contains("measured"), "{err}");
        assert_eq!(bank.get("well1.m_g_kg").unwrap().z(), 1);
        let inverted = TargetSample {
            target: "well1.m_g_kg".into(),
            measured: 0.0,
            lower: 2.0,
            upper: 1.0,
        };
        assert!(matches!(
            bank.update(&[inverted]),
            Err(TrackerError::InvertedBand { .. })
        ));
    }
}
