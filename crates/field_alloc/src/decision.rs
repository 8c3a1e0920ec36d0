//! What the operator reads first: ranked moves, the limits that bind and what each costs.

use std::time::Instant;

use serde::Serialize;

use crate::equal_slope::{Allocation, Limit, Prepared, is_full, price_step};
use crate::problem::{Problem, ProblemError, Status};
use crate::shut_in::{self, Priced};

/// Schema version of a serialised [`Decision`].
pub const DECISION_SCHEMA_VERSION: u32 = 1;

/// Moves smaller than this are not moves [sL/min].
const MOVE_EPS_SLPM: f64 = 1e-6;

/// How the allocation was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Exact: concave curves, no well the optimiser may shut in.
    EqualSlope,
    /// Some wells may be shut in: the on/off search with its bound.
    ShutInSearch,
}

/// One well's change, as an operator reads it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Move {
    pub well: String,
    pub from_q_g_slpm: f64,
    pub to_q_g_slpm: f64,
    pub delta_q_g_slpm: f64,
    /// The curve's liquid change [L/min].
    pub expected_delta_q_l_lpm: f64,
    /// The change of the objective (weighted liquid less gas cost).
    pub expected_delta_value: f64,
    /// "more gas", "less gas", "shut in" or "open".
    pub action: &'static str,
    /// "well A-17: +0.40 sL/min, +0.12 L/min expected".
    pub text: String,
}

/// A limit the allocation sits on.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Active {
    /// "compressor_gas_limit", "plant_gas_limit", "well_q_g_max" or "well_q_g_min".
    pub kind: &'static str,
    pub name: String,
    pub limit_slpm: f64,
    /// What one more sL/min of this limit would bring (the objective's right derivative).
    pub shadow_price_per_slpm: f64,
    /// What one sL/min less would cost (its left derivative); differs from the right one
    /// where the allocation sits on a curve's breakpoint.
    pub shadow_price_down_per_slpm: f64,
}

/// One well in the answer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WellAnswer {
    pub well: String,
    pub q_g_slpm: f64,
    pub on: bool,
    pub expected_q_l_lpm: f64,
}

/// A field decision.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Decision {
    pub schema_version: u32,
    pub method: Method,
    pub objective: f64,
    /// No allocation does better (equal to `objective` where the method is exact).
    pub upper_bound: f64,
    /// The objective of the setpoints as they are now (open wells projected into their
    /// bounds).
    pub current_objective: f64,
    /// Largest first.
    pub moves: Vec<Move>,
    /// Largest shadow price first.
    pub active: Vec<Active>,
    pub wells: Vec<WellAnswer>,
    /// Gas used per plant [sL/min].
    pub plant_gas_slpm: Vec<f64>,
    /// The whole decision's time: the solve, its prices and the moves [ms].
    pub solve_ms: f64,
}

/// Solves `problem` by the method its wells need and writes the decision.
pub fn decide(problem: &Problem) -> Result<Decision, ProblemError> {
    let t0 = Instant::now();
    let shut_in_choice = problem
        .wells
        .iter()
        .any(|w| w.may_shut_in && w.status == Status::Open);
    let mut prep = Prepared::new(problem, true)?;
    let (alloc, upper_bound, method, priced) = if shut_in_choice {
        let (s, priced) = shut_in::search(&mut prep)?;
        (s.allocation, s.upper_bound, Method::ShutInSearch, priced)
    } else {
        prep.check_feasible()?;
        let take = prep.fill(None);
        let a = prep.allocation(&take);
        let (plant_price, comp_price) = shut_in::well_prices(&prep, &take, price_step(problem));
        let j = a.objective;
        let priced = Priced {
            take,
            plant_price,
            comp_price,
        };
        (a, j, Method::EqualSlope, priced)
    };
    let mut d = describe(&prep, &priced, alloc, upper_bound, method);
    d.solve_ms = t0.elapsed().as_secs_f64() * 1e3;
    Ok(d)
}

fn signed(x: f64, digits: usize) -> String {
    format!("{x:+.digits$}")
}

