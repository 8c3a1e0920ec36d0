//! Batch datasets: many experiments of piecewise-constant inputs, simulated in parallel
//! into one contiguous column-major array; and the Latin hypercube design of the paper's DoE.

use std::sync::atomic::{AtomicUsize, Ordering};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::SimError;
use crate::model::{Inputs, Limits, N_WELLS, PA_PER_BAR};
use crate::params::PlantParams;
use crate::plant::{IntegratorOptions, Plant};
use crate::sensors::{Noise, NoiseLevels, SAMPLE_WIDTH, measure, sample_columns};

/// Inputs held for a number of samples.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Segment {
    /// The inputs.
    pub inputs: Inputs,
    /// How many samples (each `dt_s` long) they are held.
    pub samples: usize,
}

/// One experiment: start at the steady state of `initial`, then apply `segments` in order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    /// The plant starts at the steady state of these inputs.
    pub initial: Inputs,
    /// Piecewise-constant inputs; the experiment has `sum(samples)` rows.
    pub segments: Vec<Segment>,
}

impl Experiment {
    /// Number of samples (rows) the experiment yields.
    pub fn samples(&self) -> usize {
        self.segments.iter().map(|s| s.samples).sum()
    }
}

/// Settings shared by all experiments of a batch.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchOptions {
    /// Sample interval [s].
    pub dt_s: f64,
    /// Model parameters.
    pub params: PlantParams,
    /// Integrator settings.
    pub integrator: IntegratorOptions,
    /// Add sensor noise to the readings.
    pub noise: bool,
    /// Noise levels when `noise` is on.
    pub noise_levels: NoiseLevels,
    /// Noise seed; experiment `j` draws from its own stream derived from (seed, j), so the
    /// dataset does not depend on the number of threads.
    pub seed: u64,
    /// Input ranges every segment must respect.
    pub limits: Limits,
    /// Worker threads; `None` uses rayon's global pool (all cores).
    pub threads: Option<usize>,
}

impl Default for BatchOptions {
    fn default() -> Self {
        BatchOptions {
            dt_s: 1.0,
            params: PlantParams::default(),
            integrator: IntegratorOptions::default(),
            noise: false,
            noise_levels: NoiseLevels::default(),
            seed: 0,
            limits: Limits::default(),
            threads: None,
        }
    }
}

/// A dataset: named columns of equal length, stored column-major in one contiguous buffer.
///
/// Columns: `experiment` (0-based index, as f64), then [`sample_columns`]: `t_s` (time since
/// the experiment's start), `p_pump_bar`, `well{i}.q_g_slpm`, `well{i}.q_l_lpm`,
/// `well{i}.p_rh_bar`, `well{i}.m_g_kg`, `well{i}.m_l_kg`, `well{i}.v_o` (CONTRACTS.md names;
/// CSV and Parquet writers replace `.` by `_`). Row k of an experiment holds the state at
/// t_k and the inputs applied over [t_k, t_k+1).
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    /// Column names.
    pub columns: Vec<String>,
    /// Rows.
    pub n_rows: usize,
    /// `data[c * n_rows + r]` is row r of column c: a numpy array of shape
    /// `(columns.len(), n_rows)` in C order.
    pub data: Vec<f64>,
}

impl Dataset {
    /// The column called `name`, if any.
    pub fn column(&self, name: &str) -> Option<&[f64]> {
        let c = self.columns.iter().position(|n| n == name)?;
        Some(&self.data[c * self.n_rows..(c + 1) * self.n_rows])
    }
}

