"""SCORING ONLY: field_alloc on a published multi-well allocation problem, the NTNU rig's
steady-state RTO of Matias et al. (2022), whose every solve is in the public records.

J. Matias, J. P. C. Oliveira, G. A. C. Le Roux, J. Jaschke, "Steady-state real-time
optimization using transient measurements on an experimental rig", Journal of Process
Control 115 (2022); data: github.com/Process-Optimization-and-Control/ProductionOptRig
("Experimental Data", commit 42acab8), CC BY 4.0 (../shared/data/rig/DATA_LICENSE.txt).

The problem each optimisation of the records solves: maximise 20 Q_l,1 + 10 Q_l,2 +
30 Q_l,3 [L/min] over the gas injections, sum Q_g <= 7.5 sL/min, 1 <= Q_g,i <= 5.5 sL/min,
on the rig model (../shared/PLANT_MODEL.md) with the parameters the RTO had just estimated.
The 10 s log (README_DATA.txt, DATA{2}) holds, per solve: the estimated reservoir and top
valve parameters (rows 5-10, in the source's stored form 1/(theta^2 1e9), 1/(theta^2 1e8)),
the computed optimum u0 (rows 23-25), the liquid flows there (rows 17-19) and the objective
(row 4). The model also needs the reservoir-valve openings and the pump pressure: the
record's applied openings (`dist`, the plant's ground truth, which is why this is scoring
code and lives outside the loop's paths) and the pump's setpoint (row 23 of DATA{1}).

For each solve this tabulates plant_sim's steady Q_l (through the pyo3 bridge) on a
0.02 sL/min grid with those parameters, hands the curves to field_alloc (the equal-slope
solution), and compares: the model against the published liquid flows at u0, field_alloc's
allocation against u0, and both objectives on the same model. HiGHS's LP on the same curves
is the cross-check of the solver. DRTO_results_trial_2 is left out: its u0 is the first move
of a dynamic optimisation, not a steady-state optimum.

    .venv/bin/python scripts/published_allocation.py [--records ...] [--every K] [--figure F]

`--figure F` writes a PNG: per record, the published u0 and field_alloc's allocation of each
well over the record's solves, and the objective difference on the same model.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io as sio
from offline_train import _native
from offline_train.field_reference import Segments, highs_lp
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
RIG_DIRS = [ROOT / "tests" / "data" / "rig", ROOT.parent / "shared" / "data" / "rig"]
RECORDS = [
    "SSRTO_results_trial_1",
    "SSRTO_results_trial_2",
    "SSRTO_results_trial_3",
    "HRTO_results_trial_1",
]
WEIGHTS = (20.0, 10.0, 30.0)
GAS_LIMIT_SLPM = 7.5
Q_G_MIN_SLPM, Q_G_MAX_SLPM = 1.0, 5.5
GRID_SLPM = 0.02
P_ATM_BAR = 1.01325
LOG_OFFSET_S = 20.0


@dataclass
class Solve:
    """One logged optimisation and what field_alloc makes of it."""

    record: str
    column: int
    u0: np.ndarray
    published_q_l: np.ndarray
    published_objective: float
    ours_q_l_at_u0: np.ndarray
    objective_at_u0: float
    u: np.ndarray
    objective: float
    highs_objective: float


def find(name: str) -> Path:
    for d in RIG_DIRS:
        if (d / f"{name}.mat").exists():
            return d / f"{name}.mat"
    raise FileNotFoundError(f"{name}.mat is in none of {', '.join(map(str, RIG_DIRS))}")


def physics(res: np.ndarray, top: np.ndarray) -> str:
    """A physics file with the RTO's estimated valve parameters (stored form undone)."""
    wells = "".join(
        f"[[plant.wells]]\ntheta_res_m2 = {1 / math.sqrt(r * 1e9)!r}\n"
        f"theta_top_m2 = {1 / math.sqrt(t * 1e8)!r}\n"
        for r, t in zip(res, top, strict=True)
    )
    return (
        'schema_version = 1\ndescription = "Matias et al. 2022 RTO estimate"\n'
        "reference_v_o = [0.8, 0.4, 0.6]\n[plant]\n" + wells
    )


