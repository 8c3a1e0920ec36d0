//! Model-space reduction: keep K' of the K posterior samples (a seeded random subset), and
//! the curve the sensitivity analysis needs: band width and coverage on given data as K'
//! shrinks.

use rand::SeedableRng;
use rand::seq::index::sample;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::band::band;
use crate::error::{Result, TwinError};
use crate::eval::predict_batch;
use crate::history::History;
use crate::posterior::Posterior;
use crate::scalar::Real;

/// A seeded random permutation prefix: `k_prime` distinct member indices of `0..k`. The same
/// seed gives the same members, and a smaller K' with the same seed is a prefix of a larger
/// one, so the reduction curve is over nested subsets.
pub fn random_subset(k: usize, k_prime: usize, seed: u64) -> Result<Vec<usize>> {
    if k_prime == 0 || k_prime > k {
        return Err(TwinError::Argument {
            name: "k_prime".into(),
            problem: format!("{k_prime} must be in 1..={k}"),
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let perm = sample(&mut rng, k, k).into_vec();
    Ok(perm[..k_prime].to_vec())
}

/// The posterior reduced to a seeded random K' of its members.
pub fn reduce<T: Real>(p: &Posterior<T>, k_prime: usize, seed: u64) -> Result<Posterior<T>> {
    p.select(&random_subset(p.k, k_prime, seed)?)
}

/// One point of the reduction curve, per network.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReductionPoint {
    pub k: usize,
    /// Per network: mean predictive band width (target unit) over the data.
    pub mean_width: Vec<f64>,
    /// Per network: fraction of measured targets inside the band.
    pub coverage: Vec<f64>,
}

/// Band width and coverage of one-step predictions on `data` for every K' in `ks`.
/// `data` is a time series as named columns of equal length (CONTRACTS.md variable names);
/// it must hold every regressor variable and every network's target.
pub fn reduction_curve<T: Real>(
    p: &Posterior<T>,
    data: &[(&str, &[f64])],
    ks: &[usize],
    seed: u64,
) -> Result<Vec<ReductionPoint>> {
    let n = data.first().map_or(0, |c| c.1.len());
    if let Some((name, col)) = data.iter().find(|c| c.1.len() != n) {
        return Err(TwinError::Argument {
            name: format!("data column {name}"),
            problem: format!("has {} rows, the first column {n}", col.len()),
        });
    }
    let col = |name: &str| data.iter().find(|c| c.0 == name).map(|c| c.1);
    let mut targets = Vec::new();
    for net in &p.spec.networks {
        targets.push(col(&net.target).ok_or_else(|| TwinError::Variable {
            var: net.target.clone(),
            problem: "missing from the data".into(),
        })?);
    }
    // Regressor rows for every sample once the history is full.
    let mut hist = History::new(&p.spec);
    let n_nets = p.nets.len();
    let mut rows: Vec<Vec<f64>> = vec![Vec::new(); n_nets];
    let mut measured: Vec<Vec<f64>> = vec![Vec::new(); n_nets];
    let mut buf = Vec::new();
    for t in 0..n {
        if hist.ready() {
            for net in 0..n_nets {
                hist.regressors_into(net, &mut buf);
                rows[net].extend_from_slice(&buf);
                measured[net].push(targets[net][t]);
            }
        }
        hist.push(|name| col(name).map(|c| c[t]))?;
    }
    if measured[0].is_empty() {
        return Err(TwinError::Argument {
            name: "data".into(),
            problem: format!(
                "{n} rows, need more than the largest lag {}",
                p.spec.max_lag()
            ),
        });
    }
    let perm = random_subset(p.k, p.k, seed)?;
    let preds: Vec<Vec<f64>> = (0..n_nets)
        .map(|net| predict_batch(p, net, &rows[net]))
        .collect::<Result<_>>()?;
    let mut vals = Vec::new();
    let mut sc = Vec::new();
    ks.iter()
        .map(|&kp| {
            if kp == 0 || kp > p.k {
                return Err(TwinError::Argument {
                    name: "ks".into(),
                    problem: format!("{kp} must be in 1..={}", p.k),
                });
            }
            let members = &perm[..kp];
            let mut mean_width = Vec::with_capacity(n_nets);
            let mut coverage = Vec::with_capacity(n_nets);
            for net in 0..n_nets {
                let ns = &p.spec.networks[net];
                let (mut w, mut inside) = (0.0, 0usize);
                let steps = measured[net].len();
                for t in 0..steps {
                    let row = &preds[net][t * p.k..(t + 1) * p.k];
                    vals.clear();
                    vals.extend(members.iter().map(|&m| row[m]));
                    let b = band(&vals, &p.spec.band, ns.noise_std, &mut sc);
                    w += b.width();
                    inside += usize::from(b.contains(measured[net][t]));
                }
                mean_width.push(w / steps as f64);
                coverage.push(inside as f64 / steps as f64);
            }
            Ok(ReductionPoint {
                k: kp,
                mean_width,
                coverage,
            })
        })
        .collect()
}
