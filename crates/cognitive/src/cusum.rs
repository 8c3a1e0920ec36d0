//! A sequential test on the anchored simulation's residuals (issue #25): detection that a
//! slow drift cannot hide from (`twin_core::anchored` says why the band cannot see one).
//!
//! Per target, a two-sided CUSUM (Page's test) on the standardised residual
//! `z = (r - mu) / sigma`: `S+ = max(0, S+ + z - kappa)`, `S- = max(0, S- - z - kappa)`; it
//! fires when either exceeds `h`. `mu` and `sigma` are the residual's own slow baseline (an
//! exponential mean over `baseline_samples`), so what a plant differs from its model by, a
//! constant offset or a slightly wrong gain, is not a fault; they stop learning while a
//! statistic is past half its threshold, so a fault is not learnt either. `sigma` never falls
//! below the network's calibrated noise.
//!
//! An operator's move (a change of a measured input, by the 30-s means) makes a mismatched
//! model's residual settle at another level: that is the model, not the plant, changing. While
//! the inputs move and for `settle_samples` after, the statistics are held at zero and the
//! baseline re-learns fast; a slow fault that outlasts the hold is seen after it, a step
//! hidden in it is the band's to find.
//!
//! Ten lines of arithmetic, written here rather than taken from a library: no maintained Rust
//! crate has it, and river's (Python) Page-Hinkley and ADWIN are compared on the same residual
//! streams in docs/DETECTION.md.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Settings of the test (docs/DETECTION.md says how the defaults were chosen).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CusumConfig {
    /// Allowance kappa [sigma]: a shift below it is ignored.
    pub kappa: f64,
    /// Threshold h [sigma].
    pub h: f64,
    /// Time constant of the baseline's mean and scale [samples].
    pub baseline_samples: usize,
    /// Samples learnt before the test may fire (after a start or a reset).
    pub warmup_samples: usize,
    /// Samples the test is held after the inputs stop moving.
    pub settle_samples: usize,
    /// A measured input moved when its 30-s mean differs from its 30-s mean
    /// `move_lookback_samples` earlier by more than this many of its `move_scale` units.
    pub move_threshold: f64,
    /// How far back the move gate compares [samples]: long enough that a slow ramp of an
    /// input (an operator's, up to 15 min) counts as a move.
    pub move_lookback_samples: usize,
}

impl Default for CusumConfig {
    fn default() -> Self {
        // The false-alarm analysis's choice (docs/DETECTION.md): no alarm in 90 no-fault days
        // of mismatched plants with noise and an operator's moves, nor in 30 stressed days.
        CusumConfig {
            kappa: 1.0,
            h: 16.0,
            baseline_samples: 3600,
            warmup_samples: 600,
            settle_samples: 300,
            move_threshold: 1.0,
            move_lookback_samples: 300,
        }
    }
}

impl CusumConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, v) in [
            ("kappa", self.kappa),
            ("h", self.h),
            ("move_threshold", self.move_threshold),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::new(name, format!("must be > 0 (got {v})")));
            }
        }
        if self.baseline_samples < 2 {
            return Err(ConfigError::new("baseline_samples", "must be >= 2"));
        }
        if self.move_lookback_samples < MOVE_WINDOW {
            return Err(ConfigError::new(
                "move_lookback_samples",
                format!("must be >= {MOVE_WINDOW}"),
            ));
        }
        Ok(())
    }
}

/// Samples per input mean of the move gate.
const MOVE_WINDOW: usize = 30;

#[derive(Debug, Clone)]
struct Target {
    floor: f64,
    mean: f64,
    var: f64,
    fast_mean: Option<f64>,
    pos: f64,
    neg: f64,
    seen: usize,
}

/// The test over every target of a posterior, with its move gate.
#[derive(Debug, Clone)]
pub struct Cusum {
    cfg: CusumConfig,
    targets: Vec<Target>,
    /// Per input, its scale (what counts as one unit of a move) and its last
    /// lookback + 30 readings.
    inputs: Vec<(f64, VecDeque<f64>)>,
    /// Samples left in the hold (0: testing).
    hold: usize,
    /// Per target, the standardised residual the statistics took at the last update (None:
    /// not scored, held or warming up): the stream other detectors are compared on.
    last_z: Vec<Option<f64>>,
}

impl Cusum {
    /// `floors`: per target, the smallest sigma (its calibrated noise); `input_scales`: per
    /// measured input, what one unit of a move is (e.g. 0.05 sL/min, 0.005 bar).
    pub fn new(cfg: CusumConfig, floors: &[f64], input_scales: &[f64]) -> Self {
        Cusum {
            cfg,
            targets: floors
                .iter()
                .map(|&f| Target {
                    floor: f,
                    mean: 0.0,
                    var: f * f,
                    fast_mean: None,
                    pos: 0.0,
                    neg: 0.0,
                    seen: 0,
                })
                .collect(),
            inputs: input_scales
                .iter()
                .map(|&s| {
                    (
                        s,
                        VecDeque::with_capacity(cfg.move_lookback_samples + MOVE_WINDOW + 1),
                    )
                })
                .collect(),
            hold: 0,
            last_z: vec![None; floors.len()],
        }
    }

    /// Per target, the standardised residual `z` the test took at the last update; `None`
    /// where it took none (no residual, the move gate holding, or the warm-up).
    pub fn last_z(&self) -> &[Option<f64>] {
        &self.last_z
    }

