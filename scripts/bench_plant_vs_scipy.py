#!/usr/bin/env python3
"""plant_sim against scipy on the same 10,000 s three-well trajectory.

Both solve the same equations (scripts/plant_reference.py is the scipy side). The inputs
are piecewise constant: a new random point every 100 s (Q_g,i in [1, 5] sL/min, P_pump in
[1.3, 2.5] bar a, v_o,i in [0.3, 1]). Prints the wall times (integration only on both
sides), their ratio, simulated seconds per wall second, and both solvers' max relative
errors in m_l and Q_l against a tight scipy solution (Radau, rtol 1e-10).

plant_sim runs at each combination of ``--substeps`` (Radau IIA steps per 1 s sample),
``--layer-levels`` and ``--layer-ratios`` (the graded restart after an input change: first
step h/2^L, each next one `ratio` times longer); the last lines give the ratio at equal
accuracy: the fastest setting whose errors in both m_l and Q_l are at or below scipy's,
against scipy's wall time. ``--formulations state_space,dae`` also runs the DAE form of the
stage equations (rows `dae ...`; `ss ...` is the default state-space form).

    python scripts/bench_plant_vs_scipy.py [--duration 10000] [--seed 0] \
        [--substeps 1,2,4,8] [--layer-levels 7,10] [--layer-ratios 2,1.1,1.08] \
        [--formulations state_space,dae]

Uses `cargo run --release -p plant_sim --example trajectory` (honours CARGO_TARGET_DIR).
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import plant_reference as ref


def make_inputs(duration: int, hold: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n_seg = -(-duration // hold)
    seg = np.column_stack(
        [
            rng.uniform(1.0, 5.0, (n_seg, 3)),
            rng.uniform(1.3e5, 2.5e5, n_seg),
            rng.uniform(0.3, 1.0, (n_seg, 3)),
        ]
    )
    return np.repeat(seg, hold, axis=0)[:duration]


def run_plant_sim(
    inputs: np.ndarray,
    binary: Path | None,
    substeps: int = 1,
    levels: int = 7,
    ratio: float = 2.0,
    formulation: str = "state_space",
) -> tuple[np.ndarray, float]:
    root = ref.ROOT
    with tempfile.TemporaryDirectory() as d:
        fin, fout = Path(d) / "in.csv", Path(d) / "out.csv"
        header = "q_g1,q_g2,q_g3,p_pump_pa,v_o1,v_o2,v_o3"
        np.savetxt(fin, inputs, delimiter=",", header=header, comments="", fmt="%.17g")
        cmd = (
            [str(binary)]
            if binary
            else [
                "cargo",
                "run",
                "--quiet",
                "--release",
                "-p",
                "plant_sim",
                "--example",
                "trajectory",
                "--",
            ]
        )
        out = subprocess.run(
            [
                *cmd,
                str(fin),
                str(fout),
                str(substeps),
                str(levels),
                repr(ratio),
                formulation,
            ],
            cwd=root,
            check=True,
            capture_output=True,
            text=True,
        )
        wall = None
        for line in out.stdout.splitlines():
            if line.startswith("plant_sim_wall_s="):
                wall = float(line.split("=", 1)[1])
            else:
                print(f"  plant_sim: {line}")
        if wall is None:
            raise RuntimeError(f"no timing in the example's output: {out.stdout!r}")
        data = np.loadtxt(fout, delimiter=",", skiprows=1)
    # (n+1, 10): t, then per well m_g, m_l, q_l
    return data, wall


def max_rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a / b - 1.0)))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--duration", type=int, default=10_000, help="simulated seconds (1 s samples)"
    )
    ap.add_argument(
        "--hold", type=int, default=100, help="seconds each random input point is held"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--binary", type=Path, help="a built trajectory example (default: cargo run)"
    )
    ap.add_argument(
        "--substeps",
        default="1,2,3,4,6,8",
        help="comma-separated Radau steps per sample to run plant_sim at",
    )
    ap.add_argument(
        "--layer-levels",
        default="7",
        help="comma-separated graded-start levels after input changes (plant_sim's default: 7)",
    )
    ap.add_argument(
        "--layer-ratios",
        default="2,1.1,1.08",
        help="comma-separated growth factors of the graded restart's steps (default 2)",
    )
    ap.add_argument(
        "--formulations",
        default="state_space",
        help="comma-separated stage unknowns: state_space (the default), dae",
    )
    ap.add_argument(
        "--scipy-rtol",
        default="1e-8,1e-6,1e-5",
        help="scipy Radau rtols, the first the issue's (ratios in the table are against it)",
    )
    args = ap.parse_args()

    def int_list(flag: str, text: str, low: int) -> list[int]:
        try:
            vals = sorted({int(v) for v in text.split(",")})
        except ValueError:
            ap.error(f"{flag}: comma-separated integers, got {text!r}")
        if not vals or vals[0] < low:
            ap.error(f"{flag}: each value must be >= {low}")
        return vals

    substeps = int_list("--substeps", args.substeps, 1)
    try:
        scipy_rtols = [float(v) for v in args.scipy_rtol.split(",")]
    except ValueError:
        ap.error(f"--scipy-rtol: comma-separated numbers, got {args.scipy_rtol!r}")
    levels = int_list("--layer-levels", args.layer_levels, 0)
    try:
        ratios = sorted({float(v) for v in args.layer_ratios.split(",")}, reverse=True)
    except ValueError:
        ap.error(f"--layer-ratios: comma-separated numbers, got {args.layer_ratios!r}")
    if not ratios or not all(1.01 <= r <= 4.0 for r in ratios):
        ap.error("--layer-ratios: each value must lie in [1.01, 4]")
    forms = args.formulations.split(",")
    if not forms or not set(forms) <= {"state_space", "dae"}:
        ap.error("--formulations: comma-separated state_space, dae")

    u = make_inputs(args.duration, args.hold, args.seed)
    n = u.shape[0]
    print(f"trajectory: {n} s of 3 wells, inputs changing every {args.hold} s")

    runs = {}
    for f in forms:
        for m in substeps:
            for lv in levels:
                for r in ratios:
                    k = (f, m, lv, r)
                    runs[k] = run_plant_sim(u, args.binary, m, lv, r, f)
                    print(
                        f"plant_sim {f} substeps {m} levels {lv} ratio {r:g}: "
                        f"{runs[k][1]:.4f} s wall, "
                        f"{n / runs[k][1]:.0f} simulated s per wall s",
                        flush=True,
                    )
    ours = next(iter(runs.values()))[0]
    x0 = [(ours[0, 1 + 3 * i], ours[0, 2 + 3 * i]) for i in range(3)]

    scipy_runs = {}
    for rtol in scipy_rtols:
        # atol scaled with rtol as at the rtol 1e-8 (m_g ~1e-3 kg, m_l ~1 kg).
        st, w = ref.integrate(u, rtol, (5e-4 * rtol, rtol), x_init=x0)
        scipy_runs[rtol] = (st, w)
        print(f"scipy Radau rtol {rtol:g}: {w:.2f} s wall", flush=True)
    # The tight reference takes minutes (about 470 s for 10,000 s here); it depends only on
    # the inputs and the initial state, so it is cached under runs/ by those.
    digest = hashlib.sha256(
        np.asarray(x0, dtype=np.float64).tobytes() + u.tobytes()
    ).hexdigest()[:16]
    key = f"d{args.duration}-h{args.hold}-s{args.seed}-{digest}"
    cache = (
        Path(__file__).resolve().parent.parent
        / "runs"
        / "bench_cache"
        / f"tight-{key}.npy"
    )
    t0 = time.perf_counter()
    if cache.exists():
        tight = np.load(cache)
        print(f"tight reference read from {cache}")
    else:
        tight, _ = ref.integrate(u, 1e-10, (1e-17, 1e-13), x_init=x0)
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.save(cache, tight)
    wall_tight = time.perf_counter() - t0

    q_tight, _ = ref.readings(u, tight)
    # Samples 0..n-1 (Q_l at t_k is the left limit; both sides use the same convention).
    ml_tight = tight[:n, :, 1]
    rows = [
        (
            f"{'dae' if f == 'dae' else 'ss'} s{m} L{lv} r{r:g}",
            wall,
            max_rel(data[:n, [2, 5, 8]], ml_tight),
            max_rel(data[:n, [3, 6, 9]], q_tight),
        )
        for (f, m, lv, r), (data, wall) in runs.items()
    ]
    sp_rows = []
    for rtol, (st, w) in scipy_runs.items():
        q_sp, _ = ref.readings(u, st)
        sp_rows.append(
            (
                f"scipy Radau rtol {rtol:g}",
                w,
                max_rel(st[:n, :, 1], ml_tight),
                max_rel(q_sp, q_tight),
            )
        )
    wall_ref = sp_rows[0][1]
    print(f"tight reference (scipy Radau rtol 1e-10) took {wall_tight:.1f} s")
    print(
        f"{'solver':<24}{'wall [s]':>12}{'sim s / wall s':>16}{'max rel err m_l':>18}"
        f"{'max rel err Q_l':>18}{'vs ' + sp_rows[0][0][12:]:>14}"
    )
    for name, wall, e_ml, e_ql in rows + sp_rows:
        print(
            f"{name:<24}{wall:>12.4f}{n / wall:>16.0f}{e_ml:>18.2e}{e_ql:>18.2e}"
            f"{wall_ref / wall:>13.0f}x"
        )
    # Equal accuracy: per scipy setting, the fastest plant_sim setting whose errors in both
    # m_l and Q_l are at or below that scipy run's.
    for sp_name, sp_wall, e_ml_sp, e_ql_sp in sp_rows:
        equal = sorted(
            (r for r in rows if r[2] <= e_ml_sp and r[3] <= e_ql_sp), key=lambda r: r[1]
        )
        if equal:
            name, wall, _, _ = equal[0]
            print(
                f"equal or better accuracy than {sp_name}: {name}, "
                f"{sp_wall / wall:.0f}x faster"
            )
        else:
            print(
                f"no plant_sim setting (substeps {substeps} x levels {levels} x ratios "
                f"{ratios}) is as "
                f"accurate as {sp_name}"
            )


if __name__ == "__main__":
    main()