def steady_q_l(
    q_g: np.ndarray, p_pump_bar: float, v_o: np.ndarray, toml: str
) -> np.ndarray:
    """Steady Q_l [L/min] of the three wells at the gas rates of each row of q_g [M, 3]."""
    out = np.empty_like(q_g)
    for r, q in enumerate(q_g):
        y = _native.simulate_inputs(
            q[None, :], np.asarray([p_pump_bar]), v_o[None, :], physics_toml=toml
        )
        out[r] = [y[f"well{i + 1}.q_l_lpm"][0] for i in range(3)]
    return out


def problem(grid: np.ndarray, q_l: np.ndarray) -> dict:
    return {
        "schema_version": 1,
        "wells": [
            {
                "name": f"well {i + 1}",
                "plant": 0,
                "curve": {"q_g_slpm": grid.tolist(), "q_l_lpm": q_l[:, i].tolist()},
                "weight": WEIGHTS[i],
                "q_g_min_slpm": Q_G_MIN_SLPM,
                "q_g_max_slpm": Q_G_MAX_SLPM,
                "current_q_g_slpm": 2.5,
            }
            for i in range(3)
        ],
        "plants": [{"name": "rig", "gas_limit_slpm": GAS_LIMIT_SLPM}],
    }


def solves(name: str, every: int) -> list[Solve]:
    m = sio.loadmat(find(name))
    table = m["DATA"][0, 0]["B"][0, 0]
    log = m["DATA"][0, 1]["B"][0, 0]
    dist = np.asarray(m["dist"], dtype=np.float64)
    grid = np.round(
        np.arange(Q_G_MIN_SLPM, Q_G_MAX_SLPM + GRID_SLPM / 2, GRID_SLPM), 10
    )
    out = []
    cols = [j for j in range(log.shape[1]) if log[2, j] > 0][::every]
    for j in tqdm(cols, desc=name, leave=False):
        c = log[:, j]
        # The log does not say which second of the 1 s table its column j solved for. The
        # openings and pump pressure are read at t = 10 j + LOG_OFFSET_S of the table: the
        # offset (of 0-50 s tried) at which the model best reproduces the published flows
        # at u0, chosen on HRTO trial 1 and SSRTO trial 1 (every third solve); a choice
        # made on these records, so they are development data for it, not held out.
        t = 10.0 * j + LOG_OFFSET_S
        k = int(np.clip(np.searchsorted(table[0], t), 0, table.shape[1] - 1))
        p_pump = float(table[22, k]) + P_ATM_BAR
        v_o = dist[:, k]
        toml = physics(c[4:7], c[7:10])
        q_l = steady_q_l(np.repeat(grid[:, None], 3, axis=1), p_pump, v_o, toml)
        p = problem(grid, q_l)
        d = json.loads(_native.allocate_field(json.dumps(p)))
        u = np.asarray([w["q_g_slpm"] for w in d["wells"]])
        u0 = c[22:25].copy()
        at_u0 = steady_q_l(u0[None, :], p_pump, v_o, toml)[0]
        at_u = steady_q_l(u[None, :], p_pump, v_o, toml)[0]
        out.append(
            Solve(
                record=name,
                column=j,
                u0=u0,
                published_q_l=c[16:19].copy(),
                published_objective=float(c[3]),
                ours_q_l_at_u0=at_u0,
                objective_at_u0=float(np.dot(WEIGHTS, at_u0)),
                u=u,
                objective=float(np.dot(WEIGHTS, at_u)),
                highs_objective=highs_lp(Segments(p))[0],
            )
        )
        # The curves' own objective and HiGHS's must agree (the same piecewise-linear problem).
        assert abs(d["objective"] - out[-1].highs_objective) <= 1e-9 * abs(
            d["objective"]
        )
    return out