    /// Whether the inputs moved at this sample (the gate's view).
    fn moved(&mut self, inputs: &[f64]) -> bool {
        let mut moved = false;
        let len = self.cfg.move_lookback_samples + MOVE_WINDOW;
        for ((scale, ring), &u) in self.inputs.iter_mut().zip(inputs) {
            ring.push_back(u);
            if ring.len() > len {
                ring.pop_front();
            }
            if ring.len() == len {
                let w = MOVE_WINDOW as f64;
                let old: f64 = ring.iter().take(MOVE_WINDOW).sum::<f64>() / w;
                let new: f64 = ring.iter().skip(len - MOVE_WINDOW).sum::<f64>() / w;
                moved |= (new - old).abs() > self.cfg.move_threshold * *scale;
            }
        }
        moved
    }

    /// One sample: per target its residual (none: not scored this sample), and the measured
    /// inputs in the order of `input_scales`. Returns the targets whose test fired now (a
    /// target fires once, then its statistics restart).
    pub fn update(&mut self, residuals: &[Option<f64>], inputs: &[f64]) -> Vec<usize> {
        if self.moved(inputs) {
            self.hold = self.cfg.settle_samples.max(1);
        }
        let holding = self.hold > 0;
        let fast = 1.0 / 60.0;
        let slow = 1.0 / self.cfg.baseline_samples as f64;
        let (kappa, h) = (self.cfg.kappa, self.cfg.h);
        let mut fired = Vec::new();
        self.last_z.iter_mut().for_each(|z| *z = None);
        for (i, (t, r)) in self.targets.iter_mut().zip(residuals).enumerate() {
            let Some(r) = *r else { continue };
            t.seen += 1;
            if t.seen == 1 {
                t.mean = r;
            }
            if holding {
                t.pos = 0.0;
                t.neg = 0.0;
                let m = t.fast_mean.get_or_insert(r);
                *m += fast * (r - *m);
                continue;
            }
            if let Some(m) = t.fast_mean.take() {
                // The level the residual settled at after the move is the new baseline.
                t.mean = m;
            }
            let sigma = t.var.sqrt().max(t.floor);
            let z = (r - t.mean) / sigma;
            if t.seen > self.cfg.warmup_samples {
                t.pos = (t.pos + z - kappa).max(0.0);
                t.neg = (t.neg - z - kappa).max(0.0);
                self.last_z[i] = Some(z);
            }
            if t.pos.max(t.neg) < 0.5 * h {
                // A running mean over the first samples, then the slow exponential one: the
                // scale is the residual's own from the start.
                let a = slow.max(1.0 / t.seen as f64);
                let d = r - t.mean;
                t.mean += a * d;
                t.var += a * (d * d - t.var);
            }
            if t.pos > h || t.neg > h {
                fired.push(i);
                t.pos = 0.0;
                t.neg = 0.0;
            }
        }
        self.hold = self.hold.saturating_sub(1);
        fired
    }

    /// Target `i`'s statistic, max(S+, S-) [sigma].
    pub fn statistic(&self, i: usize) -> f64 {
        self.targets.get(i).map_or(0.0, |t| t.pos.max(t.neg))
    }

    /// Whether the move gate holds the test now.
    pub fn holding(&self) -> bool {
        self.hold > 0
    }

    /// Start again (a new posterior: its residuals have another baseline).
    pub fn reset(&mut self) {
        for t in &mut self.targets {
            *t = Target {
                floor: t.floor,
                mean: 0.0,
                var: t.floor * t.floor,
                fast_mean: None,
                pos: 0.0,
                neg: 0.0,
                seen: 0,
            };
        }
        for (_, r) in &mut self.inputs {
            r.clear();
        }
        self.hold = 0;
        self.last_z.iter_mut().for_each(|z| *z = None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn cfg() -> CusumConfig {
        CusumConfig {
            warmup_samples: 100,
            ..CusumConfig::default()
        }
    }

    #[test]
    fn white_noise_with_an_offset_never_fires_and_a_slow_ramp_does() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut c = Cusum::new(cfg(), &[1.0], &[1.0]);
        let mut n = || -> f64 { StandardNormal.sample(&mut rng) };
        for _ in 0..50_000 {
            // An offset of 3 sigma is the model's, not a fault: the baseline holds it.
            assert!(c.update(&[Some(3.0 + n())], &[0.0]).is_empty());
        }
        // A ramp of 1 sigma per 100 samples: fires within a few hundred samples.
        let fired = (0..1000).position(|k| {
            !c.update(&[Some(3.0 + 0.01 * k as f64 + n())], &[0.0])
                .is_empty()
        });
        let k = fired.expect("the ramp was not detected");
        assert!((50..400).contains(&k), "fired after {k} samples");
    }

    #[test]
    fn an_input_move_holds_the_test_and_the_new_level_becomes_the_baseline() {
        let mut c = Cusum::new(cfg(), &[1.0], &[0.1]);
        for _ in 0..1000 {
            c.update(&[Some(0.0)], &[1.0]);
        }
        // The input steps and the residual settles 5 sigma higher: held, then learnt.
        for k in 0..2000 {
            let f = c.update(&[Some(if k > 20 { 5.0 } else { 0.0 })], &[2.0]);
            assert!(f.is_empty(), "fired at {k} after a move");
            if k == 10 {
                assert!(c.holding());
            }
        }
        assert!(!c.holding());
        // The same level change without a move is a fault.
        let f: Vec<usize> = (0..100)
            .flat_map(|_| c.update(&[Some(10.0)], &[2.0]))
            .collect();
        assert_eq!(f.first(), Some(&0));
    }

    #[test]
    fn bad_settings_are_named() {
        let e = CusumConfig {
            h: 0.0,
            ..CusumConfig::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains('h'), "{e}");
    }
}
