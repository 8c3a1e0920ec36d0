//! `sensitivity batch`: the false-alarm analysis of the band level and the tracker's
//! (MH, sensitivity), on the same twin and tracker code as the daemon but without a bus, so
//! that months of no-fault plant time per setting take minutes.
//!
//! Per run (a long no-fault run with noise and an operator's moves, or a fault scenario) the
//! plant is simulated (plant_sim), each sample becomes the `plant/meas` message a real rig
//! would publish (sensors only), the twin's [`twin_core::History`] builds the regressors and
//! [`twin_core::predict_batch`] evaluates every ensemble member of the serving posterior. For
//! every target and sample this keeps one number: the smallest `noise_k` at which the
//! predictive band would contain the measurement. A band level (a `noise_k`) then gives each
//! sample's outside flag without evaluating the twin again, and the cognitive crate's
//! [`Tracker`] counts Z_k over MH for every setting. No retraining happens in a batch run: the
//! posterior serves unchanged, as it does from a fault to its detection.
//!
//! An alarm is a rising edge of "some target's Z_k exceeds the sensitivity" (as in the replay
//! grid of `sensitivity replay`); the average run length (ARL) to a false alarm is the no-fault
//! time over the number of alarms, with a one-sided 95 % lower bound from the Poisson law of
//! the count. Runs execute on a thread each, up to the machine's cores.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::Context;
use bus::msg::Meas;
use cognitive::tracker::{Tracker, TrackerConfig};
use plant_sim::scenario::{Event, EventKind, Target};
use plant_sim::{RunOptions, Scenario, ScenarioRun};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use twin_core::spec::BandKind;
use twin_core::{History, Posterior, predict_batch};

use crate::ensure_field;
use crate::scoring::scenario_report::Fault;
use crate::sensitivity::false_alarm_seq::{SeqGrid, SeqRun, SeqSetting};
use crate::shared::meas::sample_to_meas;
use crate::shared::toml_file::{self, FieldError};
use cognitive::cusum::CusumConfig;
use cognitive::meter_check::{MeterCheck, MeterCheckConfig, MeterEvent};
use cognitive::sensor_check::{SensorCheck, SensorCheckConfig, SensorEvent};

/// Schema version of `false_alarm.json`.
pub const REPORT_SCHEMA_VERSION: u32 = 1;

/// One day of plant time [s].
pub(crate) const DAY_S: f64 = 86_400.0;

/// Label prefix of the stressed no-fault runs.
pub(crate) const STRESS: &str = "stress/";

/// An operator's normal moves: a seeded random schedule of steps and ramps of the gas-lift
/// setpoints and the pump pressure, one input at a time or several together, inside a box.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MoveConfig {
    /// Mean time between moves [s] (exponentially distributed).
    pub mean_interval_s: f64,
    /// Q_g,i setpoints stay in [low, high] [sL/min].
    pub q_g_slpm: [f64; 2],
    /// P_pump stays in [low, high] [bar a].
    pub p_pump_bar: [f64; 2],
    /// Share of the moves that are ramps (the rest are steps).
    pub ramp_share: f64,
    /// Ramp durations are drawn in [low, high] [s].
    pub ramp_s: [f64; 2],
    /// Share of the moves that change several inputs at once (2 to 4 of them).
    pub together_share: f64,
}

impl Default for MoveConfig {
    fn default() -> Self {
        Self {
            mean_interval_s: 1800.0,
            // Inside both the training box (Q_g 1-5 sL/min, P_pump 1.3-4 bar a) and the rig's
            // own bounds (P_pump up to 2.03 bar a).
            q_g_slpm: [1.0, 5.0],
            p_pump_bar: [1.3, 2.0],
            ramp_share: 0.5,
            ramp_s: [30.0, 900.0],
            together_share: 0.3,
        }
    }
}

impl MoveConfig {
    fn validate(&self) -> Result<(), FieldError> {
        ensure_field!(
            self.mean_interval_s.is_finite() && self.mean_interval_s > 0.0,
            "moves.mean_interval_s",
            "must be > 0, is {}",
            self.mean_interval_s
        );
        for (name, b) in [
            ("q_g_slpm", self.q_g_slpm),
            ("p_pump_bar", self.p_pump_bar),
            ("ramp_s", self.ramp_s),
        ] {
            ensure_field!(
                b[0].is_finite() && b[1].is_finite() && b[0] <= b[1] && b[0] > 0.0,
                format!("moves.{name}"),
                "[{}, {}] must be positive with low <= high",
                b[0],
                b[1]
            );
        }
        for (name, v) in [
            ("ramp_share", self.ramp_share),
            ("together_share", self.together_share),
        ] {
            ensure_field!(
                (0.0..=1.0).contains(&v),
                format!("moves.{name}"),
                "must lie in [0, 1], is {v}"
            );
        }
        Ok(())
    }

    /// The moves of a run of `duration_s`, seeded: scenario events on Q_g,i and P_pump.
    pub fn schedule(&self, duration_s: f64, seed: u64) -> Vec<Event> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut events = Vec::new();
        let mut t = 0.0;
        loop {
            // Exponential gaps, whole seconds (events act at sample times).
            let u: f64 = rng.random_range(f64::EPSILON..1.0);
            t += (-u.ln() * self.mean_interval_s).max(1.0).round();
            if t >= duration_s {
                break;
            }
            let n = if rng.random_bool(self.together_share) {
                rng.random_range(2..=4)
            } else {
                1
            };
            // Inputs 0..3 are Q_g of wells 1..3, 3 is P_pump; n distinct ones.
            let mut inputs = [0usize, 1, 2, 3];
            for i in 0..n {
                let j = rng.random_range(i..4);
                inputs.swap(i, j);
            }
            let ramp = rng.random_bool(self.ramp_share);
            let duration = rng.random_range(self.ramp_s[0]..=self.ramp_s[1]).round();
            for &input in &inputs[..n] {
                let (target, well, box_) = if input < 3 {
                    (Target::QGSlpm, Some(input + 1), self.q_g_slpm)
                } else {
                    (Target::PPumpBar, None, self.p_pump_bar)
                };
                events.push(Event {
                    t_s: t,
                    target,
                    well,
                    kind: if ramp {
                        EventKind::Ramp
                    } else {
                        EventKind::Step
                    },
                    value: Some(rng.random_range(box_[0]..=box_[1])),
                    factor: None,
                    duration_s: ramp.then_some(duration),
                    tau_s: None,
                });
            }
            if ramp {
                // The next move starts after this ramp has ended.
                t += duration;
            }
        }
        events
    }
}

/// One batch run: a scenario (with its fault, if any) and a noise seed.
#[derive(Debug, Clone)]
pub struct RunSpec {
    /// What the report calls it (`nofault/seed1`, `scenario1/seed2`).
    pub label: String,
    pub scenario: Scenario,
    /// The fault (first valve event); none for a no-fault run.
    pub fault: Option<Fault>,
}

