//! Which wells to shut in: a search over on/off with the exact equal-slope allocation inside,
//! and a Lagrangian bound that says how far from the optimum the answer can be.
//!
//! With the choice to shut a well in, the problem is a knapsack with concave items (NP-hard
//! as such: a well whose minimum gas is its maximum is a knapsack item). The search starts
//! with every well producing (and again with every optional well shut in), estimates each
//! flip's gain from the limits' prices (a well's value less the gas it frees at its plant's
//! price, or the reverse), and re-solves exactly: first all the flips that look good at
//! once (then half of them, and so on), then the best-looking ones one by one, keeping a
//! change only if the objective rises. The answer is a local optimum of one flip. Any prices give an upper bound (weak duality): the sum over
//! wells of their best value less priced gas, on or off, plus the priced limits. The gap
//! between the two is reported; the benchmark (scripts/bench_field_alloc.py) measures it
//! against HiGHS's branch and bound on the same problems.

use crate::equal_slope::{Allocation, Limit, Prepared, is_full, price_step};
use crate::problem::{Problem, ProblemError, Status};

/// Flips re-solved exactly per round before the search stops.
const CANDIDATES_PER_ROUND: usize = 12;

/// A shut-in search's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Searched {
    pub allocation: Allocation,
    /// No allocation does better than this (weak duality at the final prices).
    pub upper_bound: f64,
    /// Flips kept.
    pub flips: usize,
    /// Allocations solved.
    pub solves: usize,
}

/// Each well's price of gas: its plant's right-derivative price plus its compressor's. A
/// limit with gas to spare costs nothing, so only the full ones take a pass each (the
/// search asks for prices every round).
pub(crate) fn well_prices(prep: &Prepared<'_>, take: &[f64], d: f64) -> (Vec<f64>, Vec<f64>) {
    let p = prep.problem;
    let (plant_used, comp_used) = prep.use_of(take);
    let price = |used: f64, lim: f64, limit: Limit| {
        if is_full(used, lim) {
            prep.price(take, limit, d).max(0.0)
        } else {
            0.0
        }
    };
    let plant = (0..p.plants.len())
        .map(|k| price(plant_used[k], p.plants[k].gas_limit_slpm, Limit::Plant(k)))
        .collect();
    let comp = (0..p.compressors.len())
        .map(|k| {
            price(
                comp_used[k],
                p.compressors[k].gas_limit_slpm,
                Limit::Compressor(k),
            )
        })
        .collect();
    (plant, comp)
}

fn price_of(p: &Problem, plant: &[f64], comp: &[f64], i: usize) -> f64 {
    let pl = p.wells[i].plant;
    plant[pl] + p.compressor_of(pl).map_or(0.0, |c| comp[c])
}

/// The best of `v(q) - price q` over well `i`'s gas range (at a breakpoint: the curve is
/// linear between them), and the gas there.
fn best_priced(prep: &Prepared<'_>, i: usize, price: f64) -> (f64, f64) {
    let Some(pc) = &prep.pieces[i] else {
        return (0.0, 0.0);
    };
    let mut q = pc.base;
    let mut v = pc.base_value;
    let mut best = (v - price * q, q);
    for s in &pc.segments {
        q += s.len;
        v += s.slope * s.len;
        if v - price * q > best.0 {
            best = (v - price * q, q);
        }
    }
    best
}

/// The Lagrangian bound at the given prices.
fn bound(prep: &Prepared<'_>, plant: &[f64], comp: &[f64]) -> f64 {
    let p = prep.problem;
    let limits: f64 = plant
        .iter()
        .zip(&p.plants)
        .map(|(l, pl)| l * pl.gas_limit_slpm)
        .chain(
            comp.iter()
                .zip(&p.compressors)
                .map(|(m, c)| m * c.gas_limit_slpm),
        )
        .sum();
    let wells: f64 = (0..p.wells.len())
        .map(|i| {
            let w = &p.wells[i];
            let price = price_of(p, plant, comp, i);
            match w.status {
                Status::ShutIn => 0.0,
                Status::Locked => p.value(i, w.current_q_g_slpm, true) - price * w.current_q_g_slpm,
                Status::Open => {
                    let on = best_priced(prep, i, price).0;
                    if w.may_shut_in { on.max(0.0) } else { on }
                }
            }
        })
        .sum();
    limits + wells
}

