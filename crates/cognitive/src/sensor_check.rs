//! A model-free health check of each sensor (issue #25 item 3): a sensor that froze, got
//! noisy, spikes or drops out is a fault of the instrument, not of the process, and must not
//! be relearnt as one.
//!
//! Each sensor is judged against its own past, never against the twin's predictions: a
//! process fault moves a reading's level, and none of these checks looks at the level. Per
//! sensor, an exponential baseline (over `baseline_samples`, after `warmup_samples`, frozen
//! while the sensor is faulty) of
//!
//! - the scale of its second differences `e_k = x_k - 2 x_{k-1} + x_{k-2}` (mean of `|e|`,
//!   winsorised): second, not first, differences, so that a process transient's slope does
//!   not read as noise;
//! - the share of samples whose `e` is zero to rounding: a noise-free signal (the simulator's
//!   pump pressure: steps and ramps) has it above `scale_max_share` and is not judged at all;
//! - the share of its consecutive readings that are exactly equal, and the longest such run
//!   seen while healthy (a quantised or slowly updated sensor repeats itself legitimately).
//!
//! Four checks, each with a false-alarm probability that is stated where it is set:
//!
//! - **frozen**: a run of identical readings longer than `frozen_min_run`, longer than the run
//!   whose chance under the baseline's share of repeats is below `frozen_p`, and longer than
//!   `frozen_run_factor` times the longest healthy run. A reading of exactly zero is a stopped
//!   flow, not a frozen sensor; a sensor that repeats itself most of the time (share above
//!   `frozen_max_share`: a noise-free, setpoint-like signal) cannot be judged and is not.
//! - **noise**: the mean of `|e|` (each clipped at `noise_clip` baselines, so one operator step
//!   is not noise) over `noise_window` samples above `noise_ratio` baselines.
//! - **spikes**: `spike_count` out-and-back jumps within `spike_window` samples, a jump being
//!   a reading more than `spike_sigma` deviations from the mean of its neighbours, which agree
//!   with each other.
//! - **dropout**: a share of flagged (missing) readings above `dropout_share` over
//!   `dropout_window` samples.
//!
//! A sensor stays faulty while any check trips and clears after `clear_samples` healthy
//! samples in a row. Pure: readings in, events out; the caller isolates the sensor.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Settings of the check (docs/DETECTION.md gives its false-alarm rate).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorCheckConfig {
    /// Time constant of the baseline [samples].
    pub baseline_samples: usize,
    /// Samples learnt before a check may trip (after a start or a gap).
    pub warmup_samples: usize,
    /// Shortest run of identical readings that is frozen [samples].
    pub frozen_min_run: usize,
    /// A run is frozen only when its chance under the baseline's share of repeats is below this.
    pub frozen_p: f64,
    /// ... and when it is this many times the longest run seen while healthy.
    pub frozen_run_factor: f64,
    /// A sensor whose readings repeat more often than this share is not judged frozen: a
    /// reading that stands still most of the time (a noise-free setpoint-like signal) may
    /// stand still for as long as it likes.
    pub frozen_max_share: f64,
    /// A sensor whose second differences are exactly zero (to rounding) more often than this
    /// share has no noise to judge (a noise-free signal: steps, ramps, a quantised reading
    /// that flickers now and then): no noise, spike or frozen check.
    pub scale_max_share: f64,
    /// Window of the noise check [samples].
    pub noise_window: usize,
    /// Noise trips at this ratio of the window's mean `|e|` to the baseline's.
    pub noise_ratio: f64,
    /// Each `|e|` is clipped at this many baselines in the noise window.
    pub noise_clip: f64,
    /// A spike departs from its neighbours' mean by this many deviations.
    pub spike_sigma: f64,
    /// Spikes within `spike_window` that trip the check, at least; more where the sensor's
    /// own tails give jumps that large now and then (see `spike_p`).
    pub spike_count: usize,
    /// The count that trips is the smallest whose chance, under the sensor's baseline rate of
    /// such jumps (Poisson over the window), is below this.
    pub spike_p: f64,
    /// Window of the spike count [samples].
    pub spike_window: usize,
    /// Window of the dropout check [samples].
    pub dropout_window: usize,
    /// Dropout trips at this share of flagged readings in the window.
    pub dropout_share: f64,
    /// Healthy samples in a row that clear a fault.
    pub clear_samples: usize,
}

