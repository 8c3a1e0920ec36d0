//! SCORING ONLY: the true optimum of the gas allocation, from the simulated plant's exact
//! steady-state model and its true valve openings. Reads the plant's parameters and ground
//! truth, which nothing that decides may read; the optimiser never calls this.
//!
//! The wells are separate given P_pump, so the objective sum_i w_i Q_l,i(Q_g,i) is separable:
//! each well's true steady Q_l is tabulated on a fine grid, and the maximum over
//! {sum Q_g <= limit, bounds} is found exactly on that grid by enumerating wells 1 and 2 and
//! giving well 3 the best grid value within the gas left (a prefix maximum). The answer is
//! the grid optimum; the continuous optimum is above it by at most
//! `sum_i w_i max|dQ_l,i/dQ_g| * step` (reported as `bound`), a few thousandths of a percent
//! at the default 0.01 sL/min step.

use std::collections::HashMap;

use plant_sim::model::{Inputs, WellModel};
use plant_sim::params::PlantParams;

use ensemble_alloc::{N_WELLS, OptimizerConfig};

/// Liquid density conversion: w_l [kg/s] to Q_l [L/min].
fn lpm(params: &PlantParams, w_l: f64) -> f64 {
    w_l / params.rho_l_kg_m3 * 60_000.0
}

/// The true steady Q_l [L/min] of `well` (0-based) at injection `q_g_slpm`.
pub fn true_q_l(
    params: &PlantParams,
    well: usize,
    q_g_slpm: f64,
    p_pump_bar: f64,
    v_o: f64,
) -> anyhow::Result<f64> {
    let mut u = Inputs::rig();
    u.q_g_slpm = [q_g_slpm; N_WELLS];
    u.p_pump_pa = p_pump_bar * 1e5;
    u.v_o = [v_o; N_WELLS];
    let m = WellModel {
        p: params,
        w: &params.wells[well],
        u: u.well(well),
    };
    let y = m.steady_state(well + 1)?;
    // y = (m_g, m_l, ...): the reservoir inflow follows from the holdups.
    Ok(lpm(params, m.algebraic(y[0], y[1]).w_l))
}

/// The true optimum at one disturbance state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrueOptimum {
    pub u: [f64; N_WELLS],
    pub objective: f64,
    /// Objective of the equal split (limit / 3 each, projected) at the same state.
    pub equal_split: f64,
    /// Upper bound of the grid's shortfall from the continuous optimum.
    pub bound: f64,
}

/// True optima, cached by the state rounded to `V_O_RES` and `P_RES`.
#[derive(Debug)]
pub struct OptimumOracle {
    params: PlantParams,
    cfg: OptimizerConfig,
    step: f64,
    grid: Vec<f64>,
    /// (well, v_o key, p key) -> Q_l on the grid.
    curves: HashMap<(usize, i64, i64), Vec<f64>>,
    optima: HashMap<[i64; 4], TrueOptimum>,
}

/// Valve opening resolution of the cache [1]: 1e-3 of opening moves Q_l by about 0.01 L/min.
const V_O_RES: f64 = 1e-3;
/// Pump pressure resolution of the cache [bar].
const P_RES: f64 = 1e-3;

impl OptimumOracle {
    /// An oracle for `params` under `cfg`'s weights, limit and bounds, on a grid of `step`.
    pub fn new(params: PlantParams, cfg: OptimizerConfig, step: f64) -> Self {
        let (lo, hi) = cfg.span();
        let n = ((hi - lo) / step).round() as usize + 1;
        let grid = (0..n).map(|g| lo + g as f64 * step).collect();
        Self {
            params,
            cfg,
            step,
            grid,
            curves: HashMap::new(),
            optima: HashMap::new(),
        }
    }

    fn curve(&mut self, well: usize, v_o: f64, p_pump_bar: f64) -> anyhow::Result<&[f64]> {
        let key = (
            well,
            (v_o / V_O_RES).round() as i64,
            (p_pump_bar / P_RES).round() as i64,
        );
        if !self.curves.contains_key(&key) {
            let (v, p) = (key.1 as f64 * V_O_RES, key.2 as f64 * P_RES);
            let c = self
                .grid
                .iter()
                .map(|&q| true_q_l(&self.params, well, q, p, v))
                .collect::<anyhow::Result<Vec<_>>>()?;
            self.curves.insert(key, c);
        }
        Ok(&self.curves[&key])
    }

    /// The true objective of allocation `u` at openings `v_o` (steady state).
    pub fn objective(
        &mut self,
        u: &[f64; N_WELLS],
        v_o: &[f64; N_WELLS],
        p_pump_bar: f64,
    ) -> anyhow::Result<f64> {
        let mut j = 0.0;
        for i in 0..N_WELLS {
            j += self.cfg.weights[i] * true_q_l(&self.params, i, u[i], p_pump_bar, v_o[i])?;
        }
        Ok(j)
    }