/// Flips the wells of `set` and re-solves: the allocation and its fill if it gains on
/// `objective` (by more than round-off, or the search could cycle); otherwise the flips are
/// undone.
fn flip_if_better(
    prep: &mut Prepared<'_>,
    set: &[(f64, usize)],
    objective: f64,
) -> Option<(Allocation, Vec<f64>)> {
    for &(_, i) in set {
        prep.on[i] = !prep.on[i];
    }
    if prep.check_feasible().is_ok() {
        let t = prep.fill(None);
        let a = prep.allocation(&t);
        if a.objective > objective + 1e-12 * objective.abs().max(1.0) {
            return Some((a, t));
        }
    }
    for &(_, i) in set {
        prep.on[i] = !prep.on[i];
    }
    None
}

/// One search from the on/off pattern in `prep.on`: flips kept until none of the
/// best-looking ones gains. Returns the allocation, its fill, the flips kept and the solves.
fn climb(
    prep: &mut Prepared<'_>,
    can_flip: &[usize],
    d: f64,
) -> (Allocation, Vec<f64>, usize, usize) {
    let p = prep.problem;
    let mut take = prep.fill(None);
    let mut best = prep.allocation(&take);
    let (mut flips, mut solves) = (0, 1);
    loop {
        let (plant, comp) = well_prices(prep, &take, d);
        let mut est: Vec<(f64, usize)> = can_flip
            .iter()
            .map(|&i| {
                let price = price_of(p, &plant, &comp, i);
                let gain = if prep.on[i] {
                    let q = best.q_g_slpm[i];
                    price * q - p.value(i, q, true)
                } else {
                    best_priced(prep, i, price).0
                };
                (gain, i)
            })
            .collect();
        // The estimates are first-order: a flip that looks slightly bad may still gain, so
        // the best few are tried whatever their sign.
        est.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        // Many flips that each look good (from every optional well shut in, most of them
        // are) are tried together first, then half as many, so that a field of a thousand
        // wells does not climb one flip per round; a batch is kept only if it gains.
        let positive = est.iter().take_while(|e| e.0 > 0.0).count();
        let mut tries: Vec<&[(f64, usize)]> =
            std::iter::successors(Some(positive), |b| Some(b / 2))
                .take_while(|b| *b > 1)
                .map(|b| &est[..b])
                .collect();
        // Then the best few one by one.
        tries.extend(est.chunks(1).take(CANDIDATES_PER_ROUND));
        let mut kept = false;
        for set in tries {
            solves += 1;
            if let Some((a, t)) = flip_if_better(prep, set, best.objective) {
                (best, take) = (a, t);
                flips += set.len();
                kept = true;
                break;
            }
        }
        if !kept {
            return (best, take, flips, solves);
        }
    }
}

/// The final pass of a solve and the prices of gas it leaves (each plant's and compressor's
/// right derivative), for the decision's moves and shadow prices.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Priced {
    pub take: Vec<f64>,
    pub plant_price: Vec<f64>,
    pub comp_price: Vec<f64>,
}

/// The search: from every well producing (after shutting in what the minima force), and
/// from every optional well shut in; the better answer is kept.
pub fn solve(problem: &Problem) -> Result<Searched, ProblemError> {
    let mut prep = Prepared::new(problem, true)?;
    search(&mut prep).map(|(s, _)| s)
}