/// What one run left for the sweep.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub label: String,
    pub fault: Option<Fault>,
    /// Target names, in posterior order.
    pub targets: Vec<String>,
    /// Sample time of each predicted sample [s].
    pub t_s: Vec<f64>,
    /// Per target, per predicted sample: the smallest noise_k whose band holds the
    /// measurement (0 when the ensemble's own edges hold it).
    pub k_need: Vec<Vec<f32>>,
    /// Simulated plant time [s].
    pub simulated_s: f64,
    pub wall_s: f64,
    /// The sequential test's alarms, `[gain][h]`: (time, target index)
    /// ([`crate::sensitivity::false_alarm_seq`]); empty without its grid.
    pub seq_alarms: Vec<Vec<Vec<(f64, u8)>>>,
    /// The first sequential setting's standardised residuals, per sample and target (only
    /// with `--streams`).
    pub seq_z: Vec<f32>,
    /// The sensor check's alarms ([`crate::scoring::false_alarm_sensor`]).
    pub sensor_alarms: Vec<crate::scoring::false_alarm_sensor::SensorAlarm>,
    /// The meter check's alarms (it acts on the first sequential setting's alarms only).
    pub meter_alarms: Vec<crate::scoring::false_alarm_sensor::SensorAlarm>,
}

/// Samples per evaluation chunk: the K predictions of one chunk stay within a few MB.
const CHUNK: usize = 4096;

/// Simulate one run and evaluate the twin on every sample (no bus, no retraining).
pub fn run_once<T: twin_core::Real>(
    post: &Posterior<T>,
    run: &RunSpec,
    seq: Option<&SeqGrid>,
    meter_probe_every_s: f64,
    progress: &AtomicU64,
) -> anyhow::Result<RunResult> {
    let t0 = std::time::Instant::now();
    let spec = &post.spec;
    let n_nets = spec.networks.len();
    let mut sim = ScenarioRun::new(&run.scenario, RunOptions::default())
        .with_context(|| format!("{}: starting the plant", run.label))?;
    let mut hist = History::new(spec);
    let mut rows: Vec<Vec<f64>> = vec![Vec::new(); n_nets];
    let mut ys: Vec<Vec<f64>> = vec![Vec::new(); n_nets];
    let mut t_chunk: Vec<f64> = Vec::new();
    let mut out = RunResult {
        label: run.label.clone(),
        fault: run.fault,
        targets: spec.networks.iter().map(|n| n.target.clone()).collect(),
        t_s: Vec::new(),
        k_need: vec![Vec::new(); n_nets],
        simulated_s: 0.0,
        wall_s: 0.0,
        seq_alarms: Vec::new(),
        seq_z: Vec::new(),
        sensor_alarms: Vec::new(),
        meter_alarms: Vec::new(),
    };
    // The twin's physics is the nominal rig's; every plant of the batch differs from it.
    let mut meter = MeterCheck::new(
        MeterCheckConfig::default(),
        &plant_sim::PlantParams::default(),
    )
    .map_err(|e| anyhow::anyhow!("meter check: {e}"))?;
    let sensor_names = crate::detect::sensor_health::sensor_names(plant_sim::N_WELLS);
    let mut sensor_check = SensorCheck::new(SensorCheckConfig::default(), sensor_names.clone())?;
    let mut seq_run = seq.map(|g| SeqRun::new(post, g)).transpose()?;
    let mut reg = Vec::new();
    let mut scratch = Vec::new();
    let mut flush = |rows: &mut Vec<Vec<f64>>,
                     ys: &mut Vec<Vec<f64>>,
                     t_chunk: &mut Vec<f64>,
                     out: &mut RunResult|
     -> anyhow::Result<()> {
        if t_chunk.is_empty() {
            return Ok(());
        }
        for net in 0..n_nets {
            let preds = predict_batch(post, net, &rows[net])?;
            let ns = &spec.networks[net];
            for (i, y) in ys[net].iter().enumerate() {
                let members = &preds[i * post.k..(i + 1) * post.k];
                out.k_need[net].push(noise_k_needed(
                    members,
                    *y,
                    &spec.band,
                    ns.noise_std,
                    &mut scratch,
                ) as f32);
            }
            rows[net].clear();
            ys[net].clear();
        }
        out.t_s.append(t_chunk);
        Ok(())
    };
    let run_id = run.label.clone();
    while let Some(sample) = sim
        .next_sample()
        .with_context(|| format!("{}: simulating sample {}", run.label, sim.seq()))?
    {
        // Exactly what the twin sees: the sensor part of the plant/meas message.
        let meas: Meas = sample_to_meas(&run_id, &sample, false);
        if hist.ready() {
            let mut all = true;
            for net in 0..n_nets {
                let target = &spec.networks[net].target;
                let Some(y) = meas.value(target) else {
                    all = false;
                    break;
                };
                hist.regressors_into(net, &mut reg);
                rows[net].extend_from_slice(&reg);
                ys[net].push(y);
            }
            anyhow::ensure!(all, "{}: a target is not a sensor variable", run.label);
            t_chunk.push(meas.t_s);
        }
        hist.push(|name| meas.value(name))
            .with_context(|| format!("{}: sample {}", run.label, meas.seq))?;
        let mut fired = Vec::new();
        if let Some(s) = seq_run.as_mut() {
            let before = s.alarms.first().and_then(|a| a.first()).map_or(0, Vec::len);
            s.push(&meas)
                .with_context(|| format!("{}: sample {} (sequential test)", run.label, meas.seq))?;
            if let Some(a) = s.alarms.first().and_then(|a| a.first()) {
                fired.extend(
                    a[before..]
                        .iter()
                        .map(|&(_, i)| out.targets[i as usize].clone()),
                );
            }
        }
        let readings = crate::detect::sensor_health::readings(&meas, &sensor_names);
        for ev in sensor_check.update(meas.t_s, &readings) {
            if let SensorEvent::Fault { sensor, check, .. } = ev {
                let i = sensor_names.iter().position(|n| *n == sensor).unwrap_or(0);
                out.sensor_alarms.push((meas.t_s, i as u8, check.as_str()));
            }
        }
        let isolated: Vec<String> = (0..sensor_names.len())
            .filter(|&i| sensor_check.fault(i).is_some())
            .map(|i| sensor_names[i].clone())
            .collect();
        if run.fault.is_none()
            && meter_probe_every_s > 0.0
            && meas.t_s > 0.0
            && (meas.t_s % meter_probe_every_s) < run.scenario.dt_s
        {
            fired.extend(out.targets.iter().cloned());
        }
        let rig = crate::detect::sensor_health::rig_sample(&meas);
        for ev in meter
            .update(&rig, &fired, &isolated)
            .with_context(|| format!("{}: sample {} (meter check)", run.label, meas.seq))?
        {
            if let MeterEvent::Fault { sensor, check, .. } = ev {
                let i = sensor_names.iter().position(|n| *n == sensor).unwrap_or(0);
                let check = if check == "drift" { "drift" } else { "bias" };
                out.meter_alarms.push((meas.t_s, i as u8, check));
            }
        }
        out.simulated_s = meas.t_s + run.scenario.dt_s;
        if t_chunk.len() == CHUNK {
            flush(&mut rows, &mut ys, &mut t_chunk, &mut out)?;
            progress.fetch_add(CHUNK as u64, Ordering::Relaxed);
        }
    }
    let rest = t_chunk.len() as u64;
    flush(&mut rows, &mut ys, &mut t_chunk, &mut out)?;
    progress.fetch_add(rest, Ordering::Relaxed);
    if let Some(s) = seq_run {
        out.seq_alarms = s.alarms;
        out.seq_z = s.z;
    }
    out.wall_s = t0.elapsed().as_secs_f64();
    Ok(out)
}