def summary(ss: list[Solve]) -> dict:
    model_err = np.concatenate([s.ours_q_l_at_u0 / s.published_q_l - 1 for s in ss])
    du = np.asarray([np.abs(s.u - s.u0).max() for s in ss])
    gain = np.asarray(
        [(s.objective - s.objective_at_u0) / s.objective_at_u0 for s in ss]
    )
    of = np.asarray([s.objective_at_u0 / s.published_objective - 1 for s in ss])
    return {
        "solves": len(ss),
        "model_q_l_rel_err_mean": float(np.abs(model_err).mean()),
        "model_q_l_rel_err_max": float(np.abs(model_err).max()),
        "objective_at_u0_vs_published_rel_mean": float(np.abs(of).mean()),
        "u_minus_u0_max_slpm_median": float(np.median(du)),
        "u_minus_u0_max_slpm_max": float(du.max()),
        "gain_over_u0_pct_mean": float(100 * gain.mean()),
        "gain_over_u0_pct_min": float(100 * gain.min()),
        "gain_over_u0_pct_max": float(100 * gain.max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", nargs="+", default=RECORDS)
    ap.add_argument("--every", type=int, default=1, help="every K-th logged solve")
    ap.add_argument("--figure", type=Path, help="write the comparison as a PNG here")
    args = ap.parse_args()
    print(
        f"{'record':<24} {'solves':>6} {'model err %':>11} {'max':>6} "
        f"{'|u-u0| med':>10} {'max':>6} {'gain over u0 %':>14} {'min':>7} {'max':>7}"
    )
    everything = []
    per_record = {}
    for name in args.records:
        ss = solves(name, args.every)
        everything += ss
        per_record[name] = ss
        s = summary(ss)
        print(
            f"{name:<24} {s['solves']:>6} {100 * s['model_q_l_rel_err_mean']:>11.2f} "
            f"{100 * s['model_q_l_rel_err_max']:>6.2f} {s['u_minus_u0_max_slpm_median']:>10.3f} "
            f"{s['u_minus_u0_max_slpm_max']:>6.3f} {s['gain_over_u0_pct_mean']:>14.4f} "
            f"{s['gain_over_u0_pct_min']:>7.4f} {s['gain_over_u0_pct_max']:>7.4f}"
        )
    print(json.dumps(summary(everything), indent=1))
    if args.figure:
        figure(per_record, args.figure)
        print(f"wrote {args.figure}")


def figure(per_record: dict[str, list[Solve]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        2,
        len(per_record),
        figsize=(4.2 * len(per_record), 6),
        sharex=True,
        squeeze=False,
    )
    for c, (name, ss) in enumerate(per_record.items()):
        t = np.asarray([10.0 * s.column for s in ss])
        ax = axes[0, c]
        for i, color in enumerate(("C0", "C1", "C2")):
            ax.plot(
                t,
                [s.u0[i] for s in ss],
                color=color,
                lw=2.5,
                alpha=0.4,
                label=f"well {i + 1}: published u0",
            )
            ax.plot(
                t,
                [s.u[i] for s in ss],
                color=color,
                lw=1,
                ls="--",
                label=f"well {i + 1}: field_alloc",
            )
        ax.set_title(name.replace("_results", ""), fontsize=10)
        ax.set_ylabel("Q_g [sL/min]")
        ax = axes[1, c]
        ax.plot(
            t, [100 * (s.objective / s.objective_at_u0 - 1) for s in ss], "k.", ms=3
        )
        ax.axhline(0, color="0.6", lw=0.8)
        ax.set_ylabel("objective, field_alloc vs u0 [%]")
        ax.set_xlabel("record time [s]")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle(
        "Matias et al. (2022) rig RTO: published optimum vs field_alloc on the same model",
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
