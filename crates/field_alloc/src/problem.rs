//! The allocation problem of a field: wells with their performance curves and bounds, the
//! plants (platforms, manifolds) whose wells share one lift-gas limit, and the compressors
//! whose limit several plants share. Edges carry engineering units in their names (sL/min of
//! gas, L/min of liquid), as the rest of the project's messages do.

use serde::{Deserialize, Serialize};

/// Schema version of a [`Problem`] read from JSON or TOML.
pub const PROBLEM_SCHEMA_VERSION: u32 = 1;

/// A well's steady liquid flow as a function of its gas injection, tabulated: linear between
/// the points, undefined outside them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Curve {
    /// Gas injection, strictly increasing [sL/min].
    pub q_g_slpm: Vec<f64>,
    /// Steady liquid flow at each `q_g_slpm` [L/min].
    pub q_l_lpm: Vec<f64>,
}

impl Curve {
    /// The liquid flow at `q` [sL/min], linear between points (clamped to the ends).
    pub fn q_l(&self, q: f64) -> f64 {
        let x = &self.q_g_slpm;
        let y = &self.q_l_lpm;
        if q <= x[0] {
            return y[0];
        }
        let last = x.len() - 1;
        if q >= x[last] {
            return y[last];
        }
        // partition_point: the first point right of q, so x[k-1] <= q < x[k].
        let k = x.partition_point(|v| *v <= q);
        let t = (q - x[k - 1]) / (x[k] - x[k - 1]);
        y[k - 1] + t * (y[k] - y[k - 1])
    }
}

/// What the operator has set for a well.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The optimiser chooses its gas within its bounds.
    #[default]
    Open,
    /// Its gas stays where it is (`current_q_g_slpm`); it still uses the plant's gas.
    Locked,
    /// Shut in by the operator: no gas, no production.
    ShutIn,
}

/// One well of the field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Well {
    /// The name an operator reads ("A-17").
    pub name: String,
    /// Index into [`Problem::plants`].
    pub plant: usize,
    pub curve: Curve,
    /// Value of one L/min of its liquid (the objective's weight) [value/(L/min)].
    #[serde(default = "one")]
    pub weight: f64,
    /// Least gas while it produces [sL/min].
    pub q_g_min_slpm: f64,
    /// Most gas [sL/min].
    pub q_g_max_slpm: f64,
    /// The gas it gets now [sL/min] (what moves are measured from; a locked well keeps it).
    pub current_q_g_slpm: f64,
    #[serde(default)]
    pub status: Status,
    /// The optimiser may shut it in (no gas, no liquid) when the gas is worth more elsewhere.
    #[serde(default)]
    pub may_shut_in: bool,
}

fn one() -> f64 {
    1.0
}

/// Wells that share one lift-gas limit (a platform's manifold).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plant {
    pub name: String,
    /// Lift gas available to its wells together [sL/min].
    pub gas_limit_slpm: f64,
    /// What one sL/min of lift gas costs here [value/(sL/min)] (compression): a well gets
    /// gas only while its liquid is worth more.
    #[serde(default)]
    pub gas_cost_per_slpm: f64,
    /// Index into [`Problem::compressors`] when a compressor feeds this plant with others.
    #[serde(default)]
    pub compressor: Option<usize>,
}

/// A limit shared by several plants (one compressor feeding two platforms).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Compressor {
    pub name: String,
    pub gas_limit_slpm: f64,
}

/// A field's allocation problem: maximise the sum of each well's weighted liquid flow less
/// its gas cost, subject to every plant's and compressor's gas limit and each well's bounds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Problem {
    /// Must be [`PROBLEM_SCHEMA_VERSION`].
    pub schema_version: u32,
    pub wells: Vec<Well>,
    pub plants: Vec<Plant>,
    #[serde(default)]
    pub compressors: Vec<Compressor>,
}

/// A problem that cannot be solved as given: the field and what is wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProblemError {
    #[error("{field}: {problem}")]
    Field { field: String, problem: String },
    #[error(
        "infeasible: {constraint} needs {need_slpm:.4} sL/min for its wells' minimum and \
         locked gas, its limit is {limit_slpm:.4} sL/min"
    )]
    Infeasible {
        constraint: String,
        need_slpm: f64,
        limit_slpm: f64,
    },
    #[error(
        "well {well}: its curve is not concave at {q_g_slpm:.4} sL/min; the equal-slope \
         solution needs concave curves (smooth it, or narrow the well's gas range)"
    )]
    NotConcave { well: String, q_g_slpm: f64 },
    #[error("the solver failed: {0}")]
    Solver(String),
}

fn field_err(field: impl Into<String>, problem: impl Into<String>) -> ProblemError {
    ProblemError::Field {
        field: field.into(),
        problem: problem.into(),
    }
}

