//! The exact allocation for concave curves: equal slopes (the KKT conditions), found by
//! handing out the gas in order of marginal value.
//!
//! With concave piecewise-linear curves each well's gain above its minimum is a sequence of
//! segments of falling slope. The plants' and compressors' limits are nested (a plant has at
//! most one compressor), so the feasible set above the minima is a polymatroid and the greedy
//! order is optimal: sort every segment of every well by slope, take each (or what is left of
//! its plant's and compressor's gas) while its slope is positive. At the end the wells that
//! share a full limit sit at equal slopes, the limit's price; that is the equal-slope rule of
//! the gas-lift literature, exact here rather than iterated. Cost: one sort of all segments,
//! O(S log S), and one pass per shadow price.

use crate::problem::{LIMIT_TOL, Pieces, Problem, ProblemError, Status};

/// A solution: gas per well, which wells produce, and the objective.
#[derive(Debug, Clone, PartialEq)]
pub struct Allocation {
    /// Gas per well [sL/min] (0 for a well that is off).
    pub q_g_slpm: Vec<f64>,
    /// Whether each well produces (false: shut in, by the operator or the optimiser).
    pub on: Vec<bool>,
    /// Sum of weighted liquid less gas cost.
    pub objective: f64,
}

/// Which limit a shadow price belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    Plant(usize),
    Compressor(usize),
}

/// The problem prepared for repeated passes: pieces per well and the global segment order.
#[derive(Debug)]
pub(crate) struct Prepared<'a> {
    pub problem: &'a Problem,
    pub pieces: Vec<Option<Pieces>>,
    /// (well, segment) in the order the gas is handed out.
    pub order: Vec<(usize, usize)>,
    /// Which wells produce: the shut-in search ([`crate::shut_in`]) turns wells off; a
    /// well the operator shut in is never on.
    pub on: Vec<bool>,
}

impl<'a> Prepared<'a> {
    /// Pieces of every well and the order; an error if a curve is not concave, or if a well
    /// may be shut in and `shut_in_allowed` is false (a choice the greedy order cannot make
    /// alone).
    pub fn new(problem: &'a Problem, shut_in_allowed: bool) -> Result<Self, ProblemError> {
        problem.validate()?;
        let pieces: Vec<Option<Pieces>> = (0..problem.wells.len())
            .map(|i| problem.pieces(i))
            .collect();
        for (i, pc) in pieces.iter().enumerate() {
            let w = &problem.wells[i];
            if !shut_in_allowed && w.may_shut_in && w.status == Status::Open {
                return Err(ProblemError::Field {
                    field: format!("wells[{i}] ({}).may_shut_in", w.name),
                    problem: "the equal-slope method cannot choose to shut a well in; \
                              use the shut-in search"
                        .into(),
                });
            }
            let Some(pc) = pc else { continue };
            let mut at = pc.base;
            for s in pc.segments.windows(2) {
                at += s[0].len;
                if s[1].slope > s[0].slope + 1e-9 * (s[0].slope.abs() + 1.0) {
                    return Err(ProblemError::NotConcave {
                        well: w.name.clone(),
                        q_g_slpm: at,
                    });
                }
            }
        }
        let mut order: Vec<(usize, usize)> = pieces
            .iter()
            .enumerate()
            .filter_map(|(i, pc)| pc.as_ref().map(|pc| (i, pc)))
            .flat_map(|(i, pc)| {
                pc.segments
                    .iter()
                    .enumerate()
                    .filter(|(_, s)| s.slope > 0.0)
                    .map(move |(k, _)| (i, k))
            })
            .collect();
        let slope =
            |(i, k): (usize, usize)| pieces[i].as_ref().map_or(0.0, |p| p.segments[k].slope);
        // Steepest first; ties in well then segment order, so the answer is the same on every
        // machine and every run.
        order.sort_by(|a, b| slope(*b).total_cmp(&slope(*a)).then(a.cmp(b)));
        let on = pieces.iter().map(Option::is_some).collect();
        Ok(Self {
            problem,
            pieces,
            order,
            on,
        })
    }

