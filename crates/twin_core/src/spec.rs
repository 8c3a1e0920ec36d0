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
    /// Steady states the networks were trained to reproduce, where the trainer knows them
    /// noise-free: the requester's plant model at the state a retraining identified (docs/
    /// CONTRACTS.md). Empty: none (the offline posterior, a retraining along a degradation).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub steady_reference: Vec<SteadyReference>,
}

/// One target's steady state on a grid of its well's gas injection and the pump pressure
/// ([`Spec::steady_reference`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SteadyReference {
    /// The variable, a network's target (`well3.q_l_lpm`).
    pub target: String,
    /// Pump pressures [bar a], increasing.
    pub p_pump_bar: Vec<f64>,
    /// The well's gas injections [sL/min], increasing (at least two).
    pub q_g_slpm: Vec<f64>,
    /// `values[i][j]`: the steady state at `p_pump_bar[i]`, `q_g_slpm[j]`, in the target's unit.
    pub values: Vec<Vec<f64>>,
    /// Where it comes from, for a person (kept, never interpreted).
    #[serde(default)]
    pub source: String,
}

impl SteadyReference {
    /// The steady state at pump pressure `p` and injection `q`: linear in both between grid
    /// points, `q` held at the grid's ends; `None` when `p` lies outside the pressures (by
    /// more than `p_tol_bar`), where nothing was computed.
    pub fn at(&self, p: f64, q: f64, p_tol_bar: f64) -> Option<f64> {
        let ps = &self.p_pump_bar;
        if !(p >= ps[0] - p_tol_bar && p <= ps[ps.len() - 1] + p_tol_bar) {
            return None;
        }
        let (i, fp) = bracket(ps, p);
        let (j, fq) = bracket(&self.q_g_slpm, q);
        let row = |i: usize| {
            let r = &self.values[i];
            if j + 1 < r.len() {
                r[j] + fq * (r[j + 1] - r[j])
            } else {
                r[j]
            }
        };
        Some(if i + 1 < ps.len() {
            row(i) + fp * (row(i + 1) - row(i))
        } else {
            row(i)
        })
    }

    fn validate(&self, field: &str, targets: &[&str]) -> Result<()> {
        if !targets.contains(&self.target.as_str()) {
            return Err(spec_err(
                format!("{field}.target"),
                format!("{:?} is no network's target", self.target),
            ));
        }
        for (name, v, min) in [
            ("p_pump_bar", &self.p_pump_bar, 1),
            ("q_g_slpm", &self.q_g_slpm, 2),
        ] {
            if v.len() < min {
                return Err(spec_err(
                    format!("{field}.{name}"),
                    format!("needs at least {min} entries, has {}", v.len()),
                ));
            }
            if v.iter().any(|x| !x.is_finite()) || v.windows(2).any(|w| w[1] <= w[0]) {
                return Err(spec_err(
                    format!("{field}.{name}"),
                    "must be finite and increasing",
                ));
            }
        }
        if self.values.len() != self.p_pump_bar.len() {
            return Err(spec_err(
                format!("{field}.values"),
                format!(
                    "has {} rows, p_pump_bar has {} entries",
                    self.values.len(),
                    self.p_pump_bar.len()
                ),
            ));
        }
        for (i, r) in self.values.iter().enumerate() {
            if r.len() != self.q_g_slpm.len() || r.iter().any(|x| !x.is_finite()) {
                return Err(spec_err(
                    format!("{field}.values[{i}]"),
                    format!(
                        "must hold {} finite numbers (one per q_g_slpm)",
                        self.q_g_slpm.len()
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Index `i` and fraction `f` of `x` between `grid[i]` and `grid[i + 1]`, clamped to the
/// grid (`f` in [0, 1]; the last index with `f = 0` for a one-point grid).
fn bracket(grid: &[f64], x: f64) -> (usize, f64) {
    let n = grid.len();
    if n == 1 || x <= grid[0] {
        return (0, 0.0);
    }
    if x >= grid[n - 1] {
        return (n - 2, 1.0);
    }
    let i = grid
        .partition_point(|&g| g <= x)
        .saturating_sub(1)
        .min(n - 2);
    (i, (x - grid[i]) / (grid[i + 1] - grid[i]))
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
        let targets: Vec<&str> = self.networks.iter().map(|n| n.target.as_str()).collect();
        for (i, r) in self.steady_reference.iter().enumerate() {
            r.validate(&format!("steady_reference[{i}]"), &targets)?;
            if self.steady_reference[..i]
                .iter()
                .any(|o| o.target == r.target)
            {
                return Err(spec_err(
                    format!("steady_reference[{i}].target"),
                    format!("{} appears twice", r.target),
                ));
            }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::rig_spec;

    fn reference() -> SteadyReference {
        SteadyReference {
            target: "well1.q_l_lpm".into(),
            p_pump_bar: vec![1.3, 1.5],
            q_g_slpm: vec![1.0, 2.0, 3.0],
            values: vec![vec![4.0, 4.5, 4.8], vec![6.0, 6.5, 6.8]],
            source: "test".into(),
        }
    }

    #[test]
    fn a_steady_reference_interpolates_in_both_and_knows_its_pressures() {
        let r = reference();
        assert_eq!(r.at(1.3, 1.0, 0.0), Some(4.0));
        assert!((r.at(1.4, 1.5, 0.0).unwrap() - 5.25).abs() < 1e-12);
        // Held at the ends of the gas grid, not at the pressure's.
        assert_eq!(r.at(1.5, 9.0, 0.0), Some(6.8));
        assert_eq!(r.at(1.6, 2.0, 0.0), None);
        assert_eq!(r.at(1.51, 2.0, 0.02), Some(6.5));
        let one = SteadyReference {
            p_pump_bar: vec![1.4],
            values: vec![vec![4.0, 4.5, 4.8]],
            ..reference()
        };
        assert_eq!(one.at(1.4, 2.5, 0.0), Some(4.65));
        assert_eq!(one.at(1.41, 2.5, 0.0), None);
    }

    #[test]
    fn a_bad_steady_reference_names_its_field() {
        let mut spec = rig_spec(2, 4);
        spec.steady_reference = vec![reference()];
        spec.validate().unwrap();
        let back = Spec::from_json(&spec.to_json()).unwrap();
        assert_eq!(back.steady_reference, spec.steady_reference);
        type Mutate = Box<dyn Fn(&mut SteadyReference)>;
        let cases: Vec<(Mutate, &str)> = vec![
            (
                Box::new(|r| r.target = "well9.q_l_lpm".into()),
                "steady_reference[0].target",
            ),
            (
                Box::new(|r| r.q_g_slpm = vec![1.0, 1.0, 3.0]),
                "steady_reference[0].q_g_slpm",
            ),
            (
                Box::new(|r| r.p_pump_bar.clear()),
                "steady_reference[0].p_pump_bar",
            ),
        ];
        for (mutate, field) in cases {
            let mut bad = spec.clone();
            mutate(&mut bad.steady_reference[0]);
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        let mut bad = spec.clone();
        bad.steady_reference[0].values[1][2] = f64::NAN;
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("steady_reference[0].values[1]"), "{e}");
        let mut bad = spec.clone();
        bad.steady_reference[0].values.pop();
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("steady_reference[0].values"), "{e}");
        let mut bad = spec.clone();
        bad.steady_reference.push(reference());
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("steady_reference[1].target"), "{e}");
    }
}
