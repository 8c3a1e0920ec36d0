//! Hot swap: the serving posterior behind an `ArcSwap`. The step loop `load()`s (no lock);
//! a push is parsed, checked against the running spec, smoke-tested on the recent window and
//! only then stored. Versions only increase; a rejected push leaves the old one serving.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use arc_swap::ArcSwap;

use crate::error::{Result, TwinError};
use crate::eval::predict_batch;
use crate::posterior::Posterior;
use crate::scalar::Real;

/// Physical bounds per variable name (inclusive, in the variable's unit). A target without an
/// entry is only checked for finiteness.
#[derive(Debug, Clone, Default)]
pub struct PhysicalBounds(pub HashMap<String, (f64, f64)>);

/// The recent window the smoke prediction runs on: per network, row-major raw regressor rows.
#[derive(Debug, Clone, Default)]
pub struct SmokeWindow {
    pub rows: Vec<Vec<f64>>,
}

/// The serving posterior and its swap discipline.
#[derive(Debug)]
pub struct HotSwap<T> {
    current: ArcSwap<Posterior<T>>,
    /// Serialises pushes so that the version check and the store are one step; the step loop
    /// never takes it.
    writer: Mutex<()>,
}

impl<T: Real> HotSwap<T> {
    pub fn new(initial: Posterior<T>) -> Self {
        Self {
            current: ArcSwap::from_pointee(initial),
            writer: Mutex::new(()),
        }
    }

    /// The posterior serving now (an atomic pointer load, no lock).
    pub fn load(&self) -> Arc<Posterior<T>> {
        self.current.load_full()
    }

    pub fn version(&self) -> u64 {
        self.current.load().spec.version
    }

    /// Validate a pushed posterior against the serving one without storing it.
    pub fn validate(
        &self,
        bytes: &[u8],
        window: &SmokeWindow,
        bounds: &PhysicalBounds,
    ) -> Result<Posterior<T>> {
        let running = self.current.load();
        let new = Posterior::<T>::from_bytes(bytes)?;
        running.spec.check_compatible(&new.spec)?;
        if new.spec.version <= running.spec.version {
            return Err(TwinError::StaleVersion {
                serving: running.spec.version,
                pushed: new.spec.version,
            });
        }
        smoke(&new, window, bounds)?;
        Ok(new)
    }

    /// Validate and, if it passes, store: returns the new serving version.
    pub fn try_swap(
        &self,
        bytes: &[u8],
        window: &SmokeWindow,
        bounds: &PhysicalBounds,
    ) -> Result<u64> {
        let new = self.validate(bytes, window, bounds)?;
        self.store_validated(new)
    }

    /// Store a posterior that passed [`HotSwap::validate`], re-checking under the writer lock
    /// that it is still newer than the serving one (another push may have won meanwhile).
    pub fn store_validated(&self, new: Posterior<T>) -> Result<u64> {
        // A poisoned lock only means another push panicked; the stored posterior is still
        // consistent, so carry on.
        let _w = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        let serving = self.current.load().spec.version;
        if new.spec.version <= serving {
            return Err(TwinError::StaleVersion {
                serving,
                pushed: new.spec.version,
            });
        }
        let v = new.spec.version;
        self.current.store(Arc::new(new));
        Ok(v)
    }
}

/// Smoke prediction: every member on every row of the recent window must be finite, and the
/// ensemble mean inside the target's physical bounds.
pub fn smoke<T: Real>(
    p: &Posterior<T>,
    window: &SmokeWindow,
    bounds: &PhysicalBounds,
) -> Result<()> {
    for (net, spec) in p.spec.networks.iter().enumerate() {
        let Some(rows) = window.rows.get(net) else {
            continue;
        };
        if rows.is_empty() {
            continue;
        }
        let preds = predict_batch(p, net, rows).map_err(|e| TwinError::Smoke {
            network: spec.name.clone(),
            problem: e.to_string(),
        })?;
        let n_steps = preds.len() / p.k;
        for t in 0..n_steps {
            let row = &preds[t * p.k..(t + 1) * p.k];
            if let Some(m) = row.iter().position(|v| !v.is_finite()) {
                return Err(TwinError::Smoke {
                    network: spec.name.clone(),
                    problem: format!("member {m} predicts {} at window row {t}", row[m]),
                });
            }
            let mean = row.iter().sum::<f64>() / p.k as f64;
            if let Some(&(lo, hi)) = bounds.0.get(&spec.target)
                && !(lo..=hi).contains(&mean)
            {
                return Err(TwinError::Smoke {
                    network: spec.name.clone(),
                    problem: format!(
                        "mean prediction {mean:e} of {} at window row {t} is outside the physical bounds [{lo:e}, {hi:e}]",
                        spec.target
                    ),
                });
            }
        }
    }
    Ok(())
}
