"""Field-scale lift-gas allocation: the field_alloc crate (Rust, through offline_train's
bridge) against HiGHS (scipy's `linprog`/`milp`) and scipy's SLSQP on the same problems at
N = 3, 50 and 1,000 wells, in one run; prints the ratios.

    .venv/bin/python scripts/bench_field_alloc.py [--wells 3 50 1000] [--repeats 200]

The problems are field_alloc's synthetic fields (seeded, concave curves tabulated every
0.25 sL/min, 2.5 sL/min of gas per well per plant, 25 wells per plant), with every tenth
well locked at its present gas and pairs of plants on one compressor at 90 % of their two
limits. On the same piecewise-linear curves:

- "exact" rows: no well may be shut in. HiGHS solves the incremental-segment LP (one
  variable per curve segment, each plant's and compressor's gas limit a row); field_alloc's
  equal-slope solution must reach its objective, and its shadow prices must bracket
  HiGHS's duals. SLSQP solves the same curves as a nonlinear program from the present gas.
- "shut-in" rows: half the wells may be shut in and their liquid is worth little (1-3 per
  L/min), gas costs 4 per sL/min, the first plant has half its gas (field_reference's
  shut_in_field). HiGHS solves the MILP (one binary per optional well); field_alloc's on/off
  search reports its objective, its Lagrangian bound, and its gap to the MILP's optimum.

Timings: field_alloc's `solve_ms` (its own clock around the whole decision: the solve, the
shadow prices and the moves) over `--repeats` calls,
median and p99 (a tenth as many calls in the shut-in rows), and the median wall time of the
whole call with JSON in and out; HiGHS and SLSQP are timed around their solver call only
(the model is built beforehand): the LP best of three, the MILP and SLSQP once (SLSQP stops
at 100 iterations at 1,000 wells, about 45 s; "SLSQP over" is how far its last iterate
exceeds a gas limit [sL/min]).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from offline_train import _native
from offline_train.field_reference import (
    Segments,
    field,
    highs_lp,
    highs_milp,
    shut_in_field,
    slsqp,
)
from tqdm import tqdm


def rust(p: dict, repeats: int) -> tuple[dict, np.ndarray, np.ndarray]:
    text = json.dumps(p)
    solve, wall = [], []
    d = None
    for _ in tqdm(range(repeats), desc=f"field_alloc N={len(p['wells'])}", leave=False):
        t = time.perf_counter()
        d = json.loads(_native.allocate_field(text))
        wall.append((time.perf_counter() - t) * 1e3)
        solve.append(d["solve_ms"])
    return d, np.asarray(solve), np.asarray(wall)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wells", type=int, nargs="+", default=[3, 50, 1000])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--milp-time-limit-s", type=float, default=120.0)
    ap.add_argument(
        "--cases", nargs="+", choices=["exact", "shut-in"], default=["exact", "shut-in"]
    )
    args = ap.parse_args()

    if "exact" in args.cases:
        exact(args)
    if "shut-in" in args.cases:
        shut_in(args)


def exact(args: argparse.Namespace) -> None:
    print("exact (no well may be shut in; every 10th well locked):")
    print(
        f"{'N':>5} {'field_alloc obj':>16} {'HiGHS LP obj':>14} {'rel diff':>9} "
        f"{'price in bracket':>16} {'SLSQP gap %':>11} {'SLSQP over':>10} | {'fa med ms':>9} {'fa p99':>8} "
        f"{'fa call':>8} {'HiGHS ms':>9} {'SLSQP ms':>9} {'HiGHS/fa':>8} "
        f"{'SLSQP/fa':>8}"
    )
    for n in args.wells:
        p = field(n, args.seed, 0.0)
        d, solve, wall = rust(p, args.repeats)
        s = Segments(p)
        j_lp, duals, t_lp = highs_lp(s)
        prices = {
            f"{'plant' if a['kind'] == 'plant_gas_limit' else 'compressor'} "
            f"{a['name']}": a
            for a in d["active"]
            if a["kind"].endswith("gas_limit")
        }
        ok = 0
        for name, y in duals.items():
            a = prices.get(name)
            lo, hi = (
                (a["shadow_price_per_slpm"], a["shadow_price_down_per_slpm"])
                if a
                else (0.0, 0.0)
            )
            ok += lo - 1e-6 <= y <= hi + 1e-6
        j_sq, viol, t_sq = slsqp(p, maxiter=200 if n <= 50 else 100)
        med = float(np.median(solve))
        print(
            f"{n:>5} {d['objective']:>16.6f} {j_lp:>14.6f} "
            f"{abs(d['objective'] - j_lp) / abs(j_lp):>9.1e} {ok:>7}/{len(duals):<8} "
            f"{100 * (d['objective'] - j_sq) / abs(d['objective']):>11.3f} {viol:>10.1e} | "
            f"{med:>9.3f} {np.percentile(solve, 99):>8.3f} {np.median(wall):>8.3f} "
            f"{t_lp:>9.2f} {t_sq:>9.1f} {t_lp / med:>8.1f} {t_sq / med:>8.0f}"
        )


def shut_in(args: argparse.Namespace) -> None:
    print(
        "\nshut-in (half the wells may be shut in, their liquid worth 1-3, gas costs 4):"
    )
    print(
        f"{'N':>5} {'search obj':>14} {'search bound':>13} {'MILP obj':>14} "
        f"{'MILP bound':>14} {'gap to MILP %':>13} | {'fa med ms':>9} {'fa p99':>8} "
        f"{'MILP ms':>9} {'MILP/fa':>8}"
    )
    for n in args.wells:
        p = shut_in_field(n, args.seed)
        d, solve, _ = rust(p, max(10, args.repeats // 10))
        j_m, b_m, t_m = highs_milp(Segments(p), args.milp_time_limit_s)
        med = float(np.median(solve))
        print(
            f"{n:>5} {d['objective']:>14.6f} {d['upper_bound']:>13.6f} {j_m:>14.6f} "
            f"{b_m:>14.6f} {100 * (j_m - d['objective']) / abs(j_m):>13.4f} | "
            f"{med:>9.3f} {np.percentile(solve, 99):>8.3f} {t_m:>9.1f} "
            f"{t_m / med:>8.1f}"
        )


if __name__ == "__main__":
    main()