/// The smallest `noise_k` at which the band of `members` (the spec's kind, widened by
/// `noise_k * noise_std` on each side, as [`twin_core::band`]) contains `y`.
pub fn noise_k_needed(
    members: &[f64],
    y: f64,
    band: &twin_core::spec::BandSpec,
    noise_std: f64,
    scratch: &mut Vec<f64>,
) -> f64 {
    let (lo, hi) = match band.kind {
        BandKind::Minmax => members
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            }),
        BandKind::Quantile => {
            let b = twin_core::band(
                members,
                &twin_core::spec::BandSpec {
                    noise_k: 0.0,
                    ..*band
                },
                0.0,
                scratch,
            );
            (b.lower, b.upper)
        }
    };
    let gap = (lo - y).max(y - hi).max(0.0);
    if gap == 0.0 {
        0.0
    } else if noise_std > 0.0 {
        gap / noise_std
    } else {
        f64::INFINITY
    }
}

/// A band level: a name (the coverage it was calibrated to on validation data) and its
/// `noise_k`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Level {
    pub name: String,
    pub noise_k: f64,
}

/// The band levels of a posterior: the file's own, plus the validation-calibrated levels the
/// pipeline recorded in `provenance.band.levels`.
pub fn levels_of(spec: &twin_core::Spec) -> Vec<Level> {
    let mut out = vec![Level {
        name: "file".into(),
        noise_k: spec.band.noise_k,
    }];
    if let Some(map) = spec
        .provenance
        .pointer("/band/levels")
        .and_then(|v| v.as_object())
    {
        for (name, v) in map {
            if let Some(k) = v.as_f64() {
                out.push(Level {
                    name: name.clone(),
                    noise_k: k,
                });
            }
        }
    }
    out.sort_by(|a, b| a.noise_k.total_cmp(&b.noise_k));
    out.dedup_by(|a, b| {
        (a.noise_k - b.noise_k).abs() < 1e-12 && {
            // Keep the coverage name rather than "file" for the same noise_k.
            if b.name == "file" {
                b.name = a.name.clone();
            }
            true
        }
    });
    out
}

/// Alarms of one run at one setting: the rising edges of "some target's Z_k > sensitivity"
/// (each one a trigger of the node), and the first sample at or after `from_t` at which it
/// fires (the detection of a fault there, even if a false alarm was still on).
fn alarms(
    run: &RunResult,
    noise_k: f64,
    cfg: TrackerConfig,
    from_t: Option<f64>,
) -> anyhow::Result<(Vec<f64>, Option<f64>)> {
    let mut trackers: Vec<Tracker> = run
        .targets
        .iter()
        .map(|_| Tracker::new(cfg))
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("MH {}: {e}", cfg.horizon_samples))?;
    let k = noise_k as f32;
    let mut was = false;
    let mut edges = Vec::new();
    let mut first = None;
    for (i, &t) in run.t_s.iter().enumerate() {
        let mut fired = false;
        for (tr, kn) in trackers.iter_mut().zip(&run.k_need) {
            fired |= tr.push(kn[i] > k).1;
        }
        if fired && !was {
            edges.push(t);
        }
        if fired && first.is_none() && from_t.is_some_and(|f| t >= f) {
            first = Some(t);
        }
        was = fired;
    }
    Ok((edges, first))
}

/// One setting's figures over all runs.
#[derive(Debug, Clone, Serialize)]
pub struct SettingReport {
    pub level: String,
    pub noise_k: f64,
    pub mh: usize,
    pub sensitivity: usize,
    /// Fraction of no-fault samples (all targets) inside the band.
    pub coverage_nofault: f64,
    /// False alarms over the no-fault runs, and in the fault runs before their fault.
    pub false_alarms: usize,
    pub nofault_days: f64,
    pub false_alarms_per_24h: f64,
    /// No-fault days per false alarm (`null`: none in the no-fault time).
    pub arl_days: Option<f64>,
    /// One-sided 95 % lower bound on the ARL from the Poisson count.
    pub arl_days_lower95: f64,
    /// False alarms in the stressed no-fault runs (sensor noise above the rig's, the same
    /// operator moves), and their days.
    pub stress_false_alarms: usize,
    pub stress_days: f64,
    /// Stressed days per false alarm (`null`: none).
    pub stress_arl_days: Option<f64>,
    /// Per fault scenario: detection delays [s] per seed (`null`: not detected).
    pub delays_s: BTreeMap<String, Vec<Option<f64>>>,
    /// Mean detection delay over every fault run [s] (`null` if one was missed).
    pub mean_delay_s: Option<f64>,
    pub max_delay_s: Option<f64>,
    pub all_detected: bool,
}

