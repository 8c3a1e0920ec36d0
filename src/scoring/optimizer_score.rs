//! SCORING ONLY: how good the optimiser's decisions were, against the true optimum of the
//! simulated plant ([`crate::scoring::optimum`]) at every sample, and against two baselines simulated
//! here in-process on the same scenario and noise: the frozen starting posterior driving the
//! same optimiser (no tracker, no retraining, never holding: a model without self-awareness)
//! and the equal split. Reads the scenario's true disturbance schedule and plant parameters;
//! the baselines' decisions themselves see only their measured signals.

use std::collections::BTreeMap;
use std::path::Path;

use plant_sim::Scenario;
use plant_sim::scenario::{Command, RunOptions, ScenarioRun};
use serde::Serialize;
use twin_core::Posterior;

use crate::optimize::seen::Seen;
use crate::scoring::optimum::OptimumOracle;
use crate::shared::meas::sample_to_meas;
use ensemble_alloc::period_samples;
use ensemble_alloc::{Allocator, N_WELLS, OptimizerConfig, Situation};

/// Grid of the true optimum [sL/min].
pub const ORACLE_STEP_SLPM: f64 = 0.02;

/// Window of the moving ratio used for recovery after a fault [samples].
const RECOVERY_WINDOW: usize = 60;

/// One sample as the scorer needs it.
#[derive(Debug, Clone, Copy)]
pub struct ScoreSample {
    pub t_s: f64,
    /// Measured liquid flows [L/min].
    pub q_l_lpm: [f64; N_WELLS],
    /// Gas setpoints in force over the sample [sL/min] (from the decisions).
    pub setpoints: [f64; N_WELLS],
}

/// Figures of one run (the twin's, the frozen model's or the equal split's).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunScore {
    /// Integral of the objective over the run [weight L/min s], from measured Q_l.
    pub integrated_objective: f64,
    /// Its mean per sample [weight L/min].
    pub mean_objective: f64,
    /// Integrated objective over the true optimum's.
    pub ratio_to_optimum: f64,
    /// (run - equal split) / (optimum - equal split), integrated; null for the equal split.
    pub gain_captured: Option<f64>,
    /// Setpoints outside the bounds or the gas limit.
    pub violations: usize,
    /// Ratio to the optimum from the fault to the end (null without a fault).
    pub ratio_after_fault: Option<f64>,
    /// Plant time from the fault until the 60-s mean of objective / optimum is at least
    /// 0.99 and stays so to the end [s] (0 if it never fell below; null if never back).
    pub back_to_99_s: Option<f64>,
}

/// The scorecard's `optimizer` object.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OptimizerScore {
    /// The self-aware twin driving the optimiser on the bus.
    pub twin: RunScore,
    /// The frozen starting posterior driving the same optimiser, simulated in-process.
    pub frozen: RunScore,
    /// The equal split (gas limit / 3 each), simulated in-process.
    pub equal_split: RunScore,
    /// Mean true optimum objective [weight L/min] (certified grid, see `grid_step_slpm`).
    pub optimum_mean_objective: f64,
    /// Grid of the true optimum and its largest shortfall bound [weight L/min].
    pub grid_step_slpm: f64,
    pub grid_bound: f64,
    /// The twin run's decisions: how many, moved, and held per reason.
    pub decisions: usize,
    pub moves: usize,
    pub holds: BTreeMap<String, usize>,
    /// Solve time of one decision [ms] (median, p99) and the longest curve build [ms].
    pub solve_ms_median: f64,
    pub solve_ms_p99: f64,
    pub curves_ms_max: f64,
}

/// A decision as the scorer reads it.
#[derive(Debug, Clone)]
pub struct DecisionRec {
    pub seq: u64,
    pub moved: bool,
    pub reason: String,
    pub setpoints: [f64; N_WELLS],
    pub solve_ms: f64,
    pub curves_ms: f64,
}

/// Simulate `scenario` in-process with `driver` deciding (None: the equal split).
pub fn simulate_baseline(
    scenario: &Scenario,
    duration_s: Option<f64>,
    driver: Option<(&Posterior<f64>, &OptimizerConfig)>,
) -> anyhow::Result<Vec<ScoreSample>> {
    Ok(simulate_baseline_decisions(scenario, duration_s, driver)?.0)
}

/// A baseline run: its samples and the driver's decisions (plant time, outcome).
pub type BaselineRun = (Vec<ScoreSample>, Vec<(f64, ensemble_alloc::Outcome)>);

