"""The reference solvers of a field's lift-gas allocation (issue #26 item 4): HiGHS (through
scipy's ``linprog`` and ``milp``) and scipy's SLSQP on exactly the piecewise-linear problem
that the field_alloc crate solves, for scripts/bench_field_alloc.py and the tests that hold the
crate to them.

A problem is field_alloc's ``Problem`` as a dict (its JSON): each open well's curve between
its gas bounds is a chain of segments, each a variable in [0, its length] at its slope (the
weighted liquid less the plant's gas cost, per sL/min); each plant's and compressor's gas limit
is one row. Concave curves make this LP's optimum the equal-slope solution; a well that may be
shut in adds a binary (the MILP).
"""

from __future__ import annotations

import json
import time

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, linprog, milp, minimize
from scipy.sparse import csr_array

from offline_train import _native

WELLS_PER_PLANT = 25


def field(n: int, seed: int, shut_in_share: float) -> dict:
    plants = max(1, n // WELLS_PER_PLANT)
    p = json.loads(
        _native.synthetic_field(
            n,
            plants,
            seed,
            compressor_share=0.9 if plants > 1 else 0.0,
            shut_in_share=shut_in_share,
        )
    )
    for k, w in enumerate(p["wells"]):
        if k % 10 == 9 and not w["may_shut_in"]:
            w["status"] = "locked"
    return p


def shut_in_field(n: int, seed: int) -> dict:
    """A field where shutting wells in pays: half the wells may be shut in and their liquid
    is worth little (a high water cut, 1-3 per L/min against the others' 10-30), gas costs 4
    per sL/min, and the first plant has half its gas."""
    p = field(n, seed, 0.5)
    rng = np.random.default_rng(seed)
    for w in p["wells"]:
        if w["may_shut_in"]:
            w["weight"] = float(rng.uniform(1.0, 3.0))
    for pl in p["plants"]:
        pl["gas_cost_per_slpm"] = 4.0
    p["plants"][0]["gas_limit_slpm"] *= 0.5
    return p


class Segments:
    """The problem as HiGHS sees it: each open well's segments between its bounds."""

    def __init__(self, p: dict) -> None:
        self.p = p
        self.well, self.len, self.slope = [], [], []
        self.base = np.zeros(len(p["wells"]))
        self.base_value = np.zeros(len(p["wells"]))
        for i, w in enumerate(p["wells"]):
            x = np.asarray(w["curve"]["q_g_slpm"])
            cost = p["plants"][w["plant"]].get("gas_cost_per_slpm", 0.0)

            def value(q: np.ndarray, w=w, x=x, cost=cost) -> np.ndarray:
                return w.get("weight", 1.0) * np.interp(q, x, w["curve"]["q_l_lpm"]) - cost * q

            if w.get("status", "open") == "locked":
                self.base[i] = w["current_q_g_slpm"]
                self.base_value[i] = value(self.base[i])
                continue
            lo, hi = w["q_g_min_slpm"], w["q_g_max_slpm"]
            at = np.concatenate([[lo], x[(x > lo) & (x < hi)], [hi]])
            v = value(at)
            self.base[i], self.base_value[i] = lo, v[0]
            for a in range(len(at) - 1):
                self.well.append(i)
                self.len.append(at[a + 1] - at[a])
                self.slope.append((v[a + 1] - v[a]) / (at[a + 1] - at[a]))
        self.well = np.asarray(self.well)
        self.len = np.asarray(self.len)
        self.slope = np.asarray(self.slope)

    def rows(self) -> tuple[list[str], list[list[int]], np.ndarray]:
        """Each plant's and compressor's gas row: its wells and its limit."""
        p = self.p
        names, members, limits = [], [], []
        for k, pl in enumerate(p["plants"]):
            names.append(f"plant {pl['name']}")
            members.append([i for i, w in enumerate(p["wells"]) if w["plant"] == k])
            limits.append(pl["gas_limit_slpm"])
        for c, comp in enumerate(p.get("compressors", [])):
            ks = {k for k, pl in enumerate(p["plants"]) if pl.get("compressor") == c}
            names.append(f"compressor {comp['name']}")
            members.append([i for i, w in enumerate(p["wells"]) if w["plant"] in ks])
            limits.append(comp["gas_limit_slpm"])
        return names, members, np.asarray(limits)


def highs_lp(s: Segments) -> tuple[float, dict, float]:
    names, members, limits = s.rows()
    rows, cols = [], []
    for r, m in enumerate(members):
        ms = set(m)
        for j, i in enumerate(s.well):
            if i in ms:
                rows.append(r)
                cols.append(j)
    a = csr_array((np.ones(len(rows)), (rows, cols)), shape=(len(names), len(s.well)))
    b = np.asarray([lim - s.base[m].sum() for lim, m in zip(limits, members, strict=True)], dtype=float)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        r = linprog(-s.slope, A_ub=a, b_ub=b, bounds=list(zip(0 * s.len, s.len, strict=True)), method="highs")
        best = min(best, time.perf_counter() - t)
    assert r.status == 0, r.message
    duals = dict(zip(names, -r.ineqlin.marginals, strict=True))
    return s.base_value.sum() - r.fun, duals, best * 1e3


def highs_milp(s: Segments, time_limit_s: float) -> tuple[float, float, float]:
    """MILP with a binary per optional well: objective, HiGHS's bound, time [ms]."""
    p = s.p
    n_seg, n = len(s.well), len(p["wells"])
    opt = [i for i, w in enumerate(p["wells"]) if w["may_shut_in"] and w.get("status", "open") == "open"]
    z_of = {i: n_seg + k for k, i in enumerate(opt)}
    nv = n_seg + len(opt)
    _, members, limits = s.rows()
    # Gas rows: segments plus the base gas of an optional well, which it uses only when on.
    a_rows, a_cols, a_vals, ub = [], [], [], []
    for r, m in enumerate(members):
        ms = set(m)
        fixed = 0.0
        for j, i in enumerate(s.well):
            if i in ms:
                a_rows.append(r)
                a_cols.append(j)
                a_vals.append(1.0)
        for i in m:
            if i in z_of:
                a_rows.append(r)
                a_cols.append(z_of[i])
                a_vals.append(s.base[i])
            else:
                fixed += s.base[i]
        ub.append(limits[r] - fixed)
    # A segment of an optional well may fill only when the well is on: x_js - len_js z_i <= 0.
    r0 = len(members)
    k = 0
    for j, i in enumerate(s.well):
        if i in z_of:
            a_rows += [r0 + k, r0 + k]
            a_cols += [j, z_of[i]]
            a_vals += [1.0, -s.len[j]]
            ub.append(0.0)
            k += 1
    a = csr_array((a_vals, (a_rows, a_cols)), shape=(r0 + k, nv))
    c = np.concatenate([-s.slope, [-s.base_value[i] for i in opt]])
    fixed_value = sum(s.base_value[i] for i in range(n) if i not in z_of)
    integrality = np.concatenate([np.zeros(n_seg), np.ones(len(opt))])
    t = time.perf_counter()
    r = milp(
        c,
        constraints=LinearConstraint(a, -np.inf, np.asarray(ub)),
        integrality=integrality,
        bounds=Bounds(np.zeros(nv), np.concatenate([s.len, np.ones(len(opt))])),
        options={"time_limit": time_limit_s, "mip_rel_gap": 1e-6},
    )
    ms = (time.perf_counter() - t) * 1e3
    assert r.x is not None, r.message
    bound = fixed_value - r.mip_dual_bound if r.mip_dual_bound is not None else np.nan
    return fixed_value - r.fun, bound, ms


def slsqp(p: dict, maxiter: int) -> tuple[float, float, float]:
    """SLSQP on the same curves from the present gas: objective, the most any gas limit is
    exceeded by [sL/min] (an iterate SLSQP stopped at need not be feasible), time [ms]."""
    wells = p["wells"]
    open_ = [i for i, w in enumerate(wells) if w.get("status", "open") == "open"]
    locked = [i for i in range(len(wells)) if i not in open_]
    xs = [np.asarray(wells[i]["curve"]["q_g_slpm"]) for i in open_]
    ys = [wells[i]["weight"] * np.asarray(wells[i]["curve"]["q_l_lpm"]) for i in open_]
    slopes = [np.diff(y) / np.diff(x) for x, y in zip(xs, ys, strict=True)]

    def f(u: np.ndarray) -> float:
        return -sum(np.interp(q, x, y) for q, x, y in zip(u, xs, ys, strict=True))

    def g(u: np.ndarray) -> np.ndarray:
        return -np.asarray(
            [
                s[min(max(np.searchsorted(x, q, side="right") - 1, 0), len(s) - 1)]
                for q, x, s in zip(u, xs, slopes, strict=True)
            ]
        )

    names_rows = Segments(p).rows()
    cons = []
    for m, lim in zip(names_rows[1], names_rows[2], strict=True):
        mo = np.asarray([open_.index(i) for i in m if i in open_], dtype=int)
        fixed = sum(wells[i]["current_q_g_slpm"] for i in m if i in locked)
        row = np.zeros(len(open_))
        row[mo] = 1.0
        cons.append(
            {"type": "ineq", "fun": lambda u, row=row, b=lim - fixed: b - row @ u, "jac": lambda u, row=row: -row}
        )
    lo = np.asarray([wells[i]["q_g_min_slpm"] for i in open_])
    hi = np.asarray([wells[i]["q_g_max_slpm"] for i in open_])
    x0 = np.clip([wells[i]["current_q_g_slpm"] for i in open_], lo, hi)
    t = time.perf_counter()
    r = minimize(
        f,
        x0,
        jac=g,
        method="SLSQP",
        bounds=list(zip(lo, hi, strict=True)),
        constraints=cons,
        options={"maxiter": maxiter, "ftol": 1e-10},
    )
    ms = (time.perf_counter() - t) * 1e3
    u = np.clip(r.x, lo, hi)
    value = -f(u) + sum(
        wells[i]["weight"]
        * np.interp(wells[i]["current_q_g_slpm"], wells[i]["curve"]["q_g_slpm"], wells[i]["curve"]["q_l_lpm"])
        for i in locked
    )
    viol = max((-c["fun"](u) for c in cons), default=0.0)
    return value, max(viol, 0.0), ms