/// The 95 % upper bound on a Poisson mean after observing `n` events (exact: the `lambda`
/// with P(N <= n; lambda) = 0.05, by bisection on the cumulative sum).
pub fn poisson_upper95(n: usize) -> f64 {
    let cdf = |lam: f64| {
        let (mut term, mut sum) = ((-lam).exp(), 0.0);
        for i in 0..=n {
            if i > 0 {
                term *= lam / i as f64;
            }
            sum += term;
        }
        sum
    };
    let (mut lo, mut hi) = (0.0, 10.0 + 3.0 * n as f64);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if cdf(mid) > 0.05 { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// Every setting of the grid over all runs.
pub fn sweep(
    runs: &[RunResult],
    levels: &[Level],
    mhs: &[usize],
    sens: &[usize],
) -> anyhow::Result<Vec<SettingReport>> {
    let nominal = |r: &&RunResult| r.fault.is_none() && !r.label.starts_with(STRESS);
    let nofault_s: f64 = runs.iter().filter(nominal).map(|r| r.simulated_s).sum();
    let nofault_days = nofault_s / DAY_S;
    let stress_days: f64 = runs
        .iter()
        .filter(|r| r.label.starts_with(STRESS))
        .map(|r| r.simulated_s)
        .sum::<f64>()
        / DAY_S;
    let mut out = Vec::new();
    for level in levels {
        let (mut inside, mut total) = (0u64, 0u64);
        for r in runs.iter().filter(nominal) {
            for kn in &r.k_need {
                inside += kn.iter().filter(|&&v| v <= level.noise_k as f32).count() as u64;
                total += kn.len() as u64;
            }
        }
        for &mh in mhs {
            for &s in sens.iter().filter(|&&s| s < mh) {
                let cfg = TrackerConfig {
                    horizon_samples: mh,
                    sensitivity: s,
                };
                let mut false_alarms = 0;
                let mut stress_false_alarms = 0;
                let mut delays: BTreeMap<String, Vec<Option<f64>>> = BTreeMap::new();
                for r in runs {
                    let (edges, first) = alarms(r, level.noise_k, cfg, r.fault.map(|f| f.t_s))?;
                    match r.fault {
                        None if r.label.starts_with(STRESS) => stress_false_alarms += edges.len(),
                        None => false_alarms += edges.len(),
                        Some(f) => {
                            false_alarms += edges.iter().filter(|&&t| t < f.t_s).count();
                            let name = r.label.split('/').next().unwrap_or("").to_string();
                            delays
                                .entry(name)
                                .or_default()
                                .push(first.map(|t| t - f.t_s));
                        }
                    }
                }
                let all: Vec<Option<f64>> = delays.values().flatten().copied().collect();
                let all_detected = all.iter().all(Option::is_some);
                let got: Vec<f64> = all.iter().flatten().copied().collect();
                out.push(SettingReport {
                    level: level.name.clone(),
                    noise_k: level.noise_k,
                    mh,
                    sensitivity: s,
                    coverage_nofault: inside as f64 / total.max(1) as f64,
                    false_alarms,
                    nofault_days,
                    false_alarms_per_24h: false_alarms as f64 / nofault_days.max(1e-12),
                    arl_days: (false_alarms > 0).then(|| nofault_days / false_alarms as f64),
                    arl_days_lower95: nofault_days / poisson_upper95(false_alarms),
                    stress_false_alarms,
                    stress_days,
                    stress_arl_days: (stress_false_alarms > 0)
                        .then(|| stress_days / stress_false_alarms as f64),
                    mean_delay_s: (all_detected && !got.is_empty())
                        .then(|| got.iter().sum::<f64>() / got.len() as f64),
                    max_delay_s: (all_detected && !got.is_empty())
                        .then(|| got.iter().copied().fold(0.0, f64::max)),
                    all_detected,
                    delays_s: delays,
                });
            }
        }
    }
    Ok(out)
}

/// The shipped-default rule: the ARL to a false alarm is at least `min_arl_days` with 95 %
/// confidence (its one-sided lower bound from the Poisson count: with 90 no-fault days, no
/// alarm at all), no false alarm in the stressed run (sensor noise above the rig's: the
/// margin for a plant noisier than the one trained on), and every fault of every seed is
/// detected; then the shortest mean detection delay; ties: the narrower band, then the
/// shorter MH.
pub fn choose(settings: &[SettingReport], min_arl_days: f64) -> Option<&SettingReport> {
    settings
        .iter()
        .filter(|s| {
            s.all_detected && s.arl_days_lower95 >= min_arl_days && s.stress_false_alarms == 0
        })
        .min_by(|a, b| {
            a.mean_delay_s
                .unwrap_or(f64::INFINITY)
                .total_cmp(&b.mean_delay_s.unwrap_or(f64::INFINITY))
                .then(a.noise_k.total_cmp(&b.noise_k))
                .then(a.mh.cmp(&b.mh))
        })
}

/// Flags of `sensitivity batch`.
#[derive(Debug, Clone, clap::Args)]
pub struct BatchArgs {
    /// Posterior the twin serves.
    #[arg(
        long,
        value_name = "FILE",
        default_value = "models/default.safetensors"
    )]
    pub model: PathBuf,
    /// No-fault plant time per noise seed [days].
    #[arg(long, default_value_t = 30.0, value_name = "DAYS")]
    pub days: f64,
    /// Noise seeds (one no-fault run and one run of each fault scenario per seed).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// The no-fault runs' operating point and noise (its events and duration are replaced by
    /// the operator's moves and --days).
    #[arg(long, value_name = "FILE", default_value = "scenarios/baseline.toml")]
    pub baseline: PathBuf,
    /// Operator moves (TOML, the `MoveConfig` fields; built-in defaults without it).
    #[arg(long, value_name = "FILE")]
    pub moves: Option<PathBuf>,
    /// No operator moves in the no-fault runs (noise only).
    #[arg(long)]
    pub no_moves: bool,
    /// Sensor noise of the stressed no-fault run, as a multiple of the scenario's levels (1:
    /// no stressed run). The rule asks the setting to hold there too.
    #[arg(long, default_value_t = 1.2, value_name = "FACTOR")]
    pub stress_noise: f64,
    /// Plant time of the stressed no-fault run [days] (one seed).
    #[arg(long, default_value_t = 30.0, value_name = "DAYS")]
    pub stress_days: f64,
    /// Fault scenarios whose detection delay is reported, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_values_t = [
            "scenarios/scenario1.toml".to_string(),
            "scenarios/scenario2.toml".to_string(),
            "scenarios/scenario3.toml".to_string()
        ]
    )]
    pub faults: Vec<String>,
    /// Moving horizons MH [samples], comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [25usize, 50, 100, 200, 400])]
    pub mh: Vec<usize>,
    /// Sensitivity thresholds, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_values_t = [1usize, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20]
    )]
    pub sensitivity: Vec<usize>,
    /// More band levels to try, as noise_k values, comma-separated (beyond the file's and the
    /// validation-calibrated ones in its provenance).
    #[arg(long, value_delimiter = ',', value_name = "K")]
    pub noise_k: Vec<f64>,
    /// The sequential test's anchoring gains L, comma-separated (docs/DETECTION.md).
    #[arg(long, value_delimiter = ',', default_values_t = [0.01, 0.03, 0.1])]
    pub seq_gain: Vec<f64>,
    /// The sequential test's CUSUM allowances kappa [sigma], comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [0.5, 1.0])]
    pub seq_kappa: Vec<f64>,
    /// The sequential test's CUSUM thresholds h [sigma], comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [8.0, 12.0, 16.0, 24.0, 32.0, 48.0])]
    pub seq_h: Vec<f64>,
    /// The sequential test's move gate: threshold [units of the input's move scale] and
    /// lookback [samples] (docs/DETECTION.md).
    #[arg(long, default_value_t = CusumConfig::default().move_threshold)]
    pub seq_move_threshold: f64,
    #[arg(long, default_value_t = CusumConfig::default().move_lookback_samples)]
    pub seq_move_lookback: usize,
    /// Leave the sequential test out (the band's analysis only).
    #[arg(long)]
    pub no_seq: bool,
    /// Also write the sequential test's standardised residual streams (the first gain,
    /// kappa and h of its grid: give it the one setting to compare) to OUT/streams/, and run
    /// river's ADWIN and Page-Hinkley on the same samples (`python -m offline_train
    /// detector-compare --run OUT`), which writes detectors.json and prints their table
    /// beside the band's and the CUSUM's.
    #[arg(long)]
    pub streams: bool,
    /// Also arm the meter check every SECONDS of plant time in the no-fault and stressed
    /// runs, as if the sequential test had fired on every output of every well: the check
    /// acts only after the test's alarm, so without this its own false namings are never
    /// tried on the no-fault runs (0: off).
    #[arg(long, default_value_t = 0.0, value_name = "SECONDS")]
    pub meter_probe_every: f64,
    /// The no-fault (and stressed) runs' plants differ from the twin's physics: each well's
    /// theta_top drawn in +-REL (a `[mismatch]` per run, seeded by it).
    #[arg(long, default_value_t = 0.0, value_name = "REL")]
    pub mismatch_top: f64,
    /// The same for each well's theta_res.
    #[arg(long, default_value_t = 0.0, value_name = "REL")]
    pub mismatch_res: f64,
    /// Smallest acceptable ARL to a false alarm [days] for the recommended setting.
    #[arg(long, default_value_t = 30.0, value_name = "DAYS")]
    pub min_arl_days: f64,
    /// Output folder: false_alarm.json, false_alarm.csv (and the figure, drawn by Python).
    #[arg(long, value_name = "DIR", default_value = "runs/false_alarm")]
    pub out: PathBuf,
    /// Evaluate in f32 (the twin's default is f64).
    #[arg(long)]
    pub f32: bool,
    /// Do not draw false_alarm.png.
    #[arg(long)]
    pub no_figure: bool,
    /// Python interpreter with the offline_train package (for the figure) [default:
    /// $GASLIFT_PYTHON, .venv/bin/python, python3].
    #[arg(long, value_name = "FILE")]
    pub python: Option<PathBuf>,
}

