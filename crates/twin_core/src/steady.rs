//! Steady states of the ensemble: each member's fixed point with the exogenous inputs held,
//! for many input rows at once (the decision layer's response curves).
//!
//! A NARX network's steady state at constant inputs is the point its own free run settles
//! to: every lag of every variable equal. Each member is rolled forward on its own predictions
//! (all networks of member j together, as in a free run, so a network that reads another's
//! target reads member j's value, each lag from its own place in the past) from a starting
//! point until its predictions stop moving. The free run itself, not a fixed-point solver:
//! it finds the point the model's dynamics reach, which is what it says the plant would settle
//! to, and where the model's dynamics run away (a network extrapolating) it says so: that
//! point is reported as not converged instead of being given a value.

use crate::error::{Result, TwinError};
use crate::eval::{forward, scratch_lens};
use crate::posterior::Posterior;
use crate::scalar::Real;

/// Iteration settings of [`steady_state`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SteadyOptions {
    /// Most one-step iterations per member.
    pub max_iter: usize,
    /// Converged when no target of any row moves by more than `tol` times its network's
    /// output scale (`y_std`) in one iteration.
    pub tol: f64,
}

impl Default for SteadyOptions {
    fn default() -> Self {
        // Liquid-holdup time constants of 1.4-11 s at 1 s samples: 1e-4 of a step is reached
        // within about 100 iterations at the slowest point.
        Self {
            max_iter: 400,
            tol: 1e-5,
        }
    }
}

/// Steady states of `members` at `rows` input rows.
#[derive(Debug, Clone)]
pub struct SteadyStates {
    pub rows: usize,
    /// Member indices into the posterior, in the order of `values`.
    pub members: Vec<usize>,
    /// Per network, row-major `[row][member]` steady values in the target's unit.
    pub values: Vec<Vec<f64>>,
    /// Per network, row-major `[row][member]`: whether that value settled within `max_iter`.
    pub settled: Vec<Vec<bool>>,
    /// Per member, whether every network settled at every row.
    pub converged: Vec<bool>,
    /// Per member, iterations used.
    pub iterations: Vec<usize>,
}

impl SteadyStates {
    /// Network `net`'s value for `row` and the i-th member of `members`.
    pub fn value(&self, net: usize, row: usize, i: usize) -> f64 {
        self.values[net][row * self.members.len() + i]
    }

    /// Whether network `net` settled at `row` for the i-th member.
    pub fn is_settled(&self, net: usize, row: usize, i: usize) -> bool {
        self.settled[net][row * self.members.len() + i]
    }
}

