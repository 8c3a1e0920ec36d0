#!/usr/bin/env python3
"""Independent scipy reference for crates/plant_sim.

The rig model of ../shared/PLANT_MODEL.md, written again from the equations (not from the
Rust code) as a plain 2-state ODE per well with the algebraic chain solved explicitly, and
integrated with scipy's Radau at a tight tolerance. The guarded square root is the same
function as plant_sim's (`model::guarded_sqrt`), so both sides solve the same equations.

    python scripts/plant_reference.py            # regenerate the golden file
    python scripts/plant_reference.py --out F    # write elsewhere

Golden file: crates/plant_sim/tests/data/reference_trajectory.csv, one row per 1 s sample:
the inputs applied over [t_k, t_k+1) and the state at t_k (Q_l and P_rh as the left limit,
with the inputs of the interval that ended at t_k), per docs/CONTRACTS.md.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "crates/plant_sim/tests/data/reference_trajectory.csv"


@dataclass(frozen=True)
class Params:
    """PlantParams::default() of plant_sim (SI units)."""

    r: float = 8.314
    m_gas: float = 0.029
    rho_l: float = 996.57
    mu: float = 8.53e-4
    temp: float = 296.0
    p_atm: float = 1.01e5
    g: float = 9.81
    l_w: float = 1.8
    l_r: float = 2.2
    h_r: float = 2.2
    d: float = 0.02
    pi_friction: float = 3.14
    sqrt_guard: float = 1.0
    valve_closing: float = 100.0
    # The source stores 1/(theta^2 1e9) and 1/(theta^2 1e8).
    theta_res: tuple[float, float, float] = tuple(
        1 / math.sqrt(x * 1e9) for x in (0.415347, 0.162722, 0.264356)
    )
    theta_top: tuple[float, float, float] = tuple(
        1 / math.sqrt(x * 1e8) for x in (0.630337, 0.671189, 0.721516)
    )

    @property
    def volume(self) -> float:
        return math.pi * self.d**2 / 4 * (self.l_w + self.l_r)


P = Params()


def regularized_root(x: float, e: float) -> float:
    """q with q*sqrt(q^2+e^2) = x."""
    e2 = e * e
    return x * math.sqrt(2.0 / (e2 + math.sqrt(e2 * e2 + 4 * x * x)))


def smooth_max0(q: float, d: float) -> float:
    if q >= d:
        return q
    if q <= -d:
        return 0.0
    return (q + d) ** 2 / (4 * d)


def gsqrt(x: float) -> float:
    return smooth_max0(regularized_root(x, P.sqrt_guard), P.valve_closing)


def riser_drop(rho_mix: float, w_l: float) -> float:
    length = P.l_w + P.l_r
    return rho_mix * P.g * P.h_r + 128 * P.mu * length * w_l / (
        P.pi_friction * P.d**4 * rho_mix
    )


def chain(
    i: int, m_g: float, m_l: float, q_g: float, p_pump: float, v_o: float
) -> dict[str, float]:
    """The algebraic variables of well i from the holdups."""
    v = P.volume
    rho_g = m_g / (v - m_l / P.rho_l)
    p_bi = rho_g * P.r * P.temp / P.m_gas
    rho_mix = (m_g + m_l) / v
    w_l = v_o * P.theta_res[i] * gsqrt(P.rho_l * (p_pump - p_bi))
    p_rh = p_bi - riser_drop(rho_mix, w_l)
    w_tot = P.theta_top[i] * gsqrt(rho_mix * (p_rh - P.p_atm))
    w_lout = m_l / (m_g + m_l) * w_tot
    w_gin = q_g * rho_g / 60000.0
    return {
        "p_bi": p_bi,
        "w_l": w_l,
        "p_rh": p_rh,
        "w_gin": w_gin,
        "w_gout": w_tot - w_lout,
        "w_lout": w_lout,
    }


def rhs(i: int, u: tuple[float, float, float]):
    def f(_t, x):
        a = chain(i, x[0], x[1], *u)
        return [a["w_gin"] - a["w_gout"], a["w_l"] - a["w_lout"]]

    return f


def steady_state(i: int, q_g: float, p_pump: float, v_o: float) -> tuple[float, float]:
    """Steady holdups: zero derivatives, solved by a 2-D root find from a pseudo-transient."""
    from scipy.optimize import fsolve

    # Start from a 300 s integration of the ODE (reaches steady state: slow tau < 11 s).
    x0 = [4.5e-4, 0.9]
    sol = solve_ivp(
        rhs(i, (q_g, p_pump, v_o)),
        (0, 300),
        x0,
        method="Radau",
        rtol=1e-10,
        atol=[1e-15, 1e-12],
    )
    x = sol.y[:, -1]
    scale = np.array([5e-4, 1.0])

    def res(z):
        d = rhs(i, (q_g, p_pump, v_o))(0, z * scale)
        return [d[0] / 5e-5, d[1] / 0.1]

    z = fsolve(res, x / scale, xtol=1e-14)
    return tuple(z * scale)


def integrate(
    inputs: np.ndarray,
    rtol: float,
    atol: tuple[float, float],
    x_init: list[tuple[float, float]] | None = None,
) -> tuple[np.ndarray, float]:
    """Integrate all wells over the per-sample input table.

    inputs: (n, 7) rows of (q_g1, q_g2, q_g3, p_pump_pa, v_o1, v_o2, v_o3) applied over
    [t_k, t_k+1). Returns states (n+1, 3, 2) at t_0..t_n and the wall time of the
    integration. Runs of equal inputs are integrated in one solve_ivp call.
    """
    n = inputs.shape[0]
    out = np.zeros((n + 1, 3, 2))
    wall = 0.0
    for i in range(3):
        u0 = inputs[0]
        x = (
            list(x_init[i])
            if x_init
            else list(steady_state(i, u0[i], u0[3], u0[4 + i]))
        )
        out[0, i] = x
        k = 0
        while k < n:
            j = k
            while j + 1 < n and np.array_equal(inputs[j + 1], inputs[k]):
                j += 1
            u = inputs[k]
            t_eval = np.arange(k + 1, j + 2, dtype=float)
            t0 = time.perf_counter()
            sol = solve_ivp(
                rhs(i, (u[i], u[3], u[4 + i])),
                (float(k), float(j + 1)),
                x,
                method="Radau",
                rtol=rtol,
                atol=list(atol),
                t_eval=t_eval,
            )
            wall += time.perf_counter() - t0
            if not sol.success:
                raise RuntimeError(f"well {i + 1}, t = {k} s: {sol.message}")
            out[k + 1 : j + 2, i] = sol.y.T
            x = list(sol.y[:, -1])
            k = j + 1
    return out, wall


def readings(inputs: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q_l [L/min] and P_rh [bar] at t_0..t_{n-1}, left limits (inputs of the interval before)."""
    n = inputs.shape[0]
    q_l = np.zeros((n, 3))
    p_rh = np.zeros((n, 3))
    for k in range(n):
        u = inputs[max(k - 1, 0)]
        for i in range(3):
            a = chain(i, states[k, i, 0], states[k, i, 1], u[i], u[3], u[4 + i])
            q_l[k, i] = a["w_l"] / P.rho_l * 60000.0
            p_rh[k, i] = a["p_rh"] / 1e5
    return q_l, p_rh