impl Default for SensorCheckConfig {
    fn default() -> Self {
        SensorCheckConfig {
            baseline_samples: 3600,
            warmup_samples: 600,
            frozen_min_run: 30,
            // Per run start, so ~1e-4 false freezes over a year of 1-Hz samples per sensor
            // where repeats are independent; the run factor covers sensors whose are not.
            frozen_p: 1e-9,
            frozen_run_factor: 3.0,
            frozen_max_share: 0.9,
            scale_max_share: 0.5,
            noise_window: 120,
            // The window's mean of 120 |e| has a relative sd of ~7 % under white noise:
            // a ratio of 2 is ~14 sd away.
            noise_ratio: 2.0,
            noise_clip: 8.0,
            // Gaussian: ~6e-7 per sample, and two within 600 samples ~1e-7 per sample.
            spike_sigma: 5.0,
            spike_count: 2,
            spike_p: 1e-7,
            spike_window: 600,
            dropout_window: 120,
            dropout_share: 0.1,
            clear_samples: 600,
        }
    }
}

impl SensorCheckConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, v) in [
            ("frozen_run_factor", self.frozen_run_factor),
            ("noise_ratio", self.noise_ratio),
            ("noise_clip", self.noise_clip),
            ("spike_sigma", self.spike_sigma),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::new(name, format!("must be > 0 (got {v})")));
            }
        }
        for (name, v) in [
            ("frozen_p", self.frozen_p),
            ("spike_p", self.spike_p),
            ("frozen_max_share", self.frozen_max_share),
            ("scale_max_share", self.scale_max_share),
            ("dropout_share", self.dropout_share),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 1.0) {
                return Err(ConfigError::new(
                    name,
                    format!("must be in (0, 1) (got {v})"),
                ));
            }
        }
        for (name, v) in [
            ("baseline_samples", self.baseline_samples),
            ("warmup_samples", self.warmup_samples),
            ("frozen_min_run", self.frozen_min_run),
            ("noise_window", self.noise_window),
            ("spike_count", self.spike_count),
            ("spike_window", self.spike_window),
            ("dropout_window", self.dropout_window),
            ("clear_samples", self.clear_samples),
        ] {
            if v < 2 {
                return Err(ConfigError::new(name, format!("must be >= 2 (got {v})")));
            }
        }
        Ok(())
    }
}

/// Which check tripped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Check {
    Frozen,
    Noise,
    Spikes,
    Dropout,
}

impl Check {
    pub fn as_str(self) -> &'static str {
        match self {
            Check::Frozen => "frozen",
            Check::Noise => "noise",
            Check::Spikes => "spikes",
            Check::Dropout => "dropout",
        }
    }
}

/// A change of a sensor's health.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SensorEvent {
    /// The sensor is faulty from this sample on.
    Fault {
        sensor: String,
        check: Check,
        t_s: f64,
        /// The figure that tripped it, in words.
        detail: String,
    },
    /// The sensor has been healthy for `clear_samples` samples.
    Cleared { sensor: String, t_s: f64 },
}

#[derive(Debug, Clone, Default)]
struct Sensor {
    /// The last three unflagged readings, newest last.
    recent: VecDeque<f64>,
    learned: usize,
    /// Baseline mean of |e| (second differences).
    e_abs: f64,
    /// Baseline share of consecutive equal readings.
    repeat: f64,
    /// Baseline share of samples without curvature (`e` zero to rounding): a noise-free
    /// signal's, which has no noise to judge and may stand still as long as it likes.
    flat: f64,
    longest_healthy_run: usize,
    run: usize,
    noise: VecDeque<f64>,
    noise_sum: f64,
    /// The last `LOCAL` |e|, unclipped: the local scale a spike must stand out of.
    local: VecDeque<f64>,
    spikes: VecDeque<u64>,
    /// Baseline share of samples with a jump (heavy-tailed sensors have some).
    spike_rate: f64,
    flagged: VecDeque<bool>,
    flagged_n: usize,
    fault: Option<Check>,
    healthy: usize,
}

/// The check of a rig's sensors, in the order of the names it was built with.
#[derive(Debug, Clone)]
pub struct SensorCheck {
    cfg: SensorCheckConfig,
    names: Vec<String>,
    sensors: Vec<Sensor>,
    k: u64,
}