/// Simulate every experiment (in parallel) into one dataset. `progress` is called with the
/// number of experiments finished so far, from worker threads, once per experiment.
pub fn simulate_batch(
    experiments: &[Experiment],
    opts: &BatchOptions,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Dataset, SimError> {
    for (j, e) in experiments.iter().enumerate() {
        validate_experiment(e, &opts.limits).map_err(|source| SimError::InExperiment {
            index: j,
            source: Box::new(source),
        })?;
    }
    let done = AtomicUsize::new(0);
    let run_all = || -> Result<Vec<Vec<f64>>, SimError> {
        experiments
            .par_iter()
            .enumerate()
            .map(|(j, e)| {
                let rows = run_experiment(j, e, opts).map_err(|source| SimError::InExperiment {
                    index: j,
                    source: Box::new(source),
                })?;
                progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                Ok(rows)
            })
            .collect()
    };
    let blocks = match opts.threads {
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .map_err(|e| SimError::InvalidConfig {
                field: "threads".to_string(),
                problem: format!("cannot start {n} worker threads: {e}"),
            })?
            .install(run_all)?,
        None => run_all()?,
    };

    let mut columns = vec!["experiment".to_string()];
    columns.extend(sample_columns());
    let n_rows: usize = blocks.iter().map(|b| b.len() / SAMPLE_WIDTH).sum();
    let mut data = vec![0.0; columns.len() * n_rows];
    let mut r0 = 0;
    for (j, block) in blocks.iter().enumerate() {
        let n = block.len() / SAMPLE_WIDTH;
        data[r0..r0 + n].fill(j as f64);
        for (r, row) in block.chunks_exact(SAMPLE_WIDTH).enumerate() {
            for (c, v) in row.iter().enumerate() {
                data[(c + 1) * n_rows + r0 + r] = *v;
            }
        }
        r0 += n;
    }
    Ok(Dataset {
        columns,
        n_rows,
        data,
    })
}

fn validate_experiment(e: &Experiment, limits: &Limits) -> Result<(), SimError> {
    e.initial.validate(limits)?;
    if e.segments.is_empty() {
        return Err(SimError::InvalidConfig {
            field: "segments".to_string(),
            problem: "an experiment needs at least one segment".to_string(),
        });
    }
    for s in &e.segments {
        s.inputs.validate(limits)?;
    }
    Ok(())
}

/// Rows of one experiment, row-major, [`sample_columns`] order.
fn run_experiment(j: usize, e: &Experiment, opts: &BatchOptions) -> Result<Vec<f64>, SimError> {
    let mut plant =
        Plant::at_steady_state(opts.params.clone(), e.initial, opts.dt_s, opts.integrator)?;
    let mut noise = opts.noise.then(|| {
        let seed = opts.seed ^ (j as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        Noise::new(opts.noise_levels, seed)
    });
    let mut rows = Vec::with_capacity(e.samples() * SAMPLE_WIDTH);
    let mut k = 0u64;
    for seg in &e.segments {
        for _ in 0..seg.samples {
            let mut s = measure(&plant, k, &seg.inputs);
            if let Some(n) = noise.as_mut() {
                n.apply(&mut s);
            }
            rows.extend_from_slice(&s.values());
            plant.step(&seg.inputs)?;
            k += 1;
        }
    }
    Ok(rows)
}

/// A Latin hypercube in [0, 1)^dims: `n` points, each dimension's strata hit once, uniform
/// within the stratum. Returns `n` rows of `dims` values.
pub fn latin_hypercube(n: usize, dims: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = vec![vec![0.0; dims]; n];
    let mut perm: Vec<usize> = (0..n).collect();
    for d in 0..dims {
        perm.shuffle(&mut rng);
        for (i, row) in out.iter_mut().enumerate() {
            let u: f64 = rng.random();
            row[d] = (perm[i] as f64 + u) / n as f64;
        }
    }
    out
}

/// Bounds of a DoE over the manipulated inputs (Q_g,i and P_pump).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DoeBounds {
    /// Q_g,i range [sL/min], the same for every well.
    pub q_g_slpm: (f64, f64),
    /// P_pump range [bar a].
    pub p_pump_bar: (f64, f64),
}

impl DoeBounds {
    /// The paper's DoE box: Q_g,i in [1, 5] sL/min, P_pump in [1.3, 4] bar a (the default).
    pub fn paper() -> Self {
        DoeBounds {
            q_g_slpm: (1.0, 5.0),
            p_pump_bar: (1.3, 4.0),
        }
    }

    /// The rig's own bounds: Q_g,i in [1, 5.5] sL/min, P_pump in [1.013, 2.03] bar a.
    pub fn rig() -> Self {
        DoeBounds {
            q_g_slpm: (1.0, 5.5),
            p_pump_bar: (1.013, 2.03),
        }
    }
}

impl Default for DoeBounds {
    fn default() -> Self {
        Self::paper()
    }
}

/// `n` LHS input points over `bounds` (4 dimensions: Q_g,1..3 and P_pump), with the valve
/// openings fixed at `v_o` (the disturbance state the data is for).
pub fn lhs_design(n: usize, bounds: &DoeBounds, v_o: [f64; N_WELLS], seed: u64) -> Vec<Inputs> {
    let lerp = |(lo, hi): (f64, f64), u: f64| lo + (hi - lo) * u;
    latin_hypercube(n, N_WELLS + 1, seed)
        .into_iter()
        .map(|u| Inputs {
            q_g_slpm: [
                lerp(bounds.q_g_slpm, u[0]),
                lerp(bounds.q_g_slpm, u[1]),
                lerp(bounds.q_g_slpm, u[2]),
            ],
            p_pump_pa: lerp(bounds.p_pump_bar, u[3]) * PA_PER_BAR,
            v_o,
        })
        .collect()
}

/// The paper's DoE as independent experiments: point j is held for `hold_samples` samples,
/// starting from the steady state of point j-1 (point 0 from `start`). Because 100 s reaches
/// steady state, this is the chained step sequence of the paper cut into parallel pieces.
pub fn doe_experiments(start: Inputs, design: &[Inputs], hold_samples: usize) -> Vec<Experiment> {
    design
        .iter()
        .enumerate()
        .map(|(j, u)| Experiment {
            initial: if j == 0 { start } else { design[j - 1] },
            segments: vec![Segment {
                inputs: *u,
                samples: hold_samples,
            }],
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lhs_hits_every_stratum_once() {
        let n = 50;
        let pts = latin_hypercube(n, 4, 3);
        for d in 0..4 {
            let mut seen = vec![false; n];
            for p in &pts {
                assert!((0.0..1.0).contains(&p[d]));
                let s = (p[d] * n as f64) as usize;
                assert!(!seen[s], "stratum {s} of dim {d} hit twice");
                seen[s] = true;
            }
        }
        assert_ne!(pts, latin_hypercube(n, 4, 4));
    }

    #[test]
    fn batch_is_deterministic_and_thread_independent() {
        let design = lhs_design(6, &DoeBounds::paper(), [0.8, 0.4, 0.6], 1);
        let exps = doe_experiments(Inputs::rig(), &design, 20);
        let mut o = BatchOptions {
            noise: true,
            seed: 5,
            threads: Some(1),
            ..Default::default()
        };
        let calls = AtomicUsize::new(0);
        let a = simulate_batch(&exps, &o, &|_| {
            calls.fetch_add(1, Ordering::Relaxed);
        })
        .unwrap();
        assert_eq!(calls.load(Ordering::Relaxed), 6);
        o.threads = Some(2);
        let b = simulate_batch(&exps, &o, &|_| {}).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.n_rows, 120);
        assert_eq!(a.column("experiment").unwrap()[20], 1.0);
        assert_eq!(a.column("t_s").unwrap()[21], 1.0);
        // Row 0 of experiment 1 carries its own (new) inputs over [t_0, t_1).
        let p = a.column("p_pump_bar").unwrap()[20];
        assert!((p - design[1].p_pump_pa / 1e5).abs() < 1e-12);
    }

    #[test]
    fn batch_rejects_out_of_range_segment() {
        let mut u = Inputs::rig();
        u.v_o[1] = 1.5;
        let exps = vec![Experiment {
            initial: Inputs::rig(),
            segments: vec![Segment {
                inputs: u,
                samples: 3,
            }],
        }];
        let e = simulate_batch(&exps, &BatchOptions::default(), &|_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("experiment 0") && e.contains("well2.v_o"), "{e}");
    }
}