def golden_inputs() -> np.ndarray:
    """600 s with a step in every input and a valve ramp, from the rig operating point."""
    n = 600
    u = np.zeros((n, 7))
    for k in range(n):
        q_g = [2.5, 2.5, 2.5]
        p_pump = 1.298
        v_o = [0.8, 0.4, 0.6]
        if k >= 50:
            q_g[0] = 4.0
        if k >= 100:
            p_pump = 1.5
        if k >= 150:
            v_o[1] = 0.6
        if k >= 200:
            v_o[2] = 0.6 - 0.3 * min(k - 200, 100) / 100.0
        if k >= 350:
            q_g[1], q_g[2] = 3.5, 1.5
        if k >= 400:
            p_pump = 1.35
        if k >= 450:
            v_o[0] = 0.5
        if k >= 500:
            q_g[0] = 2.0
        u[k] = [*q_g, p_pump * 1e5, *v_o]
    return u


def columns() -> list[str]:
    cols = ["t_s", "p_pump_bar"]
    for i in range(1, 4):
        cols += [f"well{i}_q_g_slpm", f"well{i}_v_o"]
    for i in range(1, 4):
        cols += [
            f"well{i}_m_g_kg",
            f"well{i}_m_l_kg",
            f"well{i}_q_l_lpm",
            f"well{i}_p_rh_bar",
        ]
    return cols


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=GOLDEN)
    args = ap.parse_args()
    u = golden_inputs()
    rtol = 1e-10
    atol = (1e-17, 1e-13)
    states, wall = integrate(u, rtol, atol)
    q_l, p_rh = readings(u, states)
    rows = []
    for k in range(u.shape[0]):
        row = [float(k), u[k, 3] / 1e5]
        for i in range(3):
            row += [u[k, i], u[k, 4 + i]]
        for i in range(3):
            row += [states[k, i, 0], states[k, i, 1], q_l[k, i], p_rh[k, i]]
        rows.append(row)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as f:
        f.write(
            f"# scipy solve_ivp Radau rtol={rtol} atol={atol}; generated by scripts/plant_reference.py\n"
        )
        f.write(",".join(columns()) + "\n")
        for row in rows:
            f.write(",".join(repr(float(v)) for v in row) + "\n")
    print(f"wrote {args.out} ({len(rows)} samples, integration {wall:.1f} s)")


if __name__ == "__main__":
    main()