/// `false_alarm.json`.
#[derive(Debug, Clone, Serialize)]
pub struct BatchReport {
    pub schema_version: u32,
    pub model: String,
    pub posterior_version: u64,
    pub seeds: u64,
    pub nofault_days: f64,
    pub moves: Option<MoveConfig>,
    pub faults: Vec<String>,
    pub runs: Vec<RunInfo>,
    pub levels: Vec<Level>,
    pub rule: String,
    pub chosen: Option<SettingReport>,
    /// The paper's tracker (MH 100, sensitivity 1) at the file's band level.
    pub paper: Option<SettingReport>,
    /// The shipped tracker (`plant_sim::TrackerConfig::default`) at the file's band level.
    pub shipped: Option<SettingReport>,
    pub settings: Vec<SettingReport>,
    /// The sequential test on the anchored residual, every setting of its grid, and the one
    /// its rule chose (`null`: none met it, or `--no-seq`).
    pub sequential: Vec<SeqSetting>,
    pub sequential_chosen: Option<SeqSetting>,
    /// The model-free sensor check (its shipped settings) on every run.
    pub sensor_check: crate::scoring::false_alarm_sensor::SensorCheckReport,
    /// The meter check (a bias or drift of one output against its well's physics, after the
    /// sequential test's alarm), its shipped settings, on every run.
    pub meter_check: crate::scoring::false_alarm_sensor::SensorCheckReport,
    /// `--meter-probe-every`: the meter check was also armed this often in the no-fault and
    /// stressed runs [s] (0: only by the test's alarms).
    pub meter_probe_every_s: f64,
    /// The no-fault plants' `[mismatch]` spreads (theta_top, theta_res), if any.
    pub mismatch: Option<[f64; 2]>,
    pub wall_s: f64,
    /// Wall time of the simulation and twin evaluation per simulated day [s].
    pub wall_s_per_simulated_day: f64,
}

/// One run's bookkeeping.
#[derive(Debug, Clone, Serialize)]
pub struct RunInfo {
    pub label: String,
    pub simulated_days: f64,
    pub samples: usize,
    pub wall_s: f64,
}

/// The no-fault plant's draw for `seed`, when the batch asks for one.
fn mismatch_of(args: &BatchArgs, seed: u64) -> Option<plant_sim::Mismatch> {
    (args.mismatch_top > 0.0 || args.mismatch_res > 0.0).then_some(plant_sim::Mismatch {
        seed: 77_000 + seed,
        theta_top_rel: args.mismatch_top,
        theta_res_rel: args.mismatch_res,
        rho_l_rel: 0.0,
        mu_rel: 0.0,
    })
}

/// The runs of a batch analysis.
pub fn plan(args: &BatchArgs) -> anyhow::Result<(Vec<RunSpec>, Option<MoveConfig>)> {
    anyhow::ensure!(
        args.days.is_finite() && args.days > 0.0,
        "--days must be > 0"
    );
    anyhow::ensure!(args.seeds >= 1, "--seeds must be >= 1");
    let moves = if args.no_moves {
        None
    } else {
        let m = match &args.moves {
            Some(p) => toml_file::load_checked(p, "move schedule", MoveConfig::validate)?,
            None => {
                let m = MoveConfig::default();
                m.validate()?;
                m
            }
        };
        Some(m)
    };
    anyhow::ensure!(
        args.stress_noise.is_finite() && args.stress_noise >= 1.0,
        "--stress-noise must be >= 1 (1: no stressed run), is {}",
        args.stress_noise
    );
    let base = Scenario::from_file(&args.baseline)?;
    let mut runs = Vec::new();
    if args.stress_noise > 1.0 && args.stress_days > 0.0 {
        let mut s = base.clone();
        s.name = "stress".into();
        s.duration_s = args.stress_days * DAY_S;
        s.noise.seed = base.noise.seed.wrapping_add(999_983);
        let l = &mut s.noise.levels;
        let f = args.stress_noise;
        l.q_l_lpm.iter_mut().for_each(|v| *v *= f);
        l.p_rh_mbar.iter_mut().for_each(|v| *v *= f);
        l.q_g_slpm.iter_mut().for_each(|v| *v *= f);
        l.p_pump_mbar *= f;
        s.events = moves
            .as_ref()
            .map(|m| m.schedule(s.duration_s, 999))
            .unwrap_or_default();
        s.mismatch = mismatch_of(args, 999);
        runs.push(RunSpec {
            label: format!("{STRESS}noise_x{f}"),
            scenario: s,
            fault: None,
        });
    }
    for seed in 1..=args.seeds {
        let mut s = base.clone();
        s.name = format!("nofault-seed{seed}");
        s.duration_s = args.days * DAY_S;
        s.noise.seed = base.noise.seed.wrapping_add(1000 * seed);
        s.events = moves
            .as_ref()
            .map(|m| m.schedule(s.duration_s, seed))
            .unwrap_or_default();
        s.mismatch = mismatch_of(args, seed);
        s.validate()
            .map_err(|e| anyhow::anyhow!("the no-fault run of seed {seed}: {e:?}"))?;
        runs.push(RunSpec {
            label: format!("nofault/seed{seed}"),
            scenario: s,
            fault: None,
        });
        for f in &args.faults {
            let mut s = Scenario::from_file(f)?;
            let fault = Fault::of(&s);
            anyhow::ensure!(fault.is_some(), "{f}: no fault event, not a fault scenario");
            s.noise.seed = s.noise.seed.wrapping_add(1000 * (seed - 1));
            runs.push(RunSpec {
                label: format!("{}/seed{seed}", s.name),
                scenario: s,
                fault,
            });
        }
    }
    Ok((runs, moves))
}

