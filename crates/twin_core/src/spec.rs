//! The NARX spec carried in a posterior file's `__metadata__` (docs/CONTRACTS.md): which
//! variables at which lags feed which network, the layer sizes, the activation, the scalers,
//! the observation noise and the band definition. Nothing about the rig is hard-coded: a file
//! that predicts other variables from other inputs works the same way.

use serde::{Deserialize, Serialize};

use crate::error::{Result, spec_err};

/// The only `schema_version` of the spec this crate reads.
pub const SPEC_SCHEMA_VERSION: u64 = 1;
/// The `format` metadata value of a posterior file.
pub const FORMAT_NAME: &str = "gaslift-twin-posterior";

/// Hidden-layer nonlinearity; the output layer is always linear.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Tanh,
}

/// One regressor group: a variable at a list of lags (samples back, each >= 1).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Regressor {
    pub var: String,
    pub lags: Vec<usize>,
}

/// One MISO network of the ensemble.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkSpec {
    /// Tensor prefix, e.g. `well1.q_l`.
    pub name: String,
    /// Variable the network predicts, e.g. `well1.q_l_lpm`.
    pub target: String,
    pub activation: Activation,
    pub hidden: Vec<usize>,
    pub regressors: Vec<Regressor>,
    pub x_mean: Vec<f64>,
    pub x_std: Vec<f64>,
    pub y_mean: f64,
    pub y_std: f64,
    /// Observation noise (1 sigma) in the target's unit.
    pub noise_std: f64,
}

/// How the coverage band is taken over the ensemble.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BandKind {
    /// The paper's band: inf and sup over the ensemble.
    Minmax,
    /// The `lower_q` and `upper_q` quantiles of the ensemble.
    Quantile,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BandSpec {
    pub kind: BandKind,
    pub lower_q: f64,
    pub upper_q: f64,
    /// The predictive band widens by `noise_k * noise_std` on both sides.
    pub noise_k: f64,
}

impl Default for BandSpec {
    fn default() -> Self {
        Self {
            kind: BandKind::Minmax,
            lower_q: 0.025,
            upper_q: 0.975,
            noise_k: 2.0,
        }
    }
}

/// The whole `spec` document.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spec {
    pub schema_version: u64,
    pub version: u64,
    pub dt_s: f64,
    pub networks: Vec<NetworkSpec>,
    #[serde(default)]
    pub band: BandSpec,
    /// Free-form, carried through untouched.
    #[serde(default)]
    pub provenance: serde_json::Value,
}

impl NetworkSpec {
    /// Number of regressor columns (`n_0`).
    pub fn n_inputs(&self) -> usize {
        self.regressors.iter().map(|r| r.lags.len()).sum()
    }

    /// Layer widths `n_0, n_1, .., n_{L-1}, 1`.
    pub fn widths(&self) -> Vec<usize> {
        let mut w = Vec::with_capacity(self.hidden.len() + 2);
        w.push(self.n_inputs());
        w.extend_from_slice(&self.hidden);
        w.push(1);
        w
    }

    /// Largest lag of any regressor.
    pub fn max_lag(&self) -> usize {
        self.regressors
            .iter()
            .flat_map(|r| r.lags.iter().copied())
            .max()
            .unwrap_or(0)
    }
}

impl Spec {
    /// Parse and validate the `spec` JSON text.
    pub fn from_json(text: &str) -> Result<Self> {
        let spec: Spec = serde_json::from_str(text).map_err(|e| spec_err("spec", e.to_string()))?;
        spec.validate()?;
        Ok(spec)
    }