    /// The gas each plant and compressor needs before any segment: minima and locked wells.
    pub fn base_use(&self) -> (Vec<f64>, Vec<f64>) {
        let p = self.problem;
        let mut plant = vec![0.0; p.plants.len()];
        let mut comp = vec![0.0; p.compressors.len()];
        for (i, pc) in self.pieces.iter().enumerate() {
            if let Some(pc) = pc
                && self.on[i]
            {
                let pl = p.wells[i].plant;
                plant[pl] += pc.base;
                if let Some(c) = p.compressor_of(pl) {
                    comp[c] += pc.base;
                }
            }
        }
        (plant, comp)
    }

    /// Checks that the minima fit every limit.
    pub fn check_feasible(&self) -> Result<(), ProblemError> {
        let p = self.problem;
        let (plant, comp) = self.base_use();
        for (k, need) in plant.iter().enumerate() {
            let lim = p.plants[k].gas_limit_slpm;
            if *need > lim * (1.0 + LIMIT_TOL) + LIMIT_TOL {
                return Err(ProblemError::Infeasible {
                    constraint: format!("plant {}", p.plants[k].name),
                    need_slpm: *need,
                    limit_slpm: lim,
                });
            }
        }
        for (k, need) in comp.iter().enumerate() {
            let lim = p.compressors[k].gas_limit_slpm;
            if *need > lim * (1.0 + LIMIT_TOL) + LIMIT_TOL {
                return Err(ProblemError::Infeasible {
                    constraint: format!("compressor {}", p.compressors[k].name),
                    need_slpm: *need,
                    limit_slpm: lim,
                });
            }
        }
        Ok(())
    }

    /// The gas each plant and compressor uses after the pass `take` [sL/min].
    pub fn use_of(&self, take: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let p = self.problem;
        let (mut plant, mut comp) = self.base_use();
        for (t, &(i, _)) in take.iter().zip(&self.order) {
            let pl = p.wells[i].plant;
            plant[pl] += t;
            if let Some(c) = p.compressor_of(pl) {
                comp[c] += t;
            }
        }
        (plant, comp)
    }

    /// The gas taken from each segment of `order` with the limits moved by `shift`.
    pub fn fill(&self, shift: Option<(Limit, f64)>) -> Vec<f64> {
        let p = self.problem;
        let (mut plant_used, mut comp_used) = self.base_use();
        let mut plant_cap: Vec<f64> = p.plants.iter().map(|x| x.gas_limit_slpm).collect();
        let mut comp_cap: Vec<f64> = p.compressors.iter().map(|x| x.gas_limit_slpm).collect();
        match shift {
            Some((Limit::Plant(k), d)) => plant_cap[k] += d,
            Some((Limit::Compressor(k), d)) => comp_cap[k] += d,
            None => {}
        }
        let mut take = vec![0.0; self.order.len()];
        for (t, &(i, k)) in take.iter_mut().zip(&self.order) {
            if !self.on[i] {
                continue;
            }
            let pl = p.wells[i].plant;
            let comp = p.compressor_of(pl);
            let mut room = plant_cap[pl] - plant_used[pl];
            if let Some(c) = comp {
                room = room.min(comp_cap[c] - comp_used[c]);
            }
            let len = self.pieces[i].as_ref().map_or(0.0, |pc| pc.segments[k].len);
            let x = room.min(len);
            if x <= 0.0 {
                continue;
            }
            *t = x;
            plant_used[pl] += x;
            if let Some(c) = comp {
                comp_used[c] += x;
            }
        }
        take
    }