impl SensorCheck {
    pub fn new(cfg: SensorCheckConfig, names: Vec<String>) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let sensors = vec![Sensor::default(); names.len()];
        Ok(SensorCheck {
            cfg,
            names,
            sensors,
            k: 0,
        })
    }

    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The check that holds sensor `i` faulty, if any.
    pub fn fault(&self, i: usize) -> Option<Check> {
        self.sensors[i].fault
    }

    /// A gap in the data (a plant restart): what was learnt of the readings' order is lost,
    /// the baselines are kept and a fault stands until it clears.
    pub fn gap(&mut self) {
        for s in &mut self.sensors {
            s.recent.clear();
            s.run = 0;
            s.noise.clear();
            s.noise_sum = 0.0;
            s.local.clear();
        }
    }

    /// One sample: per sensor (in the names' order) its reading, `None` when flagged.
    pub fn update(&mut self, t_s: f64, readings: &[Option<f64>]) -> Vec<SensorEvent> {
        assert_eq!(readings.len(), self.sensors.len(), "one reading per sensor");
        let cfg = self.cfg;
        let k = self.k;
        self.k += 1;
        let mut events = Vec::new();
        for (i, (s, &x)) in self.sensors.iter_mut().zip(readings).enumerate() {
            let tripped = s.step(&cfg, k, x);
            match (s.fault, tripped) {
                (None, Some((check, detail))) => {
                    s.fault = Some(check);
                    s.healthy = 0;
                    events.push(SensorEvent::Fault {
                        sensor: self.names[i].clone(),
                        check,
                        t_s,
                        detail,
                    });
                }
                // A check of higher rank (dropout, frozen, noise, spikes) re-classifies: the
                // first samples of a noisy sensor can look like spikes.
                (Some(cur), Some((check, detail))) => {
                    s.healthy = 0;
                    if rank(check) < rank(cur) {
                        s.fault = Some(check);
                        events.push(SensorEvent::Fault {
                            sensor: self.names[i].clone(),
                            check,
                            t_s,
                            detail,
                        });
                    }
                }
                (Some(_), None) => {
                    s.healthy += 1;
                    if s.healthy >= cfg.clear_samples {
                        s.fault = None;
                        s.healthy = 0;
                        events.push(SensorEvent::Cleared {
                            sensor: self.names[i].clone(),
                            t_s,
                        });
                    }
                }
                (None, None) => {}
            }
        }
        events
    }
}

/// The order in which the checks are tried: the first that trips names the fault.
fn rank(c: Check) -> u8 {
    match c {
        Check::Dropout => 0,
        Check::Frozen => 1,
        Check::Noise => 2,
        Check::Spikes => 3,
    }
}

/// The smallest count n with P(N >= n) < p for N Poisson with mean `lambda`.
fn poisson_limit(lambda: f64, p: f64) -> usize {
    let mut term = (-lambda).exp();
    let mut below = 0.0;
    let mut n = 0usize;
    // P(N >= n) = 1 - P(N <= n - 1).
    while 1.0 - below >= p && n < 100_000 {
        below += term;
        n += 1;
        term *= lambda / n as f64;
    }
    n
}

/// Samples of the local scale around a spike.
const LOCAL: usize = 21;

