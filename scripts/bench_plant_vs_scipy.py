#!/usr/bin/env python3
"""plant_sim against scipy on the same 10,000 s three-well trajectory.

Both solve the same equations (scripts/plant_reference.py is the scipy side). The inputs
are piecewise constant: a new random point every 100 s (Q_g,i in [1, 5] sL/min, P_pump in
[1.3, 2.5] bar a, v_o,i in [0.3, 1]). Prints the wall times (integration only on both
sides), their ratio, simulated seconds per wall second, and both solvers' max relative
errors in m_l and Q_l against a tight scipy solution (Radau, rtol 1e-10).

    python scripts/bench_plant_vs_scipy.py [--duration 10000] [--seed 0]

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


def run_plant_sim(inputs: np.ndarray, binary: Path | None) -> tuple[np.ndarray, float]:
    root = ref.ROOT
    with tempfile.TemporaryDirectory() as d:
        fin, fout = Path(d) / "in.csv", Path(d) / "out.csv"
        header = "q_g1,q_g2,q_g3,p_pump_pa,v_o1,v_o2,v_o3"
        np.savetxt(fin, inputs, delimiter=",", header=header, comments="", fmt="%.17g")
        cmd = [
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
        out = subprocess.run(
            [*cmd, str(fin), str(fout)],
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
    args = ap.parse_args()

    u = make_inputs(args.duration, args.hold, args.seed)
    n = u.shape[0]
    print(f"trajectory: {n} s of 3 wells, inputs changing every {args.hold} s")

    ours, wall_rs = run_plant_sim(u, args.binary)
    print(
        f"plant_sim: {wall_rs:.4f} s wall, {n / wall_rs:.0f} simulated s per wall s",
        flush=True,
    )
    x0 = [(ours[0, 1 + 3 * i], ours[0, 2 + 3 * i]) for i in range(3)]

    scipy8, wall_sp = ref.integrate(u, 1e-8, (5e-12, 1e-8), x_init=x0)
    print(
        f"scipy Radau rtol 1e-8: {wall_sp:.2f} s wall (ratio {wall_sp / wall_rs:.0f}x)",
        flush=True,
    )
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
    q_sp, _ = ref.readings(u, scipy8)
    # Samples 0..n-1 (Q_l at t_k is the left limit; both sides use the same convention).
    ml_tight = tight[:n, :, 1]
    err = {
        "plant_sim": (
            max_rel(ours[:n, [2, 5, 8]], ml_tight),
            max_rel(ours[:n, [3, 6, 9]], q_tight),
        ),
        "scipy Radau rtol 1e-8": (
            max_rel(scipy8[:n, :, 1], ml_tight),
            max_rel(q_sp, q_tight),
        ),
    }
    print(f"tight reference (scipy Radau rtol 1e-10) took {wall_tight:.1f} s")
    print(
        f"{'solver':<24}{'wall [s]':>12}{'sim s / wall s':>16}{'max rel err m_l':>18}{'max rel err Q_l':>18}"
    )
    for name, wall in [("plant_sim", wall_rs), ("scipy Radau rtol 1e-8", wall_sp)]:
        e_ml, e_ql = err[name]
        print(f"{name:<24}{wall:>12.4f}{n / wall:>16.0f}{e_ml:>18.2e}{e_ql:>18.2e}")
    print(f"wall-time ratio scipy / plant_sim: {wall_sp / wall_rs:.0f}x")


if __name__ == "__main__":
    main()
