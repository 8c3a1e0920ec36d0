//! The anchored simulation: a predictor that a slow drift cannot hide in (issue #25).
//!
//! The one-step-ahead predictor reads the last *measured* outputs, so a plant that drifts
//! slowly drags its regressors along and the residual stays small: the band counts only what
//! is left. Here one network per target runs on the measured inputs but on its *own* past
//! outputs, pulled toward each measurement by a small gain `L`:
//!
//! ```text
//! p_t = f(s_{t-1}, ..., u_{t-1}, ...)      (the model's prediction of sample t)
//! r_t = y_t - p_t                          (the residual: what the detector reads)
//! s_t = p_t + L r_t                        (the anchored output the next prediction reads)
//! ```
//!
//! `L = 1` is the one-step predictor, `L = 0` a free run, which on a real plant wanders off
//! with every bit of model error. In between, an offset of the plant is absorbed with a time
//! constant of about 1/L samples, so a ramp leaves a residual of about its slope times 1/L
//! that lasts as long as the ramp: a sequential test (`cognitive::cusum`) sees it long before
//! the band does. A reading flagged missing is not a measurement: the simulation runs free
//! through it (`s_t = p_t`) and gives no residual.
//!
//! One member is rolled (by default the posterior-mean network), so the cost per sample is
//! one network evaluation per target, a K-th of the band's.

use crate::error::{Result, TwinError};
use crate::eval::MemberScratch;
use crate::history::History;
use crate::posterior::Posterior;
use crate::scalar::Real;

/// The anchored simulation of one posterior's networks.
#[derive(Debug)]
pub struct Anchored<T> {
    hist: History,
    scratch: Vec<MemberScratch<T>>,
    gain: f64,
    member: usize,
    /// Per network, its target's name.
    targets: Vec<String>,
    /// Per history variable, the network that predicts it (its anchored value is used).
    producer: Vec<Option<usize>>,
    /// The history's variables (its names, held apart so a push can look them up).
    vars: Vec<String>,
    /// Per network, its prediction of the next sample (none until the history is ready).
    pred: Vec<Option<f64>>,
    x: Vec<f64>,
}

impl<T: Real> Anchored<T> {
    /// Roll member `member` of `p` with anchoring gain `gain` in (0, 1].
    pub fn new(p: &Posterior<T>, gain: f64, member: usize) -> Result<Self> {
        if !(gain.is_finite() && gain > 0.0 && gain <= 1.0) {
            return Err(TwinError::Argument {
                name: "gain".into(),
                problem: format!("must lie in (0, 1], got {gain}"),
            });
        }
        if member >= p.k {
            return Err(TwinError::Argument {
                name: "member".into(),
                problem: format!("{member} is out of range for K = {}", p.k),
            });
        }
        let hist = History::new(&p.spec);
        let targets: Vec<String> = p.spec.networks.iter().map(|n| n.target.clone()).collect();
        let producer = hist
            .vars()
            .iter()
            .map(|v| targets.iter().position(|t| t == v))
            .collect();
        Ok(Self {
            scratch: (0..p.nets.len())
                .map(|n| MemberScratch::new(p, n))
                .collect(),
            pred: vec![None; targets.len()],
            vars: hist.vars().to_vec(),
            hist,
            gain,
            member,
            targets,
            producer,
            x: Vec::new(),
        })
    }

    /// The networks' targets, in posterior order (the order of [`Anchored::step`]'s output).
    pub fn targets(&self) -> &[String] {
        &self.targets
    }

    /// Start again from the next sample (a new posterior, a plant restart).
    pub fn reset(&mut self) {
        self.hist.clear();
        self.pred.iter_mut().for_each(|p| *p = None);
    }

    /// Feed one sample's readings (`lookup` by name, `None` for a reading that is missing or
    /// flagged); returns, per network, the residual `y_t - p_t` of its target (none before the
    /// history is full, or for a missing reading). Then predicts the next sample.
    pub fn step(
        &mut self,
        p: &Posterior<T>,
        lookup: impl Fn(&str) -> Option<f64>,
    ) -> Result<Vec<Option<f64>>> {
        let mut res = vec![None; self.targets.len()];
        // The anchored value of each target: the measurement while there is no prediction
        // yet, the prediction pulled toward the measurement after.
        let mut anchored: Vec<Option<f64>> = vec![None; self.targets.len()];
        for (net, t) in self.targets.iter().enumerate() {
            let y = lookup(t);
            anchored[net] = match (self.pred[net], y) {
                (Some(pr), Some(y)) => {
                    res[net] = Some(y - pr);
                    Some(pr + self.gain * (y - pr))
                }
                (Some(pr), None) => Some(pr),
                (None, y) => y,
            };
        }
        if anchored.iter().any(Option::is_none) {
            // Missing before the first prediction: nothing to run free on yet.
            self.reset();
            return Ok(res);
        }
        let (producer, vars) = (&self.producer, &self.vars);
        self.hist.push(|name| {
            let v = vars.iter().position(|x| x == name)?;
            match producer[v] {
                Some(net) => anchored[net],
                None => lookup(name),
            }
        })?;
        for net in 0..self.targets.len() {
            self.pred[net] = if self.hist.regressors_into(net, &mut self.x) {
                Some(self.scratch[net].eval(p, net, self.member, &self.x)?)
            } else {
                None
            };
        }
        Ok(res)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{persistence_posterior, rig_spec};

    /// A persistence model (y_t = y_t-1) on a ramp of slope a: the one-step residual is a,
    /// the anchored one a / L, and a free run through a missing reading gives none.
    #[test]
    fn a_ramp_leaves_a_residual_of_its_slope_over_the_gain() {
        let spec = rig_spec(1, 8);
        let p = persistence_posterior::<f64>(&spec, 3, 1, 0.0);
        let ramp = spec.networks[0].target.clone();
        for gain in [1.0, 0.1] {
            let mut a = Anchored::new(&p, gain, 0).unwrap();
            let mut last = None;
            for k in 0..400 {
                let r = a
                    .step(&p, |name| {
                        Some(if name == ramp {
                            1.0 + 0.01 * k as f64
                        } else {
                            1.0
                        })
                    })
                    .unwrap();
                last = r[0];
                assert!(r[1..].iter().all(|x| x.is_none_or(|x| x.abs() < 1e-9)));
            }
            let r = last.unwrap();
            assert!((r / (0.01 / gain) - 1.0).abs() < 1e-6, "gain {gain}: {r}");
            let r = a.step(&p, |name| (name != ramp).then_some(1.0)).unwrap();
            assert!(r[0].is_none());
        }
        assert!(Anchored::new(&p, 0.0, 0).is_err());
        let e = Anchored::new(&p, 0.5, p.k).unwrap_err().to_string();
        assert!(e.contains("member"), "{e}");
    }
}