impl Sensor {
    /// Feed one reading; the check that trips on it, with its figure.
    fn step(&mut self, cfg: &SensorCheckConfig, k: u64, x: Option<f64>) -> Option<(Check, String)> {
        let armed = self.learned >= cfg.warmup_samples;
        let learning = self.fault.is_none();
        let alpha = 1.0 / (self.learned.min(cfg.baseline_samples) as f64 + 1.0);

        // Dropout: counted on every sample, flagged or not.
        let flagged = x.is_none_or(|v| !v.is_finite());
        self.flagged.push_back(flagged);
        self.flagged_n += flagged as usize;
        if self.flagged.len() > cfg.dropout_window {
            self.flagged_n -= self.flagged.pop_front().unwrap_or(false) as usize;
        }
        let mut trip = None;
        let share = self.flagged_n as f64 / cfg.dropout_window as f64;
        if armed && share >= cfg.dropout_share {
            trip = Some((
                Check::Dropout,
                format!(
                    "{:.0} % of the last {} readings missing",
                    100.0 * share,
                    cfg.dropout_window
                ),
            ));
        }
        let Some(x) = x.filter(|v| v.is_finite()) else {
            return trip;
        };

        // Frozen: runs of identical readings (a stopped flow reads exactly zero).
        let repeat = self.recent.back().map(|&prev| prev == x);
        if let Some(rep) = repeat {
            if rep && x != 0.0 {
                self.run += 1;
            } else {
                if learning && armed {
                    self.longest_healthy_run = self.longest_healthy_run.max(self.run);
                }
                self.run = 0;
            }
            if learning {
                self.repeat += alpha * ((rep as u8 as f64) - self.repeat);
            }
        }
        if learning && !armed {
            self.longest_healthy_run = self.longest_healthy_run.max(self.run);
        }
        if armed
            && trip.is_none()
            && self.repeat < cfg.frozen_max_share
            && self.flat <= cfg.scale_max_share
        {
            // The run whose chance is frozen_p when each repeat has the baseline's share.
            let p = self.repeat.max(1e-6);
            let by_chance = (cfg.frozen_p.ln() / p.ln()).ceil() as usize;
            let by_history =
                (cfg.frozen_run_factor * self.longest_healthy_run as f64).ceil() as usize;
            let limit = cfg.frozen_min_run.max(by_chance).max(by_history);
            if self.run >= limit {
                trip = Some((
                    Check::Frozen,
                    format!("{} identical readings ({x}); limit {limit}", self.run + 1),
                ));
            }
        }

        self.recent.push_back(x);
        if self.recent.len() > 3 {
            self.recent.pop_front();
        }
        if self.recent.len() < 3 {
            return trip;
        }
        let (a, b, c) = (self.recent[0], self.recent[1], self.recent[2]);
        let e = (c - 2.0 * b + a).abs();
        // Baseline, winsorised so that an operator's step does not inflate it.
        let scale = self.e_abs.max(f64::MIN_POSITIVE);
        if learning {
            let e_w = if self.learned >= cfg.noise_window {
                e.min(5.0 * scale)
            } else {
                e
            };
            self.e_abs += alpha * (e_w - self.e_abs);
            // No curvature at all: a constant or a ramp of a noise-free signal.
            let none = e <= 1e-9 * c.abs().max(1.0);
            self.flat += alpha * (none as u8 as f64 - self.flat);
            self.learned += 1;
        }
        if self.e_abs <= 0.0 || self.flat > cfg.scale_max_share {
            return trip;
        }

        // Noise: the window's mean of the clipped |e| against the baseline.
        let clipped = e.min(cfg.noise_clip * scale);
        self.noise.push_back(clipped);
        self.noise_sum += clipped;
        if self.noise.len() > cfg.noise_window {
            self.noise_sum -= self.noise.pop_front().unwrap_or(0.0);
        }
        if armed && self.noise.len() == cfg.noise_window {
            let ratio = self.noise_sum / cfg.noise_window as f64 / scale;
            if trip.is_none() && ratio > cfg.noise_ratio {
                trip = Some((
                    Check::Noise,
                    format!(
                        "noise {ratio:.1} times its baseline over {} readings",
                        cfg.noise_window
                    ),
                ));
            }
        }

        // Spikes: b departs from the mean of a and c, which agree with each other.
        // Under white noise of sd s, b - (a + c)/2 has sd 1.22 s and mean |e| is 1.95 s.
        // A spike counts only where the local scale (the median |e| of the last LOCAL, which
        // one spike moves little) is still the baseline's: in noise, it is the noise check's.
        self.local.push_back(e);
        if self.local.len() > LOCAL {
            self.local.pop_front();
        }
        let dev_sd = 1.2247 / 1.9544 * scale;
        let dev = b - 0.5 * (a + c);
        let mut jump = false;
        if dev.abs() > cfg.spike_sigma * dev_sd
            && (c - a).abs() < 0.5 * dev.abs()
            && self.local.len() == LOCAL
        {
            let mut sorted: Vec<f64> = self.local.iter().copied().collect();
            sorted.sort_by(f64::total_cmp);
            // Under white noise the median |e| is 0.845 of its mean.
            jump = sorted[LOCAL / 2] < 1.5 * 0.845 * scale;
        }
        // The baseline rate of jumps: during the warm-up from every sample, after it from the
        // jumps leaving the window (so that a fault's own jumps are not learnt before it
        // trips).
        if jump {
            self.spikes.push_back(k);
        }
        let mut expired = 0usize;
        while self
            .spikes
            .front()
            .is_some_and(|&s| k - s >= cfg.spike_window as u64)
        {
            self.spikes.pop_front();
            expired += 1;
        }
        if learning {
            let seen = if armed { expired } else { jump as usize };
            self.spike_rate += alpha * (seen as f64 - self.spike_rate);
        }
        if !armed {
            return trip;
        }
        if trip.is_none() && self.spikes.len() >= cfg.spike_count {
            let limit = poisson_limit(self.spike_rate * cfg.spike_window as f64, cfg.spike_p)
                .max(cfg.spike_count);
            if self.spikes.len() >= limit {
                trip = Some((
                    Check::Spikes,
                    format!(
                        "{} spikes in {} readings; limit {limit}",
                        self.spikes.len(),
                        cfg.spike_window
                    ),
                ));
            }
        }
        trip
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn check(n: usize) -> SensorCheck {
        let names = (0..n).map(|i| format!("s{i}")).collect();
        SensorCheck::new(SensorCheckConfig::default(), names).unwrap()
    }

    /// A slowly moving level with an operator's steps and white noise of sd 0.01.
    fn signal(k: usize, rng: &mut ChaCha8Rng) -> f64 {
        let n = Normal::new(0.0, 0.01).unwrap();
        let level = 1.0 + 0.2 * ((k / 2000) % 3) as f64 + 0.05 * (k as f64 / 900.0).sin();
        level + n.sample(rng)
    }

    fn faults(events: &[SensorEvent]) -> Vec<(f64, Check)> {
        events
            .iter()
            .filter_map(|e| match e {
                SensorEvent::Fault { check, t_s, .. } => Some((*t_s, *check)),
                SensorEvent::Cleared { .. } => None,
            })
            .collect()
    }

    #[test]
    fn quiet_on_a_healthy_sensor_with_moves_and_quantisation() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut c = check(4);
        let mut all = Vec::new();
        for k in 0..200_000 {
            let x = signal(k, &mut rng);
            // The second sensor is quantised at its noise (a repeat in ~40 % of samples).
            let q = (x / 0.01).round() * 0.01;
            // The third reads a noise-free setpoint: steps and 100-s ramps, hours apart (the
            // simulator's pump pressure).
            let phase = k % 7919;
            let level = 1.3 + 0.1 * ((k / 7919) % 4) as f64;
            let sp = if phase < 100 {
                level - 0.1 + 0.001 * phase as f64
            } else {
                level
            };
            // The fourth ramps through its whole warm-up, then steps now and then.
            let r = if k < 550 {
                1.3 + 0.0005 * k as f64
            } else {
                1.6 + 0.05 * ((k / 3001) % 3) as f64
            };
            all.extend(c.update(k as f64, &[Some(x), Some(q), Some(sp), Some(r)]));
        }
        assert!(all.is_empty(), "false alarms: {all:?}");
    }