    /// The allocation of one `fill`.
    pub fn allocation(&self, take: &[f64]) -> Allocation {
        let n = self.problem.wells.len();
        let on = self.on.clone();
        let mut q: Vec<f64> = self
            .pieces
            .iter()
            .zip(&on)
            .map(|(pc, on)| match pc {
                Some(pc) if *on => pc.base,
                _ => 0.0,
            })
            .collect();
        for (t, &(i, _)) in take.iter().zip(&self.order) {
            q[i] += t;
        }
        // The objective from the curves themselves, not from the segment sums: what the
        // operator would get, with no round-off carried from the pass.
        let objective = self.problem.objective(&q, &on);
        debug_assert_eq!(q.len(), n);
        Allocation {
            q_g_slpm: q,
            on,
            objective,
        }
    }

    /// The change of the objective per sL/min when `limit` moves by `d` (right derivative
    /// for d > 0, left for d < 0), against the pass `take` at the limits as given.
    pub fn price(&self, take: &[f64], limit: Limit, d: f64) -> f64 {
        let moved = self.fill(Some((limit, d)));
        let gain: f64 = moved
            .iter()
            .zip(take)
            .zip(&self.order)
            .map(|((a, b), &(i, k))| {
                (a - b)
                    * self.pieces[i]
                        .as_ref()
                        .map_or(0.0, |pc| pc.segments[k].slope)
            })
            .sum();
        gain / d
    }
}

/// The step by which a limit moves to take its shadow price [sL/min]: small against every
/// limit and every segment.
pub(crate) fn price_step(p: &Problem) -> f64 {
    1e-6 * p
        .plants
        .iter()
        .map(|x| x.gas_limit_slpm)
        .fold(1.0, f64::max)
}

/// Whether `used` fills `limit`, round-off allowed.
pub(crate) fn is_full(used: f64, limit: f64) -> bool {
    used >= limit - 1e-9 * limit.max(1.0)
}

