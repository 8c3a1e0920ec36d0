//! The sequential test on the anchored residual in `sensitivity batch` (issue #25 item 2):
//! the same runs as the band's false-alarm analysis ([`crate::sensitivity::false_alarm`]), the same sensor
//! samples, and a grid of anchoring gains L and CUSUM thresholds h, so that the band's
//! counting and the new test stand in one table, chosen by one rule.
//!
//! Per run and gain, one `twin_core::Anchored` (the posterior-mean network) gives each
//! target's residual; per threshold, one `cognitive::cusum::Cusum` keeps its alarms. Only the
//! alarm times are kept (a 90-day run is 7.8 million samples). The move gate reads the
//! measured inputs, never the schedule.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use bus::msg::Meas;
use cognitive::cusum::{Cusum, CusumConfig};
use serde::Serialize;
use twin_core::{Anchored, Posterior};

use crate::sensitivity::false_alarm::{DAY_S, RunResult, STRESS, poisson_upper95};

/// The grid: gains L, allowances kappa and thresholds h (the rest at their defaults).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeqGrid {
    pub gains: Vec<f64>,
    pub kappas: Vec<f64>,
    pub h: Vec<f64>,
    pub base: CusumConfig,
    /// Keep the standardised residual stream of the first gain and setting (for other
    /// detectors to run on the same samples: `sensitivity batch --streams`).
    pub record_z: bool,
}

impl SeqGrid {
    /// The tests run on each gain's residual: every (kappa, h).
    fn tests(&self) -> Vec<CusumConfig> {
        self.kappas
            .iter()
            .flat_map(|&kappa| {
                self.h.iter().map(move |&h| CusumConfig {
                    kappa,
                    h,
                    ..self.base
                })
            })
            .collect()
    }
}

/// One run's sequential tests, sample by sample.
#[derive(Debug)]
pub struct SeqRun<T> {
    mean: Posterior<T>,
    sims: Vec<Anchored<T>>,
    /// tests[gain][j], j over [`SeqGrid::tests`].
    tests: Vec<Vec<Cusum>>,
    inputs: Vec<String>,
    /// alarms[gain][j]: (time, target index).
    pub alarms: Vec<Vec<Vec<(f64, u8)>>>,
    /// With `record_z`: per sample, each target's standardised residual (NaN: none taken),
    /// target-major within a sample.
    pub z: Vec<f32>,
    record_z: bool,
    u: Vec<f64>,
}

impl<T: twin_core::Real> SeqRun<T> {
    pub fn new(post: &Posterior<T>, grid: &SeqGrid) -> anyhow::Result<Self> {
        let mean = post.mean_network();
        let floors: Vec<f64> = post.spec.networks.iter().map(|n| n.noise_std).collect();
        let (inputs, scales) = crate::detect::sequential::gate_inputs(&post.spec);
        let mut sims = Vec::new();
        let mut tests = Vec::new();
        for &g in &grid.gains {
            sims.push(Anchored::new(&mean, g, 0)?);
            tests.push(
                grid.tests()
                    .into_iter()
                    .map(|cfg| {
                        cfg.validate()
                            .map_err(|e| anyhow::anyhow!("sequential test: {e}"))?;
                        Ok(Cusum::new(cfg, &floors, &scales))
                    })
                    .collect::<anyhow::Result<Vec<_>>>()?,
            );
        }
        let alarms = vec![vec![Vec::new(); grid.tests().len()]; grid.gains.len()];
        Ok(Self {
            mean,
            sims,
            tests,
            inputs,
            alarms,
            z: Vec::new(),
            record_z: grid.record_z,
            u: Vec::new(),
        })
    }

    /// One sample, as the twin sees it (flagged readings are not scored).
    pub fn push(&mut self, meas: &Meas) -> anyhow::Result<()> {
        self.u.clear();
        self.u.extend(
            self.inputs
                .iter()
                .map(|v| meas.value(v).unwrap_or(f64::NAN)),
        );
        for (g, sim) in self.sims.iter_mut().enumerate() {
            let res = sim.step(&self.mean, |name| {
                meas.value(name).filter(|_| !meas.is_flagged(name))
            })?;
            for (h, test) in self.tests[g].iter_mut().enumerate() {
                for i in test.update(&res, &self.u) {
                    self.alarms[g][h].push((meas.t_s, i as u8));
                }
                if self.record_z && g == 0 && h == 0 {
                    self.z.extend(
                        test.last_z()
                            .iter()
                            .map(|z| z.map_or(f32::NAN, |z| z as f32)),
                    );
                }
            }
        }
        Ok(())
    }
}

/// One (gain, h) setting's figures over all runs.
#[derive(Debug, Clone, Serialize)]
pub struct SeqSetting {
    pub gain: f64,
    pub h: f64,
    pub kappa: f64,
    pub false_alarms: usize,
    pub nofault_days: f64,
    pub arl_days: Option<f64>,
    pub arl_days_lower95: f64,
    pub stress_false_alarms: usize,
    /// Per fault scenario: delays [s] per seed (`null`: not detected), and the target that
    /// fired first.
    pub delays_s: BTreeMap<String, Vec<Option<f64>>>,
    pub first_target: BTreeMap<String, Vec<Option<String>>>,
    pub detected: usize,
    pub fault_runs: usize,
    pub mean_delay_s: Option<f64>,
}