/// Run every batch run, on up to `available_parallelism` threads, with a progress bar.
pub fn run_all<T: twin_core::Real>(
    post: &Posterior<T>,
    runs: &[RunSpec],
    seq: Option<&SeqGrid>,
    meter_probe_every_s: f64,
) -> anyhow::Result<Vec<RunResult>> {
    let total: u64 = runs.iter().map(|r| r.scenario.n_samples()).sum();
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} samples ({per_sec}, eta {eta}) {msg}",
        )
        .expect("static template"),
    );
    let progress = AtomicU64::new(0);
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(runs.len())
        .max(1);
    let next = AtomicU64::new(0);
    let results: Vec<anyhow::Result<Vec<(usize, RunResult)>>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed) as usize;
                        if i >= runs.len() {
                            return Ok(mine);
                        }
                        mine.push((
                            i,
                            run_once(post, &runs[i], seq, meter_probe_every_s, &progress)?,
                        ));
                    }
                })
            })
            .collect();
        while !workers.iter().all(|w| w.is_finished()) {
            bar.set_position(progress.load(Ordering::Relaxed));
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
        workers
            .into_iter()
            .map(|w| {
                w.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a run panicked")))
            })
            .collect()
    });
    bar.finish_and_clear();
    let mut all = Vec::new();
    for r in results {
        all.extend(r?);
    }
    all.sort_by_key(|(i, _)| *i);
    Ok(all.into_iter().map(|(_, r)| r).collect())
}

/// The whole command: plan, run, sweep, choose, write; returns the report and a table.
pub fn run_batch(args: &BatchArgs) -> anyhow::Result<(BatchReport, String)> {
    let t0 = std::time::Instant::now();
    // Before hours of simulation, not after.
    anyhow::ensure!(
        !(args.streams && args.no_seq),
        "--streams needs the sequential test (not --no-seq)"
    );
    let bytes = std::fs::read(&args.model)
        .with_context(|| format!("reading the model {}", args.model.display()))?;
    let (runs, moves) = plan(args)?;
    let grid = (!args.no_seq).then(|| SeqGrid {
        gains: args.seq_gain.clone(),
        kappas: args.seq_kappa.clone(),
        h: args.seq_h.clone(),
        base: CusumConfig {
            move_threshold: args.seq_move_threshold,
            move_lookback_samples: args.seq_move_lookback,
            ..CusumConfig::default()
        },
        record_z: args.streams,
    });
    let (results, spec) = if args.f32 {
        let p = Posterior::<f32>::from_bytes(&bytes)?;
        (
            run_all(&p, &runs, grid.as_ref(), args.meter_probe_every)?,
            p.spec,
        )
    } else {
        let p = Posterior::<f64>::from_bytes(&bytes)?;
        (
            run_all(&p, &runs, grid.as_ref(), args.meter_probe_every)?,
            p.spec,
        )
    };
    let sequential = grid
        .as_ref()
        .map(|g| crate::sensitivity::false_alarm_seq::sweep(&results, g))
        .unwrap_or_default();
    let sequential_chosen =
        crate::sensitivity::false_alarm_seq::choose(&sequential, args.min_arl_days).cloned();
    let mut levels = levels_of(&spec);
    for &k in &args.noise_k {
        anyhow::ensure!(k.is_finite() && k >= 0.0, "--noise-k {k}: must be >= 0");
        levels.push(Level {
            name: format!("k={k}"),
            noise_k: k,
        });
    }
    levels.sort_by(|a, b| a.noise_k.total_cmp(&b.noise_k));
    let eval_wall: f64 = results.iter().map(|r| r.wall_s).sum();
    let sim_days: f64 = results.iter().map(|r| r.simulated_s).sum::<f64>() / DAY_S;
    let mut settings = sweep(&results, &levels, &args.mh, &args.sensitivity)?;
    // The paper's (100, 1) at the file's level, for comparison, if the grid lacks it.
    let file_level = levels
        .iter()
        .find(|l| (l.noise_k - spec.band.noise_k).abs() < 1e-12)
        .cloned()
        .unwrap_or(Level {
            name: "file".into(),
            noise_k: spec.band.noise_k,
        });
    let paper = sweep(&results, std::slice::from_ref(&file_level), &[100], &[1])?
        .into_iter()
        .next();
    let chosen = choose(&settings, args.min_arl_days).cloned();
    // The shipped tracker at the file's level: what the sequential test is compared with.
    let shipped_tracker = plant_sim::TrackerConfig::default();
    let shipped = sweep(
        &results,
        std::slice::from_ref(&file_level),
        &[shipped_tracker.mh],
        &[shipped_tracker.sensitivity],
    )?
    .into_iter()
    .next();
    settings.sort_by(|a, b| {
        a.noise_k
            .total_cmp(&b.noise_k)
            .then(a.mh.cmp(&b.mh))
            .then(a.sensitivity.cmp(&b.sensitivity))
    });
    let report = BatchReport {
        schema_version: REPORT_SCHEMA_VERSION,
        model: args.model.display().to_string(),
        posterior_version: spec.version,
        seeds: args.seeds,
        nofault_days: settings.first().map_or(0.0, |s| s.nofault_days),
        moves,
        faults: args.faults.clone(),
        runs: results
            .iter()
            .map(|r| RunInfo {
                label: r.label.clone(),
                simulated_days: r.simulated_s / DAY_S,
                samples: r.t_s.len(),
                wall_s: r.wall_s,
            })
            .collect(),
        levels,
        rule: format!(
            "ARL to a false alarm >= {d} days with 95 % confidence (the Poisson lower bound of \
             the no-fault count), no false alarm in the stressed run (sensor noise x{f}), and \
             every fault of every seed detected; then the shortest mean detection delay; ties: the \
             narrower band, then the shorter MH",
            d = args.min_arl_days,
            f = args.stress_noise
        ),
        chosen,
        paper,
        shipped,
        settings,
        sequential,
        sequential_chosen,
        sensor_check: crate::scoring::false_alarm_sensor::summarise(
            &runs,
            &results,
            &crate::detect::sensor_health::sensor_names(plant_sim::N_WELLS),
            |r| &r.sensor_alarms,
        ),
        meter_check: crate::scoring::false_alarm_sensor::summarise(
            &runs,
            &results,
            &crate::detect::sensor_health::sensor_names(plant_sim::N_WELLS),
            |r| &r.meter_alarms,
        ),
        meter_probe_every_s: args.meter_probe_every,
        mismatch: (args.mismatch_top > 0.0 || args.mismatch_res > 0.0)
            .then_some([args.mismatch_top, args.mismatch_res]),
        wall_s: t0.elapsed().as_secs_f64(),
        wall_s_per_simulated_day: eval_wall / sim_days.max(1e-12),
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    write_outputs(&report, &args.out)?;
    if args.streams {
        crate::sensitivity::detector_streams::write(
            &args.out.join("streams"),
            &results,
            args,
            &spec,
        )?;
        crate::shared::common::run_python(
            &crate::shared::common::python_interpreter(args.python.as_deref()),
            &[
                "detector-compare".as_ref(),
                "--run".as_ref(),
                args.out.as_os_str(),
            ],
        )?;
    }
    if !args.no_figure {
        crate::shared::common::draw_with_python(
            &crate::shared::common::python_interpreter(args.python.as_deref()),
            &[
                "false-alarm-figure".as_ref(),
                "--run".as_ref(),
                args.out.as_os_str(),
            ],
            args.out.join("false_alarm.png"),
        );
    }
    let table = format_report(&report);
    Ok((report, table))
}

fn write_outputs(r: &BatchReport, dir: &Path) -> anyhow::Result<()> {
    let path = dir.join("false_alarm.json");
    std::fs::write(&path, serde_json::to_string_pretty(r)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    let mut csv = String::from(
        "level,noise_k,mh,sensitivity,coverage_nofault,false_alarms,nofault_days,\
         false_alarms_per_24h,arl_days,arl_days_lower95,stress_false_alarms,stress_days,mean_delay_s,\
         max_delay_s,all_detected",
    );
    let faults: Vec<&String> = r
        .settings
        .first()
        .map(|s| s.delays_s.keys().collect())
        .unwrap_or_default();
    for f in &faults {
        let _ = write!(csv, ",{f}_mean_delay_s");
    }
    csv.push('\n');
    let opt = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x}"));
    for s in &r.settings {
        let _ = write!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            s.level,
            s.noise_k,
            s.mh,
            s.sensitivity,
            s.coverage_nofault,
            s.false_alarms,
            s.nofault_days,
            s.false_alarms_per_24h,
            opt(s.arl_days),
            s.arl_days_lower95,
            s.stress_false_alarms,
            s.stress_days,
            opt(s.mean_delay_s),
            opt(s.max_delay_s),
            s.all_detected
        );
        for f in &faults {
            let d = &s.delays_s[*f];
            let mean = d
                .iter()
                .all(Option::is_some)
                .then(|| d.iter().flatten().sum::<f64>() / d.len().max(1) as f64);
            let _ = write!(csv, ",{}", opt(mean));
        }
        csv.push('\n');
    }
    let path = dir.join("false_alarm.csv");
    std::fs::write(&path, csv).with_context(|| format!("writing {}", path.display()))
}