/// The exact optimum of a problem whose curves are concave and whose wells the optimiser may
/// not shut in.
pub fn solve(problem: &Problem) -> Result<Allocation, ProblemError> {
    let prep = Prepared::new(problem, false)?;
    prep.check_feasible()?;
    let take = prep.fill(None);
    Ok(prep.allocation(&take))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::{Compressor, Curve, PROBLEM_SCHEMA_VERSION, Plant, Well};
    use approx::assert_relative_eq;

    fn well(name: &str, plant: usize, curve: Curve, w: f64) -> Well {
        Well {
            name: name.into(),
            plant,
            curve,
            weight: w,
            q_g_min_slpm: 0.0,
            q_g_max_slpm: 4.0,
            current_q_g_slpm: 1.0,
            status: Status::Open,
            may_shut_in: false,
        }
    }

    fn sqrt_curve(a: f64) -> Curve {
        let x: Vec<f64> = (0..=400).map(|k| k as f64 * 0.01).collect();
        let y = x.iter().map(|q| a * q.sqrt()).collect();
        Curve {
            q_g_slpm: x,
            q_l_lpm: y,
        }
    }

    fn plant(name: &str, lim: f64, compressor: Option<usize>) -> Plant {
        Plant {
            name: name.into(),
            gas_limit_slpm: lim,
            gas_cost_per_slpm: 0.0,
            compressor,
        }
    }

    #[test]
    fn two_sqrt_wells_split_as_the_slopes_say() {
        // max a1 sqrt(q1) + a2 sqrt(q2), q1 + q2 = G: q_i = G a_i^2 / (a1^2 + a2^2).
        let p = Problem {
            schema_version: PROBLEM_SCHEMA_VERSION,
            wells: vec![
                well("a", 0, sqrt_curve(1.0), 1.0),
                well("b", 0, sqrt_curve(2.0), 1.0),
            ],
            plants: vec![plant("p", 2.5, None)],
            compressors: vec![],
        };
        let a = solve(&p).unwrap();
        assert_relative_eq!(a.q_g_slpm[0], 0.5, epsilon = 0.011);
        assert_relative_eq!(a.q_g_slpm[1], 2.0, epsilon = 0.011);
        assert_relative_eq!(a.q_g_slpm.iter().sum::<f64>(), 2.5, epsilon = 1e-12);
    }

    #[test]
    fn a_compressor_binds_over_its_plants() {
        let p = Problem {
            schema_version: PROBLEM_SCHEMA_VERSION,
            wells: vec![
                well("a", 0, sqrt_curve(1.0), 1.0),
                well("b", 1, sqrt_curve(1.0), 1.0),
                well("c", 2, sqrt_curve(1.0), 1.0),
            ],
            plants: vec![
                plant("p0", 3.0, Some(0)),
                plant("p1", 3.0, Some(0)),
                plant("p2", 1.0, None),
            ],
            compressors: vec![Compressor {
                name: "k".into(),
                gas_limit_slpm: 2.0,
            }],
        };
        let prep = Prepared::new(&p, false).unwrap();
        let take = prep.fill(None);
        let a = prep.allocation(&take);
        assert_relative_eq!(a.q_g_slpm[0] + a.q_g_slpm[1], 2.0, epsilon = 1e-12);
        assert_relative_eq!(a.q_g_slpm[0], 1.0, epsilon = 0.011);
        assert_relative_eq!(a.q_g_slpm[2], 1.0, epsilon = 1e-12);
        // The compressor's price is the slope 1/(2 sqrt q) at q = 1; the plants below it
        // have room, so theirs is zero.
        let d = 1e-6;
        assert_relative_eq!(
            prep.price(&take, Limit::Compressor(0), d),
            0.5,
            epsilon = 0.01
        );
        assert_eq!(prep.price(&take, Limit::Plant(0), d), 0.0);
        assert_relative_eq!(prep.price(&take, Limit::Plant(2), d), 0.5, epsilon = 0.01);
    }

    #[test]
    fn no_gas_goes_where_it_costs_more_than_it_brings() {
        let mut p = Problem {
            schema_version: PROBLEM_SCHEMA_VERSION,
            wells: vec![well("a", 0, sqrt_curve(1.0), 1.0)],
            plants: vec![plant("p", 10.0, None)],
            compressors: vec![],
        };
        // Slope 1/(2 sqrt q) = cost 0.5 at q = 1.
        p.plants[0].gas_cost_per_slpm = 0.5;
        let a = solve(&p).unwrap();
        assert_relative_eq!(a.q_g_slpm[0], 1.0, epsilon = 0.011);
    }

    #[test]
    fn minima_over_the_limit_are_infeasible_and_say_where() {
        let mut p = Problem {
            schema_version: PROBLEM_SCHEMA_VERSION,
            wells: vec![
                well("a", 0, sqrt_curve(1.0), 1.0),
                well("b", 0, sqrt_curve(1.0), 1.0),
            ],
            plants: vec![plant("north", 1.0, None)],
            compressors: vec![],
        };
        p.wells[0].q_g_min_slpm = 0.8;
        p.wells[1].status = Status::Locked;
        p.wells[1].current_q_g_slpm = 0.5;
        let e = solve(&p).unwrap_err().to_string();
        assert!(e.contains("plant north") && e.contains("1.3000"), "{e}");
    }

    #[test]
    fn a_convex_stretch_is_refused() {
        let c = Curve {
            q_g_slpm: vec![0.0, 1.0, 2.0],
            q_l_lpm: vec![0.0, 0.1, 2.0],
        };
        let p = Problem {
            schema_version: PROBLEM_SCHEMA_VERSION,
            wells: vec![well("s", 0, c, 1.0)],
            plants: vec![plant("p", 1.0, None)],
            compressors: vec![],
        };
        let mut p = p;
        p.wells[0].q_g_max_slpm = 2.0;
        match solve(&p) {
            Err(ProblemError::NotConcave { well, q_g_slpm }) => {
                assert_eq!(well, "s");
                assert_eq!(q_g_slpm, 1.0);
            }
            other => panic!("{other:?}"),
        }
    }
}
