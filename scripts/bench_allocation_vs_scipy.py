"""One allocation solve: the optimiser's COBYLA (Rust, the `cobyla` crate) against scipy's
COBYLA on the same members' response curves, in the same run; prints the ratio.

    .venv/bin/python scripts/bench_allocation_vs_scipy.py [K ...]

The Rust side (`examples/allocation_timing.rs`) builds the curves from the shipped posterior,
times its solve and prints the curves; scipy then solves the same problem (piecewise-linear
curves, mean - lambda std over the members, the gas limit and the bounds) from the same two
starts, with a vectorised numpy objective.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
from scipy.optimize import minimize


def rust(k: int) -> dict:
    out = subprocess.check_output(
        [
            "cargo",
            "run",
            "-q",
            "--release",
            "--example",
            "allocation_timing",
            "--",
            str(k),
        ],
        text=True,
    )
    return json.loads(out)


def scipy_solve(d: dict) -> tuple[np.ndarray, float, float]:
    grid = np.asarray(d["grid"])
    k = d["k"]
    curves = [np.asarray(q).reshape(k, len(grid)) for q in d["q_l"]]
    w = np.asarray(d["weights"])
    lam = d["lambda"]
    lo, hi = (np.asarray(b) for b in d["bounds"])

    step = grid[1] - grid[0]

    def value(u: np.ndarray) -> float:
        j = np.zeros(k)
        for i in range(3):
            # Linear interpolation of every member's curve at u_i, all members at once.
            q = min(max(u[i], grid[0]), grid[-1])
            g = min(int((q - grid[0]) / step), len(grid) - 2)
            f = (q - grid[g]) / (grid[g + 1] - grid[g])
            c = curves[i]
            j += w[i] * (c[:, g] + f * (c[:, g + 1] - c[:, g]))
        return j.mean() - lam * j.std(ddof=1)

    cons = [{"type": "ineq", "fun": lambda u: d["gas_limit"] - u.sum()}]
    bounds = list(zip(lo, hi))
    t = time.perf_counter()
    best = None
    for x0 in (np.full(3, 2.5), np.full(3, d["gas_limit"] / 3)):
        r = minimize(
            lambda u: -value(u),
            x0,
            method="COBYLA",
            bounds=bounds,
            constraints=cons,
            options={"maxiter": 2000, "rhobeg": 0.25, "tol": 1e-4},
        )
        u = np.clip(r.x, lo, hi)
        v = value(u)
        if best is None or v > best[1]:
            best = (u, v)
    return best[0], best[1], (time.perf_counter() - t) * 1e3


def main() -> int:
    ks = [int(a) for a in sys.argv[1:]] or [100, 1000]
    print(
        f"{'K':>6} {'rust ms':>9} {'rust p99':>9} {'scipy ms':>9} {'ratio':>7}"
        f" {'rust J':>10} {'scipy J':>10}"
    )
    for k in ks:
        d = rust(k)
        times = []
        for _ in range(3):
            u, v, ms = scipy_solve(d)
            times.append(ms)
        sp = sorted(times)[1]
        print(
            f"{k:>6} {d['solve_ms_median']:>9.3f} {d['solve_ms_p99']:>9.3f} {sp:>9.2f}"
            f" {sp / d['solve_ms_median']:>6.0f}x"
            f" {d['value']:>10.3f} {v:>10.3f}   (curves {d['curves_ms']:.0f} ms; u rust"
            f" {np.round(d['u'], 3).tolist()}, scipy {np.round(u, 3).tolist()})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
