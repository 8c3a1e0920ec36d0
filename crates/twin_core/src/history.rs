//! The regressor builder: ring buffers of every variable the spec reads, fed one sample at a
//! time through a name -> value lookup, and the regressor rows built from them.

use std::collections::VecDeque;

use crate::error::{Result, TwinError};
use crate::spec::Spec;

/// Past values of every regressor variable, newest first, deep enough for the largest lag.
#[derive(Debug, Clone)]
pub struct History {
    vars: Vec<String>,
    /// rings[v][0] is the newest sample of variable v (lag 1 for the next prediction).
    rings: Vec<VecDeque<f64>>,
    depth: usize,
    /// Per network, its regressor columns as (variable index, lag).
    columns: Vec<Vec<(usize, usize)>>,
}

impl History {
    pub fn new(spec: &Spec) -> Self {
        let mut vars: Vec<String> = Vec::new();
        let mut columns = Vec::with_capacity(spec.networks.len());
        for net in &spec.networks {
            let mut cols = Vec::with_capacity(net.n_inputs());
            for r in &net.regressors {
                let vi = match vars.iter().position(|v| *v == r.var) {
                    Some(i) => i,
                    None => {
                        vars.push(r.var.clone());
                        vars.len() - 1
                    }
                };
                cols.extend(r.lags.iter().map(|&lag| (vi, lag)));
            }
            columns.push(cols);
        }
        let depth = spec.max_lag().max(1);
        Self {
            rings: vars
                .iter()
                .map(|_| VecDeque::with_capacity(depth + 1))
                .collect(),
            vars,
            depth,
            columns,
        }
    }

    /// The variables read, in first-use order.
    pub fn vars(&self) -> &[String] {
        &self.vars
    }

    pub fn var_index(&self, name: &str) -> Option<usize> {
        self.vars.iter().position(|v| v == name)
    }

    /// Per network, (variable index, lag) of every regressor column.
    pub fn columns(&self) -> &[Vec<(usize, usize)>] {
        &self.columns
    }

    /// Append one sample. Every variable is looked up and checked before any ring changes, so
    /// a bad sample leaves the history as it was.
    pub fn push(&mut self, lookup: impl Fn(&str) -> Option<f64>) -> Result<()> {
        let mut vals = Vec::with_capacity(self.vars.len());
        for v in &self.vars {
            match lookup(v) {
                Some(x) if x.is_finite() => vals.push(x),
                Some(x) => {
                    return Err(TwinError::Variable {
                        var: v.clone(),
                        problem: format!("is {x}"),
                    });
                }
                None => {
                    return Err(TwinError::Variable {
                        var: v.clone(),
                        problem: "missing from the sample".into(),
                    });
                }
            }
        }
        for (ring, x) in self.rings.iter_mut().zip(vals) {
            ring.push_front(x);
            ring.truncate(self.depth);
        }
        Ok(())
    }

    /// Forget everything (a plant restart or a gap): predictions wait until it refills.
    pub fn clear(&mut self) {
        for r in &mut self.rings {
            r.clear();
        }
    }

    /// Samples held (at most the largest lag).
    pub fn len(&self) -> usize {
        self.rings.first().map_or(0, |r| r.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Enough samples for every lag.
    pub fn ready(&self) -> bool {
        self.len() >= self.depth
    }

    /// Samples still needed before predictions resume.
    pub fn missing(&self) -> usize {
        self.depth - self.len()
    }

    /// Variable `v` at `lag` (1 = newest). None while the history is shorter than `lag`.
    pub fn value(&self, v: usize, lag: usize) -> Option<f64> {
        self.rings.get(v)?.get(lag.checked_sub(1)?).copied()
    }

    /// Network `net`'s raw regressors for the next sample into `out`; false while not ready.
    pub fn regressors_into(&self, net: usize, out: &mut Vec<f64>) -> bool {
        out.clear();
        for &(v, lag) in &self.columns[net] {
            match self.value(v, lag) {
                Some(x) => out.push(x),
                None => return false,
            }
        }
        true
    }
}