/// A piece of a well's curve between two breakpoints within its bounds: `len` sL/min at
/// `slope` value per sL/min (gas cost included).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Segment {
    pub len: f64,
    pub slope: f64,
}

/// A well as the solvers see it: where it starts, the value there and its segments above.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Pieces {
    /// Gas at the start of the first segment [sL/min] (its minimum, or its locked gas).
    pub base: f64,
    /// Value at `base` (weighted liquid less gas cost).
    pub base_value: f64,
    pub segments: Vec<Segment>,
}

impl Problem {
    /// Checks every field; the first problem found names its field.
    pub fn validate(&self) -> Result<(), ProblemError> {
        if self.schema_version != PROBLEM_SCHEMA_VERSION {
            return Err(field_err(
                "schema_version",
                format!(
                    "is {}, this build reads {PROBLEM_SCHEMA_VERSION}",
                    self.schema_version
                ),
            ));
        }
        if self.plants.is_empty() {
            return Err(field_err("plants", "is empty: a well needs a plant"));
        }
        let finite_nonneg = |f: String, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(field_err(f, format!("is {v}, must be finite and >= 0")))
            }
        };
        for (k, c) in self.compressors.iter().enumerate() {
            finite_nonneg(format!("compressors[{k}].gas_limit_slpm"), c.gas_limit_slpm)?;
        }
        for (k, p) in self.plants.iter().enumerate() {
            finite_nonneg(format!("plants[{k}].gas_limit_slpm"), p.gas_limit_slpm)?;
            if !p.gas_cost_per_slpm.is_finite() {
                return Err(field_err(
                    format!("plants[{k}].gas_cost_per_slpm"),
                    "must be finite",
                ));
            }
            if let Some(c) = p.compressor
                && c >= self.compressors.len()
            {
                return Err(field_err(
                    format!("plants[{k}].compressor"),
                    format!("is {c}, there are {} compressors", self.compressors.len()),
                ));
            }
        }
        for (k, w) in self.wells.iter().enumerate() {
            let f = |name: &str| format!("wells[{k}] ({}).{name}", w.name);
            if w.plant >= self.plants.len() {
                return Err(field_err(
                    f("plant"),
                    format!("is {}, there are {} plants", w.plant, self.plants.len()),
                ));
            }
            let x = &w.curve.q_g_slpm;
            let y = &w.curve.q_l_lpm;
            if x.len() < 2 || x.len() != y.len() {
                return Err(field_err(
                    f("curve"),
                    format!(
                        "has {} gas and {} liquid points, needs two or more of each, as many",
                        x.len(),
                        y.len()
                    ),
                ));
            }
            if let Some(i) = x.iter().chain(y).position(|v| !v.is_finite()) {
                return Err(field_err(f("curve"), format!("point {i} is not finite")));
            }
            if let Some(i) = x.windows(2).position(|p| p[1] <= p[0]) {
                return Err(field_err(
                    f("curve.q_g_slpm"),
                    format!("is not strictly increasing at point {}", i + 1),
                ));
            }
            if !(w.weight.is_finite() && w.weight >= 0.0) {
                return Err(field_err(f("weight"), "must be finite and >= 0"));
            }
            let (lo, hi) = (w.q_g_min_slpm, w.q_g_max_slpm);
            if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && lo <= hi) {
                return Err(field_err(
                    f("q_g_min_slpm"),
                    format!("[{lo}, {hi}] is not a range of finite gas rates >= 0"),
                ));
            }
            if lo < x[0] || hi > x[x.len() - 1] {
                return Err(field_err(
                    f("q_g_max_slpm"),
                    format!(
                        "[{lo}, {hi}] reaches outside the curve's [{}, {}]",
                        x[0],
                        x[x.len() - 1]
                    ),
                ));
            }
            if !w.current_q_g_slpm.is_finite() || w.current_q_g_slpm < 0.0 {
                return Err(field_err(f("current_q_g_slpm"), "must be finite and >= 0"));
            }
            if w.status == Status::Locked
                && (w.current_q_g_slpm < x[0] || w.current_q_g_slpm > x[x.len() - 1])
            {
                return Err(field_err(
                    f("current_q_g_slpm"),
                    "a locked well's gas must lie on its curve",
                ));
            }
        }
        Ok(())
    }

    /// The plant's compressor, if any.
    pub(crate) fn compressor_of(&self, plant: usize) -> Option<usize> {
        self.plants[plant].compressor
    }

    /// Well `i`'s value (weighted liquid less gas cost) at gas `q`; 0 when shut in.
    pub fn value(&self, i: usize, q: f64, on: bool) -> f64 {
        if !on {
            return 0.0;
        }
        let w = &self.wells[i];
        w.weight * w.curve.q_l(q) - self.plants[w.plant].gas_cost_per_slpm * q
    }

    /// Well `i` as the solvers see it: locked wells have no segments; open ones start at
    /// their minimum with the curve's breakpoints between their bounds. `None` when shut in.
    pub(crate) fn pieces(&self, i: usize) -> Option<Pieces> {
        let w = &self.wells[i];
        match w.status {
            Status::ShutIn => None,
            Status::Locked => Some(Pieces {
                base: w.current_q_g_slpm,
                base_value: self.value(i, w.current_q_g_slpm, true),
                segments: Vec::new(),
            }),
            Status::Open => {
                let (lo, hi) = (w.q_g_min_slpm, w.q_g_max_slpm);
                let mut at = vec![lo];
                at.extend(
                    w.curve
                        .q_g_slpm
                        .iter()
                        .copied()
                        .filter(|x| *x > lo && *x < hi),
                );
                if hi > lo {
                    at.push(hi);
                }
                let v: Vec<f64> = at.iter().map(|q| self.value(i, *q, true)).collect();
                let segments = at
                    .windows(2)
                    .zip(v.windows(2))
                    .map(|(x, y)| Segment {
                        len: x[1] - x[0],
                        slope: (y[1] - y[0]) / (x[1] - x[0]),
                    })
                    .collect();
                Some(Pieces {
                    base: lo,
                    base_value: v[0],
                    segments,
                })
            }
        }
    }

    /// The objective at gas `q` with `on` (shut-in wells off).
    pub fn objective(&self, q: &[f64], on: &[bool]) -> f64 {
        (0..self.wells.len())
            .map(|i| self.value(i, q[i], on[i]))
            .sum()
    }

    /// Gas used by each plant and each compressor at `q` [sL/min].
    pub fn gas_used(&self, q: &[f64], on: &[bool]) -> (Vec<f64>, Vec<f64>) {
        let mut plant = vec![0.0; self.plants.len()];
        let mut comp = vec![0.0; self.compressors.len()];
        for (i, w) in self.wells.iter().enumerate() {
            if on[i] {
                plant[w.plant] += q[i];
                if let Some(c) = self.compressor_of(w.plant) {
                    comp[c] += q[i];
                }
            }
        }
        (plant, comp)
    }
}

