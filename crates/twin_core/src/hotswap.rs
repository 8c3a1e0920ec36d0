//! Hot swap: the serving posterior behind an `ArcSwap`. The step loop `load()`s (no lock);
//! a push is parsed, checked against the running spec, smoke-tested on the recent window and
//! only then stored. Versions only increase; a rejected push leaves the old one serving.
//! With a band limit set ([`HotSwap::with_band_limit`]) a push whose band is far wider than
//! the recent measurements' noise, and than the serving band, is refused too (issue #31: a
//! trainer that calibrated its noise term on data unlike the plant's).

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
    /// Per network, the recent measurements of its target, oldest first: the sensor noise the
    /// band limit is measured in ([`crate::band::noise_sd`]). Empty: no width check.
    pub measured: Vec<Vec<f64>>,
}

/// A pushed band must be at least this many times the serving one on the window to be refused
/// as too wide: a push no wider than what serves now is never refused for its width.
pub const WIDER_THAN_SERVING: f64 = 2.0;

/// The serving posterior and its swap discipline.
#[derive(Debug)]
pub struct HotSwap<T> {
    current: ArcSwap<Posterior<T>>,
    /// Serialises pushes so that the version check and the store are one step; the step loop
    /// never takes it.
    writer: Mutex<()>,
    /// Most band width, in measured sensor-noise sds, a push may have on the window (0: off).
    max_band_over_noise: f64,
}

impl<T: Real> HotSwap<T> {
    pub fn new(initial: Posterior<T>) -> Self {
        Self {
            current: ArcSwap::from_pointee(initial),
            writer: Mutex::new(()),
            max_band_over_noise: 0.0,
        }
    }

    /// Refuse a push whose mean band width on the window is more than `max_band_over_noise`
    /// times the measured sensor noise of its target and more than [`WIDER_THAN_SERVING`]
    /// times the serving band's (0: no width check).
    pub fn with_band_limit(mut self, max_band_over_noise: f64) -> Self {
        self.max_band_over_noise = max_band_over_noise;
        self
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
        if self.max_band_over_noise > 0.0 {
            band_width_check(&running, &new, window, self.max_band_over_noise)?;
        }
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

/// Mean band width of each network of `p` on the window's rows (None: no rows).
fn window_widths<T: Real>(p: &Posterior<T>, window: &SmokeWindow) -> Result<Vec<Option<f64>>> {
    let mut scratch = Vec::new();
    let mut out = Vec::with_capacity(p.spec.networks.len());
    for (net, spec) in p.spec.networks.iter().enumerate() {
        let Some(rows) = window.rows.get(net).filter(|r| !r.is_empty()) else {
            out.push(None);
            continue;
        };
        let preds = predict_batch(p, net, rows)?;
        let n_steps = preds.len() / p.k;
        let total: f64 = (0..n_steps)
            .map(|t| {
                let b = crate::band::band(
                    &preds[t * p.k..(t + 1) * p.k],
                    &p.spec.band,
                    spec.noise_std,
                    &mut scratch,
                );
                b.upper - b.lower
            })
            .sum();
        out.push((n_steps > 0).then(|| total / n_steps as f64));
    }
    Ok(out)
}

/// The band limit: a network of `new` whose mean width on the window is more than
/// `max_over_noise` times its target's measured noise and more than [`WIDER_THAN_SERVING`]
/// times `running`'s is refused, naming both ratios.
pub fn band_width_check<T: Real>(
    running: &Posterior<T>,
    new: &Posterior<T>,
    window: &SmokeWindow,
    max_over_noise: f64,
) -> Result<()> {
    let w_new = window_widths(new, window)?;
    let w_old = window_widths(running, window)?;
    for (net, spec) in new.spec.networks.iter().enumerate() {
        let (Some(wn), Some(Some(wo))) = (w_new[net], w_old.get(net)) else {
            continue;
        };
        let noise = window
            .measured
            .get(net)
            .map_or(f64::NAN, |m| crate::band::noise_sd(m));
        // No usable noise estimate (too few readings, a constant signal): nothing to judge by.
        if !(noise.is_finite() && noise > 0.0) {
            continue;
        }
        if wn > max_over_noise * noise && wn > WIDER_THAN_SERVING * wo {
            return Err(TwinError::BandTooWide {
                network: spec.name.clone(),
                problem: format!(
                    "mean width {wn:.4} is {:.0} times the measured noise sd {noise:.3e} of {} (limit {max_over_noise}) \
                     and {:.1} times the serving band's {wo:.4}: far wider than the data justify",
                    wn / noise,
                    spec.target,
                    wn / wo
                ),
            });
        }
    }
    Ok(())
}