    /// The true optimum at openings `v_o` and pump pressure `p_pump_bar`.
    pub fn optimum(
        &mut self,
        v_o: &[f64; N_WELLS],
        p_pump_bar: f64,
    ) -> anyhow::Result<TrueOptimum> {
        let key = [
            (v_o[0] / V_O_RES).round() as i64,
            (v_o[1] / V_O_RES).round() as i64,
            (v_o[2] / V_O_RES).round() as i64,
            (p_pump_bar / P_RES).round() as i64,
        ];
        if let Some(o) = self.optima.get(&key) {
            return Ok(*o);
        }
        let w = self.cfg.weights;
        let c: Vec<Vec<f64>> = (0..N_WELLS)
            .map(|i| self.curve(i, v_o[i], p_pump_bar).map(<[f64]>::to_vec))
            .collect::<anyhow::Result<_>>()?;
        let g = &self.grid;
        let (lo, hi) = (self.cfg.q_g_min_slpm, self.cfg.q_g_max_slpm);
        let inside = |i: usize, q: f64| q >= lo[i] - 1e-9 && q <= hi[i] + 1e-9;
        // Well 3: best value and its index among grid points up to index n (prefix max).
        let mut best3: Vec<Option<(f64, usize)>> = Vec::with_capacity(g.len());
        let mut run: Option<(f64, usize)> = None;
        for (k, &q) in g.iter().enumerate() {
            if inside(2, q) {
                let v = w[2] * c[2][k];
                if run.is_none_or(|(b, _)| v > b) {
                    run = Some((v, k));
                }
            }
            best3.push(run);
        }
        let limit = self.cfg.gas_limit_slpm;
        let mut best: Option<(f64, [usize; 3])> = None;
        for (a, &q1) in g.iter().enumerate() {
            if !inside(0, q1) {
                continue;
            }
            for (b, &q2) in g.iter().enumerate() {
                if !inside(1, q2) {
                    continue;
                }
                let left = limit - q1 - q2;
                if left < g[0] - 1e-9 {
                    break;
                }
                // Largest grid index with q3 <= left.
                let k = (((left - g[0]) / self.step + 1e-9).floor() as usize).min(g.len() - 1);
                if let Some((v3, k3)) = best3[k] {
                    let v = w[0] * c[0][a] + w[1] * c[1][b] + v3;
                    if best.is_none_or(|(bv, _)| v > bv) {
                        best = Some((v, [a, b, k3]));
                    }
                }
            }
        }
        let (objective, idx) =
            best.ok_or_else(|| anyhow::anyhow!("no feasible allocation on the grid"))?;
        let u = [g[idx[0]], g[idx[1]], g[idx[2]]];
        let slope: f64 = (0..N_WELLS)
            .map(|i| {
                let s = c[i]
                    .windows(2)
                    .map(|p| (p[1] - p[0]).abs() / self.step)
                    .fold(0.0, f64::max);
                w[i].abs() * s
            })
            .sum();
        let eq = self.cfg.project(&[limit / N_WELLS as f64; N_WELLS]);
        let equal_split = self.objective(&eq, v_o, p_pump_bar)?;
        let o = TrueOptimum {
            u,
            objective,
            equal_split,
            bound: slope * self.step,
        };
        self.optima.insert(key, o);
        Ok(o)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_steady_state_is_reproduced() {
        // PLANT_MODEL.md: well 1 at the rig point (Q_g 2.5, P_pump 1.298, v_o 0.8): 7.81 L/min.
        let p = PlantParams::default();
        let q = true_q_l(&p, 0, 2.5, 1.298, 0.8).unwrap();
        assert!((q - 7.81).abs() < 0.01, "{q}");
    }

    #[test]
    fn the_grid_optimum_beats_every_other_grid_point_and_the_equal_split() {
        let cfg = OptimizerConfig::default();
        let mut o = OptimumOracle::new(PlantParams::default(), cfg.clone(), 0.05);
        let v_o = [0.8, 0.4, 0.6];
        let best = o.optimum(&v_o, 1.4).unwrap();
        assert!(cfg.feasible(&best.u), "{:?}", best.u);
        assert!(best.objective > best.equal_split, "{best:?}");
        for u in [
            [2.5, 2.5, 2.5],
            [1.0, 1.0, 5.5],
            [3.0, 1.0, 3.5],
            [1.5, 1.0, 5.0],
        ] {
            let j = o.objective(&u, &v_o, 1.4).unwrap();
            assert!(j <= best.objective + best.bound, "{u:?}: {j} > {best:?}");
        }
    }
}

#[cfg(test)]
mod shipped {
    use super::*;
    use ensemble_alloc::{Curves, OptimizerConfig};
    use twin_core::Posterior;