/// Steady states of the posterior's members at `rows` rows of exogenous inputs.
///
/// `exo` names each variable that no network predicts, with one value per row; `start`
/// gives each network's target its starting value (the latest measurement, say). Every
/// regressor must be one or the other.
pub fn steady_state<T: Real>(
    p: &Posterior<T>,
    exo: &[(String, Vec<f64>)],
    start: &[(String, f64)],
    members: Option<&[usize]>,
    opts: SteadyOptions,
) -> Result<SteadyStates> {
    let arg = |name: &str, problem: String| TwinError::Argument {
        name: name.into(),
        problem,
    };
    let rows = exo.first().map_or(0, |(_, v)| v.len());
    if rows == 0 {
        return Err(arg("exo", "no input rows".into()));
    }
    if let Some((name, v)) = exo.iter().find(|(_, v)| v.len() != rows) {
        return Err(arg(
            "exo",
            format!("{name} has {} rows, the first variable {rows}", v.len()),
        ));
    }
    if let Some((name, _)) = exo.iter().find(|(_, v)| v.iter().any(|x| !x.is_finite())) {
        return Err(arg("exo", format!("{name} has a non-finite value")));
    }
    if opts.max_iter == 0 || opts.tol.is_nan() || opts.tol <= 0.0 {
        return Err(arg(
            "opts",
            "max_iter must be at least 1 and tol positive".into(),
        ));
    }
    let mut all = Vec::new();
    let members = crate::freerun::members_or_all(members, p.k, &mut all)?;
    let nets = &p.spec.networks;
    // Each regressor column's source: a network's target at a lag (it rolls) or an exogenous
    // row (held).
    #[derive(Clone, Copy)]
    enum Src {
        Net(usize, usize),
        Exo(usize),
    }
    let mut cols: Vec<Vec<Src>> = Vec::with_capacity(nets.len());
    for ns in nets {
        let mut c = Vec::with_capacity(ns.n_inputs());
        for r in &ns.regressors {
            if let Some(n) = nets.iter().position(|o| o.target == r.var) {
                c.extend(r.lags.iter().map(|&l| Src::Net(n, l)));
            } else if let Some(e) = exo.iter().position(|(name, _)| name == &r.var) {
                c.extend(std::iter::repeat_n(Src::Exo(e), r.lags.len()));
            } else {
                return Err(arg(
                    "exo",
                    format!(
                        "{} reads {}, which is neither predicted nor given",
                        ns.name, r.var
                    ),
                ));
            }
        }
        cols.push(c);
    }
    let depth = p.spec.max_lag().max(1);
    let mut y0 = Vec::with_capacity(nets.len());
    for ns in nets {
        let v = start
            .iter()
            .find(|(name, _)| name == &ns.target)
            .map(|(_, v)| *v)
            .ok_or_else(|| arg("start", format!("no starting value for {}", ns.target)))?;
        if !v.is_finite() {
            return Err(arg("start", format!("{} is {v}", ns.target)));
        }
        y0.push(v);
    }

    let nm = members.len();
    let n_nets = nets.len();
    let mut values = vec![vec![0.0; rows * nm]; n_nets];
    let mut settled = vec![vec![false; rows * nm]; n_nets];
    let mut converged = vec![false; nm];
    let mut iterations = vec![0; nm];
    let mut bufs: Vec<Vec<Vec<T>>> = p
        .nets
        .iter()
        .map(|n| {
            scratch_lens(n, 1, rows)
                .into_iter()
                .map(|len| vec![T::zero_(); len])
                .collect()
        })
        .collect();
    let mut xs: Vec<Vec<T>> = nets
        .iter()
        .map(|n| vec![T::zero_(); n.n_inputs() * rows])
        .collect();
    let mut out = vec![T::zero_(); rows];
    // past[net][(lag-1) * rows + r]: the network's target `lag` samples back, lag 1..=depth.
    let mut past: Vec<Vec<f64>> = vec![vec![0.0; depth * rows]; n_nets];
    let mut next: Vec<Vec<f64>> = vec![vec![0.0; rows]; n_nets];
    // Per (net, row): consecutive iterations that moved by at most the tolerance.
    let mut calm: Vec<Vec<usize>> = vec![vec![0; rows]; n_nets];
    // A point has settled once it has stayed put for longer than the deepest lag (so every
    // regressor it reads is at the fixed point too).
    let needed = depth + 1;
    for (i, &m) in members.iter().enumerate() {
        for (pn, &v) in past.iter_mut().zip(&y0) {
            pn.fill(v);
        }
        for c in calm.iter_mut() {
            c.fill(0);
        }
        let mut it = 0;
        while it < opts.max_iter {
            it += 1;
            for (ni, ns) in nets.iter().enumerate() {
                let n0 = ns.n_inputs();
                let x = &mut xs[ni];
                for r in 0..rows {
                    for (j, src) in cols[ni].iter().enumerate() {
                        let raw = match *src {
                            Src::Net(n, lag) => past[n][(lag - 1) * rows + r],
                            Src::Exo(e) => exo[e].1[r],
                        };
                        x[r * n0 + j] = T::from_f64((raw - ns.x_mean[j]) / ns.x_std[j]);
                    }
                }
                forward(
                    &p.nets[ni],
                    ns.activation,
                    p.k,
                    m,
                    1,
                    x,
                    rows,
                    &mut bufs[ni],
                    &mut out,
                );
                for (d, o) in next[ni].iter_mut().zip(&out) {
                    *d = ns.y_mean + ns.y_std * o.to_f64();
                }
            }
            let mut all_calm = true;
            for (ni, ns) in nets.iter().enumerate() {
                let scale = ns.y_std.abs().max(f64::MIN_POSITIVE);
                for r in 0..rows {
                    let (new, old) = (next[ni][r], past[ni][r]);
                    let step = (new - old).abs() / scale;
                    if step.is_finite() && step <= opts.tol {
                        calm[ni][r] += 1;
                    } else {
                        calm[ni][r] = 0;
                    }
                    all_calm &= calm[ni][r] >= needed;
                }
                // Shift the past one sample back and put the new prediction at lag 1.
                let pn = &mut past[ni];
                pn.copy_within(0..(depth - 1) * rows, rows);
                pn[..rows].copy_from_slice(&next[ni]);
            }
            if all_calm {
                break;
            }
        }
        iterations[i] = it;
        let mut every = true;
        for ni in 0..n_nets {
            for r in 0..rows {
                let ok = calm[ni][r] >= needed;
                every &= ok;
                values[ni][r * nm + i] = past[ni][r];
                settled[ni][r * nm + i] = ok;
            }
        }
        converged[i] = every;
    }
    Ok(SteadyStates {
        rows,
        members: members.to_vec(),
        values,
        settled,
        converged,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing;

    fn inputs(rows: &[f64]) -> Vec<(String, Vec<f64>)> {
        let mut v: Vec<(String, Vec<f64>)> = (1..=3)
            .map(|i| (format!("well{i}.q_g_slpm"), rows.to_vec()))
            .collect();
        v.push(("p_pump_bar".into(), vec![1.3; rows.len()]));
        v
    }

    fn starts() -> Vec<(String, f64)> {
        (1..=3)
            .flat_map(|i| {
                [
                    (format!("well{i}.q_l_lpm"), 7.5),
                    (format!("well{i}.p_rh_bar"), 1.02),
                ]
            })
            .collect()
    }

    #[test]
    fn a_persistence_network_stays_where_it_starts() {
        // Persistence: y_k = y_{k-1}, so every point is a fixed point and the start is kept.
        let spec = testing::rig_spec(1, 20);
        let p = testing::persistence_posterior::<f64>(&spec, 4, 0, 0.0);
        let s = steady_state(
            &p,
            &inputs(&[1.0, 3.0]),
            &starts(),
            None,
            Default::default(),
        )
        .unwrap();
        assert!(s.converged.iter().all(|&c| c));
        for i in 0..4 {
            assert!((s.value(0, 1, i) - 7.5).abs() < 1e-9);
            assert!((s.value(1, 0, i) - 1.02).abs() < 1e-9);
        }
    }

    #[test]
    fn missing_inputs_and_starts_are_named() {
        let spec = testing::rig_spec(1, 20);
        let p = testing::persistence_posterior::<f64>(&spec, 2, 0, 0.05);
        let mut start = starts();
        start.retain(|(n, _)| n != "well2.p_rh_bar");
        let e = steady_state(&p, &inputs(&[1.0]), &start, None, Default::default()).unwrap_err();
        assert!(e.to_string().contains("well2.p_rh_bar"), "{e}");
        let e = steady_state(
            &p,
            &inputs(&[1.0])[..3],
            &starts(),
            None,
            Default::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("p_pump_bar"), "{e}");
    }
}