/// [`simulate_baseline`], with the driver's decisions.
pub fn simulate_baseline_decisions(
    scenario: &Scenario,
    duration_s: Option<f64>,
    driver: Option<(&Posterior<f64>, &OptimizerConfig)>,
) -> anyhow::Result<BaselineRun> {
    let mut sim = ScenarioRun::new(
        scenario,
        RunOptions {
            noise: None,
            duration_s,
        },
    )?;
    let cfg = driver.map_or_else(OptimizerConfig::default, |(_, c)| OptimizerConfig {
        // Without self-awareness: no check of the posterior against the plant either.
        max_level_error_lpm: f64::MAX,
        max_convexity_lpm: f64::MAX,
        ..c.clone()
    });
    let equal = cfg.project(&[cfg.gas_limit_slpm / N_WELLS as f64; N_WELLS]);
    let mut setpoints = scenario.operating_point.q_g_slpm;
    if driver.is_none() {
        for (i, q) in equal.iter().enumerate() {
            sim.command(&Command::SetQG {
                well: i + 1,
                q_g_slpm: *q,
            })?;
        }
        setpoints = equal;
    }
    let every = period_samples(cfg.period_s, scenario.dt_s);
    let mut seen = Seen::default();
    let mut alloc: Option<Allocator> = None;
    let mut out = Vec::new();
    let mut decisions = Vec::new();
    while let Some(s) = sim.next_sample()? {
        // The decision sees the sensors only.
        let m = sample_to_meas("baseline", &s, false);
        seen.add(&m);
        out.push(ScoreSample {
            t_s: s.t_s,
            q_l_lpm: std::array::from_fn(|i| s.wells[i].q_l_lpm),
            setpoints,
        });
        let Some((post, _)) = driver else {
            continue;
        };
        if s.seq == 0 || s.seq % every != 0 {
            continue;
        }
        let a = alloc
            .get_or_insert_with(|| Allocator::new(cfg.clone(), seen.mean_q_g().unwrap_or(equal)));
        let o = a.decide(
            post,
            &Situation {
                node_state: "tracking",
                version: post.spec.version,
                p_pump_bar: seen.mean_p_pump().unwrap_or(m.p_pump_bar),
                start: &seen.start,
                t_s: m.t_s,
                measured_q_l: seen.mean_q_l(),
                plant_settled: seen.stood_still(&cfg),
            },
        );
        if o.moved {
            for (i, q) in o.setpoints.iter().enumerate() {
                sim.command(&Command::SetQG {
                    well: i + 1,
                    q_g_slpm: *q,
                })?;
            }
            setpoints = o.setpoints;
        }
        decisions.push((s.t_s, o));
    }
    Ok((out, decisions))
}

/// The true optimum and equal split objective of every sample of `scenario`'s schedule.
fn optimum_track(
    scenario: &Scenario,
    oracle: &mut OptimumOracle,
    times: &[f64],
) -> anyhow::Result<Vec<(f64, f64)>> {
    // The schedule alone (noise off): the true disturbance and pump pressure at each time.
    let sim = ScenarioRun::new(
        scenario,
        RunOptions {
            noise: Some(false),
            duration_s: Some(0.0),
        },
    )?;
    times
        .iter()
        .map(|&t| {
            let u = sim.scheduled_inputs(t);
            let o = oracle.optimum(&u.v_o, u.p_pump_pa / 1e5)?;
            Ok((o.objective, o.equal_split))
        })
        .collect()
}

fn objective(cfg: &OptimizerConfig, q_l: &[f64; N_WELLS]) -> f64 {
    (0..N_WELLS).map(|i| cfg.weights[i] * q_l[i]).sum()
}