/// The report as a table, for the terminal.
pub fn format_report(r: &BatchReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "false-alarm analysis of {} (v{}): {:.1} no-fault days over {} seed(s), faults {:?}; \
         {:.2} s wall per simulated day",
        r.model, r.posterior_version, r.nofault_days, r.seeds, r.faults, r.wall_s_per_simulated_day
    );
    let _ = writeln!(
        out,
        "{:>8} {:>8} {:>5} {:>5} {:>9} {:>8} {:>10} {:>10} {:>10} {:>11}",
        "level",
        "noise_k",
        "MH",
        "sens",
        "coverage",
        "alarms",
        "FA/24h",
        "ARL_d",
        "ARL_lo95",
        "mean_delay"
    );
    let row = |out: &mut String, s: &SettingReport, mark: &str| {
        let _ = writeln!(
            out,
            "{:>8} {:>8.3} {:>5} {:>5} {:>8.4}% {:>8} {:>10.4} {:>10} {:>10.1} {:>8} {:>11} {mark}",
            s.level,
            s.noise_k,
            s.mh,
            s.sensitivity,
            100.0 * s.coverage_nofault,
            s.false_alarms,
            s.false_alarms_per_24h,
            s.arl_days
                .map_or(format!(">{:.0}", s.nofault_days), |a| format!("{a:.2}")),
            s.arl_days_lower95,
            s.stress_false_alarms,
            s.mean_delay_s
                .map_or("missed".into(), |d| format!("{d:.0} s")),
        );
    };
    for s in &r.settings {
        let mark = if r.chosen.as_ref().is_some_and(|c| {
            c.noise_k == s.noise_k && c.mh == s.mh && c.sensitivity == s.sensitivity
        }) {
            "<- chosen"
        } else {
            ""
        };
        row(&mut out, s, mark);
    }
    if let Some(p) = &r.paper {
        let _ = writeln!(
            out,
            "the paper's (MH 100, sensitivity 1) at the file's level:"
        );
        row(&mut out, p, "");
    }
    let _ = writeln!(out, "rule: {}", r.rule);
    match &r.chosen {
        Some(c) => {
            let _ = writeln!(
                out,
                "chosen: level {} (noise_k {:.3}), MH {}, sensitivity {}: {} false alarm(s) in \
                 {:.1} days, mean detection delay {}",
                c.level,
                c.noise_k,
                c.mh,
                c.sensitivity,
                c.false_alarms,
                c.nofault_days,
                c.mean_delay_s.map_or("-".into(), |d| format!("{d:.0} s"))
            );
        }
        None => {
            let _ = writeln!(out, "chosen: none of the settings meets the rule");
        }
    }
    if !r.sequential.is_empty() {
        out.push_str(&crate::sensitivity::false_alarm_seq::format(
            &r.sequential,
            r.sequential_chosen.as_ref(),
            r.shipped.as_ref().map(|c| &c.delays_s),
        ));
    }
    out.push_str(&crate::scoring::false_alarm_sensor::format(
        "sensor check (model-free, per sensor)",
        &r.sensor_check,
    ));
    let title = if r.meter_probe_every_s > 0.0 {
        format!(
            "meter check (one output against its well's physics, after the sequential test's \
             alarm; in the no-fault runs also armed every {:.0} s on every output)",
            r.meter_probe_every_s
        )
    } else {
        "meter check (one output against its well's physics, after the sequential test's alarm)"
            .to_string()
    };
    out.push_str(&crate::scoring::false_alarm_sensor::format(
        &title,
        &r.meter_check,
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_k_needed_is_the_band_edge() {
        let spec = twin_core::spec::BandSpec::default();
        let m = [1.0, 2.0, 3.0];
        let mut s = Vec::new();
        assert_eq!(noise_k_needed(&m, 2.5, &spec, 0.5, &mut s), 0.0);
        assert!((noise_k_needed(&m, 4.0, &spec, 0.5, &mut s) - 2.0).abs() < 1e-12);
        assert!((noise_k_needed(&m, 0.0, &spec, 0.25, &mut s) - 4.0).abs() < 1e-12);
        assert_eq!(noise_k_needed(&m, 0.0, &spec, 0.0, &mut s), f64::INFINITY);
        // The twin's band at exactly that noise_k contains the value (edges count as inside).
        let b = twin_core::band(
            &m,
            &twin_core::spec::BandSpec {
                noise_k: 2.0,
                ..spec
            },
            0.5,
            &mut s,
        );
        assert!(b.contains(4.0) && !b.contains(4.0 + 1e-9));
    }

    #[test]
    fn poisson_bound_matches_known_values() {
        // Zero events: -ln(0.05) = 2.996; one: 4.744; five: 10.513.
        assert!((poisson_upper95(0) - 2.9957).abs() < 1e-3);
        assert!((poisson_upper95(1) - 4.7439).abs() < 1e-3);
        assert!((poisson_upper95(5) - 10.5130).abs() < 1e-3);
    }

    fn run(k_need: Vec<Vec<f32>>, fault: Option<f64>) -> RunResult {
        let n = k_need[0].len();
        RunResult {
            label: if fault.is_some() {
                "f/seed1"
            } else {
                "nofault/seed1"
            }
            .into(),
            fault: fault.map(|t_s| Fault { t_s, well: Some(1) }),
            targets: (0..k_need.len()).map(|i| format!("t{i}")).collect(),
            t_s: (0..n).map(|i| i as f64).collect(),
            k_need,
            simulated_s: n as f64,
            wall_s: 0.0,
            seq_alarms: Vec::new(),
            seq_z: Vec::new(),
            sensor_alarms: Vec::new(),
            meter_alarms: Vec::new(),
        }
    }

    #[test]
    fn the_sweep_counts_alarms_and_delays_per_setting() {
        // No-fault: target 0 has three isolated outliers at k_need 3 (alarms only when the
        // level is below 3 and MH/sensitivity let single samples through).
        let mut a = vec![0.0f32; 1000];
        for i in [100, 400, 700] {
            a[i] = 3.0;
        }
        let nofault = run(vec![a, vec![0.0; 1000]], None);
        // Fault at 500: target 1 far outside from then on.
        let mut b = vec![0.0f32; 1000];
        b[500..].iter_mut().for_each(|v| *v = 10.0);
        let fault = run(vec![vec![0.0; 1000], b], Some(500.0));
        let levels = [
            Level {
                name: "low".into(),
                noise_k: 2.0,
            },
            Level {
                name: "high".into(),
                noise_k: 4.0,
            },
        ];
        let s = sweep(&[nofault, fault], &levels, &[50], &[0, 2]).unwrap();
        let get = |k: f64, sens: usize| {
            s.iter()
                .find(|x| x.noise_k == k && x.sensitivity == sens)
                .unwrap()
        };
        assert_eq!(get(2.0, 0).false_alarms, 3);
        assert_eq!(get(2.0, 2).false_alarms, 0);
        assert_eq!(get(4.0, 0).false_alarms, 0);
        assert_eq!(get(2.0, 0).delays_s["f"], vec![Some(0.0)]);
        assert_eq!(get(4.0, 2).delays_s["f"], vec![Some(2.0)]);
        assert!((get(2.0, 0).coverage_nofault - 0.9985).abs() < 1e-12);
        assert_eq!(get(4.0, 0).coverage_nofault, 1.0);
        // The rule: no false alarm and detected, then the shortest delay, then the narrower
        // band: level 4 with sensitivity 0 detects at once and never false-alarms.
        // 1000 s of no-fault time: no alarm gives an ARL lower bound of 0.0039 days, three
        // alarms 0.0015.
        let c = choose(&s, 0.002).unwrap();
        assert_eq!((c.noise_k, c.sensitivity), (4.0, 0));
        assert_eq!(choose(&s, 1e9).map(|c| c.sensitivity), None);
        // A false alarm still on at the fault: the detection is the first firing sample at
        // or after it, not the next rising edge.
        let mut c = vec![0.0f32; 100];
        c[40..].iter_mut().for_each(|v| *v = 10.0);
        let on = run(vec![c], Some(50.0));
        let s = sweep(&[on], &levels[..1], &[10], &[0]).unwrap();
        assert_eq!(s[0].delays_s["f"], vec![Some(0.0)]);
        assert_eq!(s[0].false_alarms, 1);
    }

    #[test]
    fn operator_moves_stay_in_the_box_and_are_valid_events() {
        let m = MoveConfig::default();
        let ev = m.schedule(10.0 * DAY_S, 3);
        // About one move every 30 min (plus ramp time), some of several inputs at once.
        let moves = ev.windows(2).filter(|w| w[0].t_s != w[1].t_s).count() + 1;
        assert!((300..600).contains(&moves), "{moves} moves");
        assert!(ev.len() > moves, "no joint moves");
        for e in &ev {
            let v = e.value.unwrap();
            match e.target {
                Target::QGSlpm => assert!((1.0..=5.0).contains(&v) && e.well.is_some()),
                Target::PPumpBar => assert!((1.3..=2.0).contains(&v) && e.well.is_none()),
                t => panic!("an operator does not move {t:?}: a fault"),
            }
        }
        assert!(ev.iter().any(|e| e.kind == EventKind::Ramp));
        assert!(ev.iter().any(|e| e.kind == EventKind::Step));
        assert!(
            ev.windows(2).any(|w| w[0].t_s == w[1].t_s),
            "no joint moves"
        );
        let mut s = Scenario::from_file("scenarios/baseline.toml").unwrap();
        s.duration_s = 10.0 * DAY_S;
        s.events = ev;
        s.validate().unwrap();
        assert_eq!(m.schedule(10.0 * DAY_S, 3), s.events);
    }
}