    #[test]
    fn frozen_sensor_trips_within_a_minute_and_clears_after_it_moves() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut c = check(1);
        let mut ev = Vec::new();
        let mut held = 0.0;
        for k in 0..6000 {
            let x = signal(k, &mut rng);
            if k < 3000 {
                held = x;
            }
            let r = if (3000..4000).contains(&k) { held } else { x };
            ev.extend(c.update(k as f64, &[Some(r)]));
        }
        let f = faults(&ev);
        assert_eq!(f.len(), 1, "{ev:?}");
        assert_eq!(f[0].1, Check::Frozen);
        assert!(f[0].0 > 3000.0 && f[0].0 <= 3060.0, "{f:?}");
        // Healthy again from 4000, cleared clear_samples later.
        assert!(
            ev.iter()
                .any(|e| matches!(e, SensorEvent::Cleared { t_s, .. } if *t_s == 4599.0)),
            "{ev:?}"
        );
        assert_eq!(c.fault(0), None);
    }

    #[test]
    fn zero_reading_is_a_stopped_flow_not_a_frozen_sensor() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut c = check(1);
        let mut ev = Vec::new();
        for k in 0..5000 {
            let x = if (2000..4000).contains(&k) {
                0.0
            } else {
                signal(k, &mut rng)
            };
            ev.extend(c.update(k as f64, &[Some(x)]));
        }
        assert!(faults(&ev).iter().all(|f| f.1 != Check::Frozen), "{ev:?}");
    }

    #[test]
    fn noise_spikes_and_dropouts_trip_their_checks() {
        for (which, want) in [(0, Check::Noise), (1, Check::Spikes), (2, Check::Dropout)] {
            let mut rng = ChaCha8Rng::seed_from_u64(10 + which);
            let n = Normal::new(0.0, 1.0).unwrap();
            let mut c = check(1);
            let mut ev = Vec::new();
            for k in 0..4000u64 {
                let x = signal(k as usize, &mut rng);
                let r = if k < 2000 {
                    Some(x)
                } else {
                    match which {
                        0 => Some(x + 0.01 * 3.0 * n.sample(&mut rng)),
                        1 => Some(if k % 50 == 0 { x + 0.1 } else { x }),
                        _ => (k % 4 != 0).then_some(x),
                    }
                };
                ev.extend(c.update(k as f64, &[r]));
            }
            // Tripped soon after the fault starts, named right by the end (a noisy sensor's
            // first samples may read as spikes, then re-classify).
            let f = faults(&ev);
            assert!(!f.is_empty() && f.len() <= 2, "{want:?}: {ev:?}");
            assert_eq!(f.last().unwrap().1, want, "{ev:?}");
            assert!(f[0].0 >= 2000.0 && f[0].0 <= 2120.0, "{want:?}: {f:?}");
            assert_eq!(c.fault(0), Some(want));
        }
    }

    #[test]
    fn a_step_of_the_process_is_not_a_sensor_fault() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let n = Normal::new(0.0, 0.01).unwrap();
        let mut c = check(1);
        let mut ev = Vec::new();
        for k in 0..8000 {
            // Steps of 50 noise sd, a ramp and a first-order transient.
            let level = match k {
                0..2000 => 1.0,
                2000..3000 => 1.5,
                3000..3300 => 1.5 + (k - 3000) as f64 * 0.002,
                _ => 2.1 - 0.6 * (-((k - 3300) as f64) / 20.0).exp(),
            };
            ev.extend(c.update(k as f64, &[Some(level + n.sample(&mut rng))]));
        }
        assert!(ev.is_empty(), "{ev:?}");
    }

    #[test]
    fn poisson_limit_is_the_tail_quantile() {
        assert_eq!(poisson_limit(0.0, 1e-7), 1);
        assert_eq!(poisson_limit(1e-4, 1e-7), 2);
        // lambda 4.6: P(N >= 18) ~ 1.1e-6, P(N >= 20) ~ 6e-8 (a heavy-tailed sensor).
        let n = poisson_limit(4.6, 1e-7);
        assert!((19..=21).contains(&n), "{n}");
    }

    #[test]
    fn a_heavy_tailed_held_sensor_is_not_spiky() {
        // Student-t(3) noise, each value held for two samples at random (as the rig's gas
        // meters are logged): 5-sigma jumps now and then are the sensor's, not a fault.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let t = rand_distr::StudentT::new(3.0).unwrap();
        let mut c = check(1);
        let mut ev = Vec::new();
        let mut x = 0.0;
        for k in 0..100_000 {
            if rand::Rng::random_bool(&mut rng, 0.6) {
                x = 2.5 + 0.03 * t.sample(&mut rng);
            }
            ev.extend(c.update(k as f64, &[Some(x)]));
        }
        assert!(ev.is_empty(), "{ev:?}");
    }

    #[test]
    fn bad_config_names_the_field() {
        let cfg = SensorCheckConfig {
            noise_ratio: 0.0,
            ..Default::default()
        };
        let err = SensorCheck::new(cfg, vec!["a".into()]).unwrap_err();
        assert_eq!(err.field, "noise_ratio");
        let cfg = SensorCheckConfig {
            dropout_share: 1.5,
            ..Default::default()
        };
        assert_eq!(cfg.validate().unwrap_err().field, "dropout_share");
    }
}