/// Relative slack allowed on a limit by the feasibility checks (round-off of sums).
pub(crate) const LIMIT_TOL: f64 = 1e-9;

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn two_well() -> Problem {
        let curve = Curve {
            q_g_slpm: vec![0.0, 1.0, 2.0, 4.0],
            q_l_lpm: vec![1.0, 3.0, 4.0, 4.5],
        };
        let well = |name: &str| Well {
            name: name.into(),
            plant: 0,
            curve: curve.clone(),
            weight: 1.0,
            q_g_min_slpm: 0.5,
            q_g_max_slpm: 4.0,
            current_q_g_slpm: 1.0,
            status: Status::Open,
            may_shut_in: false,
        };
        Problem {
            schema_version: PROBLEM_SCHEMA_VERSION,
            wells: vec![well("a"), well("b")],
            plants: vec![Plant {
                name: "p".into(),
                gas_limit_slpm: 3.0,
                gas_cost_per_slpm: 0.0,
                compressor: None,
            }],
            compressors: vec![],
        }
    }

    #[test]
    fn the_curve_interpolates_and_clamps() {
        let p = two_well();
        let c = &p.wells[0].curve;
        assert_eq!(c.q_l(-1.0), 1.0);
        assert_eq!(c.q_l(0.5), 2.0);
        assert_eq!(c.q_l(3.0), 4.25);
        assert_eq!(c.q_l(9.0), 4.5);
    }

    #[test]
    fn pieces_start_at_the_minimum_and_end_at_the_maximum() {
        let p = two_well();
        let pc = p.pieces(0).unwrap();
        assert_eq!(pc.base, 0.5);
        assert_eq!(pc.base_value, 2.0);
        let lens: Vec<f64> = pc.segments.iter().map(|s| s.len).collect();
        let slopes: Vec<f64> = pc.segments.iter().map(|s| s.slope).collect();
        assert_eq!(lens, vec![0.5, 1.0, 2.0]);
        assert_eq!(slopes, vec![2.0, 1.0, 0.25]);
    }

    #[test]
    fn a_bad_field_is_named() {
        let mut p = two_well();
        p.wells[1].curve.q_g_slpm[2] = 0.5;
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains("wells[1] (b).curve.q_g_slpm"), "{e}");
        assert!(e.contains("point 2"), "{e}");
        let mut p = two_well();
        p.wells[0].q_g_max_slpm = 5.0;
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains("wells[0] (a).q_g_max_slpm"), "{e}");
        let mut p = two_well();
        p.plants[0].compressor = Some(0);
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains("plants[0].compressor"), "{e}");
        let mut p = two_well();
        p.schema_version = 7;
        assert!(
            p.validate()
                .unwrap_err()
                .to_string()
                .contains("schema_version")
        );
        assert!(two_well().validate().is_ok());
    }
}