    pub fn to_json(&self) -> String {
        // Serialising plain data structs with string keys cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }

    /// Largest lag over all networks: the number of samples before the first prediction.
    pub fn max_lag(&self) -> usize {
        self.networks.iter().map(|n| n.max_lag()).max().unwrap_or(0)
    }

    /// Check everything the evaluator relies on, naming the offending field.
    pub fn validate(&self) -> Result<()> {
        if self.schema_version != SPEC_SCHEMA_VERSION {
            return Err(spec_err(
                "schema_version",
                format!(
                    "is {}, this twin reads {SPEC_SCHEMA_VERSION}",
                    self.schema_version
                ),
            ));
        }
        if self.version == 0 {
            return Err(spec_err("version", "must be a positive integer"));
        }
        if !(self.dt_s.is_finite() && self.dt_s > 0.0) {
            return Err(spec_err("dt_s", format!("must be > 0, is {}", self.dt_s)));
        }
        if self.networks.is_empty() {
            return Err(spec_err("networks", "is empty"));
        }
        let b = &self.band;
        if !(0.0..=1.0).contains(&b.lower_q)
            || !(0.0..=1.0).contains(&b.upper_q)
            || b.lower_q > b.upper_q
        {
            return Err(spec_err(
                "band",
                format!(
                    "need 0 <= lower_q <= upper_q <= 1, got {} and {}",
                    b.lower_q, b.upper_q
                ),
            ));
        }
        if !(b.noise_k.is_finite() && b.noise_k >= 0.0) {
            return Err(spec_err(
                "band.noise_k",
                format!("must be >= 0, is {}", b.noise_k),
            ));
        }
        for (i, n) in self.networks.iter().enumerate() {
            let f = |field: &str| format!("networks[{i}] ({}).{field}", n.name);
            if n.name.is_empty() {
                return Err(spec_err(format!("networks[{i}].name"), "is empty"));
            }
            if self.networks[..i].iter().any(|m| m.name == n.name) {
                return Err(spec_err(f("name"), "appears twice"));
            }
            if n.target.is_empty() {
                return Err(spec_err(f("target"), "is empty"));
            }
            if n.regressors.is_empty() {
                return Err(spec_err(f("regressors"), "is empty"));
            }
            for r in &n.regressors {
                if r.lags.is_empty() {
                    return Err(spec_err(f("regressors"), format!("{} has no lags", r.var)));
                }
                if r.lags.contains(&0) {
                    // Lag 0 would use the sample being predicted (CONTRACTS.md, sample timing).
                    return Err(spec_err(
                        f("regressors"),
                        format!("{} has lag 0; lags must be >= 1", r.var),
                    ));
                }
            }
            if n.hidden.contains(&0) {
                return Err(spec_err(f("hidden"), "has a zero-width layer"));
            }
            let ni = n.n_inputs();
            for (name, v) in [("x_mean", &n.x_mean), ("x_std", &n.x_std)] {
                if v.len() != ni {
                    return Err(spec_err(
                        f(name),
                        format!("has {} entries, the regressors give {ni}", v.len()),
                    ));
                }
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(spec_err(f(name), "has a non-finite entry"));
                }
            }
            if let Some(j) = n.x_std.iter().position(|s| *s <= 0.0) {
                return Err(spec_err(
                    f("x_std"),
                    format!("entry {j} is {} (must be > 0)", n.x_std[j]),
                ));
            }
            if !n.y_mean.is_finite() {
                return Err(spec_err(f("y_mean"), "is not finite"));
            }
            if !(n.y_std.is_finite() && n.y_std > 0.0) {
                return Err(spec_err(f("y_std"), format!("must be > 0, is {}", n.y_std)));
            }
            if !(n.noise_std.is_finite() && n.noise_std >= 0.0) {
                return Err(spec_err(
                    f("noise_std"),
                    format!("must be >= 0, is {}", n.noise_std),
                ));
            }
        }
        Ok(())
    }

    /// The structural part that a hot swap must keep: same networks, targets and regressors
    /// (variables and lags), same sample time. Weights, K, scalers, hidden sizes, noise and
    /// band may change (a retrain or a reduction changes them).
    pub fn check_compatible(&self, pushed: &Spec) -> Result<()> {
        use crate::error::TwinError::SpecMismatch;
        if self.dt_s != pushed.dt_s {
            return Err(SpecMismatch {
                field: "dt_s".into(),
                running: self.dt_s.to_string(),
                pushed: pushed.dt_s.to_string(),
            });
        }
        let names = |s: &Spec| {
            s.networks
                .iter()
                .map(|n| n.name.clone())
                .collect::<Vec<_>>()
        };
        if names(self) != names(pushed) {
            return Err(SpecMismatch {
                field: "networks".into(),
                running: format!("{:?}", names(self)),
                pushed: format!("{:?}", names(pushed)),
            });
        }
        for (a, b) in self.networks.iter().zip(&pushed.networks) {
            if a.target != b.target {
                return Err(SpecMismatch {
                    field: format!("{}.target", a.name),
                    running: a.target.clone(),
                    pushed: b.target.clone(),
                });
            }
            if a.regressors != b.regressors {
                let show = |n: &NetworkSpec| {
                    n.regressors
                        .iter()
                        .map(|r| format!("{}{:?}", r.var, r.lags))
                        .collect::<Vec<_>>()
                        .join(" ")
                };
                return Err(SpecMismatch {
                    field: format!("{}.regressors", a.name),
                    running: show(a),
                    pushed: show(b),
                });
            }
        }
        Ok(())
    }
}
