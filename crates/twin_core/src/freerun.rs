//! Free-run prediction: from the current history, each ensemble member rolled forward over a
//! horizon on its own predictions, with the exogenous inputs held at their last values.
//! Member j of every network is rolled together (CONTRACTS.md: sample j of every network is
//! ensemble member j), so a network that reads another's target reads member j's prediction.

use serde::{Deserialize, Serialize};

use crate::band::{Band, band};
use crate::error::{Result, TwinError};
use crate::eval::MemberScratch;
use crate::history::History;
use crate::posterior::Posterior;
use crate::scalar::Real;

/// Default horizon in samples.
pub const DEFAULT_HORIZON: usize = 60;

/// Per network, the band at each future step 1..=horizon.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FreeRun {
    pub horizon: usize,
    /// Members rolled.
    pub members: usize,
    /// bands[net][s-1] is the band of sample `now + s`.
    pub bands: Vec<Vec<Band>>,
}

/// `members`, or all `k` of them (kept in `all`); an error when empty or out of range.
pub(crate) fn members_or_all<'a>(
    members: Option<&'a [usize]>,
    k: usize,
    all: &'a mut Vec<usize>,
) -> Result<&'a [usize]> {
    let members = match members {
        Some(m) => m,
        None => {
            *all = (0..k).collect();
            all.as_slice()
        }
    };
    if members.is_empty() || members.iter().any(|&m| m >= k) {
        return Err(TwinError::Argument {
            name: "members".into(),
            problem: format!("empty or out of range for K = {k}"),
        });
    }
    Ok(members)
}

/// Roll `members` (indices into the posterior; all when None) forward `horizon` samples from
/// `hist`, which must be ready (filled to the largest lag) and built for `p`'s spec.
pub fn free_run<T: Real>(
    p: &Posterior<T>,
    hist: &History,
    horizon: usize,
    members: Option<&[usize]>,
) -> Result<FreeRun> {
    if !hist.ready() {
        return Err(TwinError::Argument {
            name: "history".into(),
            problem: format!("{} more samples needed before a free run", hist.missing()),
        });
    }
    if horizon == 0 {
        return Err(TwinError::Argument {
            name: "horizon".into(),
            problem: "must be at least 1".into(),
        });
    }
    let mut all = Vec::new();
    let members = members_or_all(members, p.k, &mut all)?;
    let n_nets = p.nets.len();
    let n_vars = hist.vars().len();
    // For each variable, the network predicting it (if any): those roll, the others hold.
    let producer: Vec<Option<usize>> = (0..n_vars)
        .map(|v| {
            let name = &hist.vars()[v];
            p.spec.networks.iter().position(|n| &n.target == name)
        })
        .collect();
    let mut scratch: Vec<MemberScratch<T>> =
        (0..n_nets).map(|n| MemberScratch::new(p, n)).collect();
    // traj[i][net][s-1]: member i's prediction of network net at step s.
    let nm = members.len();
    let mut traj = vec![vec![vec![0.0; horizon]; n_nets]; nm];
    let mut x = Vec::new();
    for (i, &m) in members.iter().enumerate() {
        for s in 1..=horizon {
            for net in 0..n_nets {
                x.clear();
                for &(v, lag) in &hist.columns()[net] {
                    let val = if lag >= s {
                        // Still inside the measured past: sample now + s - lag.
                        hist.value(v, lag - s + 1)
                    } else {
                        match producer[v] {
                            Some(src) => Some(traj[i][src][s - lag - 1]),
                            None => hist.value(v, 1),
                        }
                    };
                    // ready() guarantees every lag up to the depth is present.
                    x.push(val.unwrap_or(f64::NAN));
                }
                traj[i][net][s - 1] = scratch[net].eval(p, net, m, &x)?;
            }
        }
    }
    let mut vals = Vec::with_capacity(nm);
    let mut sc = Vec::with_capacity(nm);
    let bands = (0..n_nets)
        .map(|net| {
            let ns = &p.spec.networks[net];
            (0..horizon)
                .map(|s| {
                    vals.clear();
                    vals.extend(traj.iter().map(|t| t[net][s]));
                    band(&vals, &p.spec.band, ns.noise_std, &mut sc)
                })
                .collect()
        })
        .collect();
    Ok(FreeRun {
        horizon,
        members: nm,
        bands,
    })
}