/// Every setting of the grid over all runs.
pub fn sweep(runs: &[RunResult], grid: &SeqGrid) -> Vec<SeqSetting> {
    let nominal = |r: &&RunResult| r.fault.is_none() && !r.label.starts_with(STRESS);
    let nofault_days = runs
        .iter()
        .filter(nominal)
        .map(|r| r.simulated_s)
        .sum::<f64>()
        / DAY_S;
    let mut out = Vec::new();
    for (g, &gain) in grid.gains.iter().enumerate() {
        for (hi, test) in grid.tests().iter().enumerate() {
            let h = test.h;
            let (mut fa, mut stress) = (0, 0);
            let mut delays: BTreeMap<String, Vec<Option<f64>>> = BTreeMap::new();
            let mut first: BTreeMap<String, Vec<Option<String>>> = BTreeMap::new();
            for r in runs {
                let Some(alarms) = r.seq_alarms.get(g).and_then(|a| a.get(hi)) else {
                    continue;
                };
                match r.fault {
                    None if r.label.starts_with(STRESS) => stress += alarms.len(),
                    None => fa += alarms.len(),
                    Some(f) => {
                        fa += alarms.iter().filter(|(t, _)| *t < f.t_s).count();
                        let hit = alarms.iter().find(|(t, _)| *t >= f.t_s);
                        let name = r.label.split('/').next().unwrap_or("").to_string();
                        delays
                            .entry(name.clone())
                            .or_default()
                            .push(hit.map(|(t, _)| t - f.t_s));
                        first
                            .entry(name)
                            .or_default()
                            .push(hit.map(|(_, i)| r.targets[*i as usize].clone()));
                    }
                }
            }
            let all: Vec<Option<f64>> = delays.values().flatten().copied().collect();
            let got: Vec<f64> = all.iter().flatten().copied().collect();
            out.push(SeqSetting {
                gain,
                h,
                kappa: test.kappa,
                false_alarms: fa,
                nofault_days,
                arl_days: (fa > 0).then(|| nofault_days / fa as f64),
                arl_days_lower95: nofault_days / poisson_upper95(fa),
                stress_false_alarms: stress,
                detected: got.len(),
                fault_runs: all.len(),
                mean_delay_s: (!got.is_empty()).then(|| got.iter().sum::<f64>() / got.len() as f64),
                delays_s: delays,
                first_target: first,
            });
        }
    }
    out
}

/// The rule of docs/DETECTION.md: ARL lower 95 % bound >= `min_arl_days`, no stressed false
/// alarm; then the most fault runs detected, then the shortest mean delay.
pub fn choose(settings: &[SeqSetting], min_arl_days: f64) -> Option<&SeqSetting> {
    settings
        .iter()
        .filter(|s| s.arl_days_lower95 >= min_arl_days && s.stress_false_alarms == 0)
        .min_by(|a, b| {
            b.detected.cmp(&a.detected).then(
                a.mean_delay_s
                    .unwrap_or(f64::INFINITY)
                    .total_cmp(&b.mean_delay_s.unwrap_or(f64::INFINITY)),
            )
        })
}

/// The table for the terminal: every setting, the chosen one marked, then per fault the
/// chosen setting's delays beside the band's.
pub fn format(
    settings: &[SeqSetting],
    chosen: Option<&SeqSetting>,
    band_delays: Option<&BTreeMap<String, Vec<Option<f64>>>>,
) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "sequential test (CUSUM) on the anchored residual:");
    let _ = writeln!(
        out,
        "{:>6} {:>6} {:>6} {:>7} {:>9} {:>9} {:>7} {:>9} {:>11}",
        "gain", "kappa", "h", "alarms", "ARL_d", "ARL_lo95", "stress", "detected", "mean_delay"
    );
    for s in settings {
        let mark = if chosen.is_some_and(|c| c.gain == s.gain && c.h == s.h && c.kappa == s.kappa) {
            "<- chosen"
        } else {
            ""
        };
        let _ = writeln!(
            out,
            "{:>6} {:>6} {:>6} {:>7} {:>9} {:>9.1} {:>7} {:>5}/{:<3} {:>11} {mark}",
            s.gain,
            s.kappa,
            s.h,
            s.false_alarms,
            s.arl_days
                .map_or(format!(">{:.0}", s.nofault_days), |a| format!("{a:.2}")),
            s.arl_days_lower95,
            s.stress_false_alarms,
            s.detected,
            s.fault_runs,
            s.mean_delay_s.map_or("-".into(), |d| format!("{d:.0} s")),
        );
    }
    if let Some(c) = chosen {
        let _ = writeln!(
            out,
            "per fault, delays [s] by seed: the chosen test (gain {}, kappa {}, h {}) | the band at the shipped tracker",
            c.gain, c.kappa, c.h
        );
        let f = |v: &[Option<f64>]| {
            v.iter()
                .map(|d| d.map_or("missed".into(), |d| format!("{d:.0}")))
                .collect::<Vec<_>>()
                .join(", ")
        };
        for (name, d) in &c.delays_s {
            let band = band_delays
                .and_then(|b| b.get(name))
                .map_or("-".into(), |b| f(b));
            let who = c.first_target[name]
                .iter()
                .map(|t| t.clone().unwrap_or("-".into()))
                .collect::<Vec<_>>()
                .join(", ");
            let _ = writeln!(out, "  {name:<34} {:<24} | {band:<24} first: {who}", f(d));
        }
    }
    out
}