    /// Measured outputs near the rig's operating point, where the members' free runs start.
    fn rig_start() -> Vec<(String, f64)> {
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
    fn the_shipped_posterior_gives_curves_over_the_whole_model_range_close_to_the_plant() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/models/default.safetensors");
        let post = Posterior::<f64>::from_file(path).unwrap();
        let cfg = OptimizerConfig::default().narrowed();
        let start = rig_start();
        let c = Curves::build(&post, &cfg, 1.4, &start, &[2.5; 3]).unwrap();
        assert_eq!(c.members, post.k);
        assert!(c.settled_share > 0.99, "{}", c.settled_share);
        for r in c.range {
            assert_eq!(r, (1.0, 5.0));
        }
        // The plant's exact steady state (which the optimiser never reads): the members'
        // mean within 0.3 L/min of it at the scenario point.
        let params = plant_sim::PlantParams::default();
        let v_o = [0.8, 0.4, 0.6];
        for (w, v) in v_o.iter().enumerate() {
            for q in [1.0, 2.5, 4.0, 5.0] {
                let mean = (0..c.members).map(|m| c.q_l(w, m, q)).sum::<f64>() / c.members as f64;
                let plant = true_q_l(&params, w, q, 1.4, *v).unwrap();
                assert!(
                    (mean - plant).abs() < 0.3,
                    "well {} at {q}: {mean} vs {plant}",
                    w + 1
                );
            }
        }
    }

    #[test]
    fn a_steady_reference_centres_the_members_and_keeps_their_spread() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/models/default.safetensors");
        let mut post = Posterior::<f64>::from_file(path).unwrap();
        let cfg = OptimizerConfig::default().narrowed();
        let start = rig_start();
        let own = Curves::build(&post, &cfg, 1.4, &start, &[2.5; 3]).unwrap();
        // Well 2's reference: the plant model's steady state at 1.35 and 1.45 bar.
        let params = plant_sim::PlantParams::default();
        let qs: Vec<f64> = (0..=8).map(|j| 1.0 + 0.5 * j as f64).collect();
        let values = [1.35, 1.45]
            .iter()
            .map(|&p| {
                qs.iter()
                    .map(|&q| true_q_l(&params, 1, q, p, 0.4).unwrap())
                    .collect()
            })
            .collect();
        post.spec.steady_reference = vec![twin_core::SteadyReference {
            target: "well2.q_l_lpm".into(),
            p_pump_bar: vec![1.35, 1.45],
            q_g_slpm: qs,
            values,
            source: "test".into(),
        }];
        post.spec.validate().unwrap();
        let c = Curves::build(&post, &cfg, 1.4, &start, &[2.5; 3]).unwrap();
        assert_eq!(c.referenced[0], None);
        assert_eq!(c.referenced[2], None);
        assert!(c.referenced[1].unwrap() > 0.0, "{:?}", c.referenced);
        let mean = |c: &Curves, q: f64| {
            (0..c.members).map(|m| c.q_l(1, m, q)).sum::<f64>() / c.members as f64
        };
        for q in [1.0, 2.0, 3.5, 5.0] {
            let r = post.spec.steady_reference[0].at(1.4, q, 0.0).unwrap();
            assert!(
                (mean(&c, q) - r).abs() < 1e-9,
                "at {q}: {} vs {r}",
                mean(&c, q)
            );
            // Every member moved by the same amount: the spread is the members' own.
            let d0 = c.q_l(1, 0, q) - own.q_l(1, 0, q);
            for m in 1..c.members {
                assert!((c.q_l(1, m, q) - own.q_l(1, m, q) - d0).abs() < 1e-9);
            }
            // The other wells are untouched.
            assert_eq!(c.q_l(0, 3, q), own.q_l(0, 3, q));
        }
        // Outside the reference's pressures it does not apply; nor when switched off.
        let far = Curves::build(&post, &cfg, 1.6, &start, &[2.5; 3]).unwrap();
        assert_eq!(far.referenced, [None; 3]);
        let off = OptimizerConfig {
            steady_reference: false,
            ..cfg.clone()
        };
        let c = Curves::build(&post, &off, 1.4, &start, &[2.5; 3]).unwrap();
        assert_eq!(c.referenced, [None; 3]);
        assert_eq!(c.q_l(1, 2, 3.0), own.q_l(1, 2, 3.0));
    }
}