/// [`solve`] on a prepared problem; leaves `prep.on` at the answer's wells and returns its
/// pass and prices too.
pub(crate) fn search(prep: &mut Prepared<'_>) -> Result<(Searched, Priced), ProblemError> {
    let p = prep.problem;
    let can_flip: Vec<usize> = (0..p.wells.len())
        .filter(|i| p.wells[*i].may_shut_in && p.wells[*i].status == Status::Open)
        .collect();
    // Minima that do not fit: shut in the wells that bring least per sL/min at their minimum
    // until they do (or nothing is left to shut in).
    let mut by_density = can_flip.clone();
    let density = |i: usize| {
        let lo = p.wells[i].q_g_min_slpm;
        p.value(i, lo, true) / lo.max(1e-12)
    };
    by_density.sort_by(|a, b| density(*a).total_cmp(&density(*b)).then(a.cmp(b)));
    let mut next_off = by_density.into_iter();
    while let Err(e) = prep.check_feasible() {
        match next_off.next() {
            Some(i) if p.wells[i].q_g_min_slpm > 0.0 => prep.on[i] = false,
            Some(_) => {}
            None => return Err(e),
        }
    }
    let d = price_step(p);
    let (mut best, mut take, mut flips, mut solves) = climb(prep, &can_flip, d);
    let mut best_on = prep.on.clone();
    for &i in &can_flip {
        prep.on[i] = false;
    }
    if prep.check_feasible().is_ok() {
        let (a, t, f, s) = climb(prep, &can_flip, d);
        solves += s;
        if a.objective > best.objective {
            (best, take, flips) = (a, t, f);
            best_on.clone_from(&prep.on);
        }
    }
    prep.on = best_on;
    let (plant_price, comp_price) = well_prices(prep, &take, d);
    let upper_bound = bound(prep, &plant_price, &comp_price).max(best.objective);
    Ok((
        Searched {
            allocation: best,
            upper_bound,
            flips,
            solves,
        },
        Priced {
            take,
            plant_price,
            comp_price,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::{Curve, PROBLEM_SCHEMA_VERSION, Plant, Well};

    fn well(name: &str, lo: f64, a: f64) -> Well {
        let x: Vec<f64> = (0..=40).map(|k| k as f64 * 0.1).collect();
        let y = x.iter().map(|q| a * (1.0 - (-q).exp())).collect();
        Well {
            name: name.into(),
            plant: 0,
            curve: Curve {
                q_g_slpm: x,
                q_l_lpm: y,
            },
            weight: 1.0,
            q_g_min_slpm: lo,
            q_g_max_slpm: 4.0,
            current_q_g_slpm: lo,
            status: Status::Open,
            may_shut_in: true,
        }
    }

    fn problem(wells: Vec<Well>, lim: f64) -> Problem {
        Problem {
            schema_version: PROBLEM_SCHEMA_VERSION,
            wells,
            plants: vec![Plant {
                name: "p".into(),
                gas_limit_slpm: lim,
                gas_cost_per_slpm: 0.0,
                compressor: None,
            }],
            compressors: vec![],
        }
    }

    /// Every on/off pattern solved exactly: the optimum the search is checked against.
    fn brute_force(p: &Problem) -> f64 {
        let n = p.wells.len();
        let mut best = f64::NEG_INFINITY;
        for mask in 0..(1u32 << n) {
            let mut prep = Prepared::new(p, true).unwrap();
            for i in 0..n {
                prep.on[i] = mask & (1 << i) != 0;
            }
            if prep.check_feasible().is_ok() {
                let t = prep.fill(None);
                best = best.max(prep.allocation(&t).objective);
            }
        }
        best
    }

    #[test]
    fn a_poor_well_with_a_high_minimum_is_shut_in() {
        // Two good wells and one that needs 2 sL/min to produce little: with 4 sL/min in all,
        // the gas is worth more in the good wells.
        let p = problem(
            vec![
                well("good1", 0.2, 3.0),
                well("good2", 0.2, 3.0),
                well("poor", 2.0, 0.6),
            ],
            4.0,
        );
        let s = solve(&p).unwrap();
        assert!(!s.allocation.on[2], "{s:?}");
        let opt = brute_force(&p);
        assert!(
            (s.allocation.objective - opt).abs() < 1e-9,
            "{} vs {opt}",
            s.allocation.objective
        );
        assert!(s.upper_bound >= opt - 1e-9);
    }

    #[test]
    fn the_search_finds_the_optimum_of_small_fields_and_bounds_it() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut worst_gap: f64 = 0.0;
        let mut misses = 0;
        for _ in 0..40 {
            let wells: Vec<Well> = (0..6)
                .map(|k| {
                    well(
                        &format!("w{k}"),
                        rng.random_range(0.1..2.0),
                        rng.random_range(0.5..4.0),
                    )
                })
                .collect();
            let p = problem(wells, rng.random_range(2.0..8.0));
            let Ok(s) = solve(&p) else { continue };
            let opt = brute_force(&p);
            assert!(s.allocation.objective <= opt + 1e-9);
            assert!(
                s.upper_bound >= opt - 1e-9,
                "bound {} below optimum {opt}",
                s.upper_bound
            );
            if s.allocation.objective < opt - 1e-9 {
                misses += 1;
            }
            worst_gap = worst_gap.max((opt - s.allocation.objective) / opt);
        }
        // A local optimum of one flip from two starts: it may miss, rarely and by little (none
        // of these 40 today).
        assert!(misses <= 2, "{misses} of 40 missed the optimum");
        assert!(worst_gap < 0.02, "worst shortfall {worst_gap}");
    }
}