fn score_run(
    cfg: &OptimizerConfig,
    run: &[ScoreSample],
    opt: &[(f64, f64)],
    equal_integral: Option<f64>,
    dt_s: f64,
    fault_t_s: Option<f64>,
) -> RunScore {
    let n = run.len().min(opt.len());
    let j: Vec<f64> = run[..n]
        .iter()
        .map(|s| objective(cfg, &s.q_l_lpm))
        .collect();
    let integrated: f64 = j.iter().sum::<f64>() * dt_s;
    let opt_integral: f64 = opt[..n].iter().map(|o| o.0).sum::<f64>() * dt_s;
    let violations = run[..n]
        .iter()
        .filter(|s| !cfg.feasible(&s.setpoints))
        .count();
    let (ratio_after_fault, back_to_99_s) = match fault_t_s {
        Some(tf) => {
            let k0 = run[..n].iter().position(|s| s.t_s >= tf).unwrap_or(n);
            let after: f64 = j[k0..].iter().sum();
            let after_opt: f64 = opt[k0..n].iter().map(|o| o.0).sum();
            let ratio = (after_opt > 0.0).then(|| after / after_opt);
            // Last sample whose trailing mean ratio is below 0.99.
            let mut last_below = None;
            for k in k0..n {
                let lo = k.saturating_sub(RECOVERY_WINDOW - 1).max(k0);
                let num: f64 = j[lo..=k].iter().sum();
                let den: f64 = opt[lo..=k].iter().map(|o| o.0).sum();
                if num < 0.99 * den {
                    last_below = Some(k);
                }
            }
            let back = match last_below {
                None => Some(0.0),
                Some(k) if k + 1 < n => Some(run[k + 1].t_s - tf),
                Some(_) => None,
            };
            (ratio, back)
        }
        None => (None, None),
    };
    RunScore {
        integrated_objective: integrated,
        mean_objective: integrated / (n.max(1) as f64 * dt_s),
        ratio_to_optimum: integrated / opt_integral,
        gain_captured: equal_integral.map(|eq| (integrated - eq) / (opt_integral - eq)),
        violations,
        ratio_after_fault,
        back_to_99_s,
    }
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let k = ((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1);
    v[k]
}

/// Score the twin's run (`twin`, from the bus) with its `decisions`, simulating the frozen
/// (`model`) and equal-split baselines on `scenario_path`.
pub fn optimizer_score(
    scenario_path: &Path,
    duration_s: Option<f64>,
    cfg: &OptimizerConfig,
    model: &Path,
    twin: &[ScoreSample],
    decisions: &[DecisionRec],
    fault_t_s: Option<f64>,
) -> anyhow::Result<OptimizerScore> {
    let scenario = Scenario::from_file(scenario_path)?;
    let frozen_post = Posterior::<f64>::from_file(model)?;
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message("scoring the optimiser: frozen-model baseline");
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let frozen = simulate_baseline(&scenario, duration_s, Some((&frozen_post, cfg)))?;
    bar.set_message("scoring the optimiser: equal split");
    let equal = simulate_baseline(&scenario, duration_s, None)?;
    bar.set_message("scoring the optimiser: true optimum");
    let mut oracle = OptimumOracle::new(scenario.plant.clone(), cfg.clone(), ORACLE_STEP_SLPM);
    let times: Vec<f64> = equal.iter().map(|s| s.t_s).collect();
    let opt = optimum_track(&scenario, &mut oracle, &times)?;
    bar.finish_and_clear();
    let dt = scenario.dt_s;
    let eq_integral: f64 = equal
        .iter()
        .map(|s| objective(cfg, &s.q_l_lpm))
        .sum::<f64>()
        * dt;
    let n = twin.len().min(equal.len());
    let eq_n: f64 = equal[..n]
        .iter()
        .map(|s| objective(cfg, &s.q_l_lpm))
        .sum::<f64>()
        * dt;
    let mut holds = BTreeMap::new();
    for d in decisions.iter().filter(|d| !d.moved) {
        // The reason up to its first colon: "held", "held: the twin is training ...".
        let key = d
            .reason
            .split(['(', ';'])
            .next()
            .unwrap_or("")
            .trim()
            .to_string();
        *holds.entry(key).or_insert(0) += 1;
    }
    let mut solve: Vec<f64> = decisions
        .iter()
        .map(|d| d.solve_ms)
        .filter(|&x| x > 0.0)
        .collect();
    let grid_bound = oracle_bound(&mut oracle, &scenario)?;
    Ok(OptimizerScore {
        twin: score_run(cfg, twin, &opt, Some(eq_n), dt, fault_t_s),
        frozen: score_run(cfg, &frozen, &opt, Some(eq_integral), dt, fault_t_s),
        equal_split: score_run(cfg, &equal, &opt, None, dt, fault_t_s),
        optimum_mean_objective: opt.iter().map(|o| o.0).sum::<f64>() / opt.len().max(1) as f64,
        grid_step_slpm: ORACLE_STEP_SLPM,
        grid_bound,
        decisions: decisions.len(),
        moves: decisions.iter().filter(|d| d.moved).count(),
        holds,
        solve_ms_median: percentile(&mut solve, 0.5),
        solve_ms_p99: percentile(&mut solve, 0.99),
        curves_ms_max: decisions.iter().map(|d| d.curves_ms).fold(0.0, f64::max),
    })
}

/// The grid bound at the scenario's starting point (the bound varies little over a run).
fn oracle_bound(oracle: &mut OptimumOracle, scenario: &Scenario) -> anyhow::Result<f64> {
    let u = scenario.operating_point.inputs();
    Ok(oracle.optimum(&u.v_o, u.p_pump_pa / 1e5)?.bound)
}