/// The decision of an allocation, given the pass and prices that found it: moves, prices,
/// active limits (`solve_ms` left for the caller).
fn describe(
    prep: &Prepared<'_>,
    priced: &Priced,
    a: Allocation,
    upper_bound: f64,
    method: Method,
) -> Decision {
    let p = prep.problem;
    let n = p.wells.len();
    let take = &priced.take;
    let (plant_price, comp_price) = (&priced.plant_price, &priced.comp_price);
    let d = price_step(p);
    let (plant_used, comp_used) = p.gas_used(&a.q_g_slpm, &a.on);
    let mut active = Vec::new();
    let limits = p
        .compressors
        .iter()
        .enumerate()
        .map(|(k, c)| {
            (
                "compressor_gas_limit",
                &c.name,
                c.gas_limit_slpm,
                comp_used[k],
                Limit::Compressor(k),
                comp_price[k],
            )
        })
        .chain(p.plants.iter().enumerate().map(|(k, pl)| {
            (
                "plant_gas_limit",
                &pl.name,
                pl.gas_limit_slpm,
                plant_used[k],
                Limit::Plant(k),
                plant_price[k],
            )
        }));
    for (kind, name, limit_slpm, used, limit, right) in limits {
        if is_full(used, limit_slpm) {
            active.push(Active {
                kind,
                name: name.clone(),
                limit_slpm,
                shadow_price_per_slpm: right,
                shadow_price_down_per_slpm: prep.price(take, limit, -d),
            });
        }
    }
    // A well's own bound costs the difference between its slope there and its plant's
    // price of gas (what the gas it cannot take, or must keep, is worth elsewhere).
    for (i, w) in p.wells.iter().enumerate() {
        if !a.on[i] || w.status != Status::Open || w.q_g_max_slpm <= w.q_g_min_slpm {
            continue;
        }
        let pl = w.plant;
        let price = plant_price[pl] + p.compressor_of(pl).map_or(0.0, |c| comp_price[c]);
        let q = a.q_g_slpm[i];
        let h = 1e-6 * (w.q_g_max_slpm - w.q_g_min_slpm);
        if q >= w.q_g_max_slpm - h {
            let slope = (p.value(i, q, true) - p.value(i, q - h, true)) / h;
            if slope > price {
                active.push(Active {
                    kind: "well_q_g_max",
                    name: w.name.clone(),
                    limit_slpm: w.q_g_max_slpm,
                    shadow_price_per_slpm: slope - price,
                    shadow_price_down_per_slpm: slope - price,
                });
            }
        } else if q <= w.q_g_min_slpm + h {
            let slope = (p.value(i, q + h, true) - p.value(i, q, true)) / h;
            if slope < price {
                active.push(Active {
                    kind: "well_q_g_min",
                    name: w.name.clone(),
                    limit_slpm: w.q_g_min_slpm,
                    shadow_price_per_slpm: price - slope,
                    shadow_price_down_per_slpm: price - slope,
                });
            }
        }
    }
    active.sort_by(|x, y| {
        y.shadow_price_per_slpm
            .total_cmp(&x.shadow_price_per_slpm)
            .then_with(|| x.name.cmp(&y.name))
    });

    let mut current_q = vec![0.0; n];
    let mut current_on = vec![false; n];
    let mut moves = Vec::new();
    let mut wells = Vec::with_capacity(n);
    for (i, w) in p.wells.iter().enumerate() {
        let was_on = w.status != Status::ShutIn && w.current_q_g_slpm > 0.0
            || w.status == Status::Locked
            || (w.status == Status::Open && !w.may_shut_in);
        let from = if w.status == Status::Open && was_on {
            w.current_q_g_slpm.clamp(w.q_g_min_slpm, w.q_g_max_slpm)
        } else if was_on {
            w.current_q_g_slpm
        } else {
            0.0
        };
        current_q[i] = from;
        current_on[i] = was_on;
        let to = a.q_g_slpm[i];
        let q_l_from = if was_on { w.curve.q_l(from) } else { 0.0 };
        let q_l_to = if a.on[i] { w.curve.q_l(to) } else { 0.0 };
        wells.push(WellAnswer {
            well: w.name.clone(),
            q_g_slpm: to,
            on: a.on[i],
            expected_q_l_lpm: q_l_to,
        });
        let dq = to - from;
        if dq.abs() <= MOVE_EPS_SLPM && was_on == a.on[i] {
            continue;
        }
        let action = match (was_on, a.on[i]) {
            (true, false) => "shut in",
            (false, true) => "open",
            _ if dq > 0.0 => "more gas",
            _ => "less gas",
        };
        let dl = q_l_to - q_l_from;
        let text = match action {
            "shut in" => format!(
                "well {}: shut in, frees {:.2} sL/min, {} L/min expected",
                w.name,
                from,
                signed(dl, 2)
            ),
            "open" => format!(
                "well {}: open at {:.2} sL/min, {} L/min expected",
                w.name,
                to,
                signed(dl, 2)
            ),
            _ => format!(
                "well {}: {} sL/min, {} L/min expected",
                w.name,
                signed(dq, 2),
                signed(dl, 2)
            ),
        };
        moves.push(Move {
            well: w.name.clone(),
            from_q_g_slpm: from,
            to_q_g_slpm: to,
            delta_q_g_slpm: dq,
            expected_delta_q_l_lpm: dl,
            expected_delta_value: p.value(i, to, a.on[i]) - p.value(i, from, was_on),
            action,
            text,
        });
    }
    moves.sort_by(|x, y| {
        y.expected_delta_value
            .abs()
            .total_cmp(&x.expected_delta_value.abs())
            .then_with(|| x.well.cmp(&y.well))
    });
    Decision {
        schema_version: DECISION_SCHEMA_VERSION,
        method,
        objective: a.objective,
        upper_bound,
        current_objective: p.objective(&current_q, &current_on),
        moves,
        active,
        wells,
        plant_gas_slpm: plant_used,
        solve_ms: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::{Curve, PROBLEM_SCHEMA_VERSION, Plant, Well};

    fn problem() -> Problem {
        let curve = |a: f64| {
            let x: Vec<f64> = (0..=50).map(|k| k as f64 * 0.1).collect();
            let y = x.iter().map(|q| a * (1.0 - (-q / 1.5).exp())).collect();
            Curve {
                q_g_slpm: x,
                q_l_lpm: y,
            }
        };
        let well = |name: &str, a: f64, cur: f64| Well {
            name: name.into(),
            plant: 0,
            curve: curve(a),
            weight: 1.0,
            q_g_min_slpm: 0.5,
            q_g_max_slpm: 5.0,
            current_q_g_slpm: cur,
            status: Status::Open,
            may_shut_in: false,
        };
        Problem {
            schema_version: PROBLEM_SCHEMA_VERSION,
            wells: vec![
                well("A-1", 10.0, 2.0),
                well("A-2", 4.0, 2.0),
                well("A-3", 7.0, 2.0),
            ],
            plants: vec![Plant {
                name: "alpha".into(),
                gas_limit_slpm: 6.0,
                gas_cost_per_slpm: 0.0,
                compressor: None,
            }],
            compressors: vec![],
        }
    }

    #[test]
    fn moves_are_ranked_and_the_gas_limit_has_its_price() {
        let p = problem();
        let d = decide(&p).unwrap();
        assert_eq!(d.method, Method::EqualSlope);
        assert!(d.objective > d.current_objective);
        // The best well gains gas, the poorest loses it; the larger change first.
        let first = &d.moves[0];
        assert!(first.expected_delta_value.abs() >= d.moves[1].expected_delta_value.abs());
        let a2 = d.moves.iter().find(|m| m.well == "A-2").unwrap();
        assert_eq!(a2.action, "less gas");
        assert!(a2.text.starts_with("well A-2: -"), "{}", a2.text);
        let lim = d
            .active
            .iter()
            .find(|a| a.kind == "plant_gas_limit")
            .unwrap();
        // The price is the common slope of the wells that share the gas: recompute it from
        // A-1's curve at its allocation.
        let q1 = d.wells[0].q_g_slpm;
        let slope = (p.wells[0].curve.q_l(q1 + 0.1) - p.wells[0].curve.q_l(q1)) / 0.1;
        assert!(lim.shadow_price_per_slpm > 0.0);
        assert!(
            (lim.shadow_price_per_slpm - slope).abs() < 0.05 * slope,
            "{lim:?} vs {slope}"
        );
        assert!(lim.shadow_price_down_per_slpm >= lim.shadow_price_per_slpm - 1e-9);
        // Serialises with the units in the names.
        let s = serde_json::to_string(&d).unwrap();
        assert!(s.contains("\"shadow_price_per_slpm\"") && s.contains("\"to_q_g_slpm\""));
    }

    #[test]
    fn a_locked_well_keeps_its_gas() {
        let mut p = problem();
        p.wells[1].status = Status::Locked;
        p.wells[1].current_q_g_slpm = 3.3;
        let d = decide(&p).unwrap();
        assert_eq!(d.wells[1].q_g_slpm, 3.3);
        assert!(d.moves.iter().all(|m| m.well != "A-2"));
        assert!((d.plant_gas_slpm[0] - 6.0).abs() < 1e-9);
    }
}
