"""Design of experiments: Latin hypercube over the paper's input box, simulated by the plant.

Design columns: Q_g,1..3 [sL/min] and P_pump [bar a].  Each experiment holds one design point
for ``duration_s``; experiment j starts from the steady state of design point j-1, so the
dataset is the paper's chained step-test and still simulates in parallel per experiment.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.stats import qmc

from .narx import N_WELLS

DESIGN_COLUMNS = ["well1.q_g_slpm", "well2.q_g_slpm", "well3.q_g_slpm", "p_pump_bar"]
# The rig's gas flow meter noise FI104-106 (1 sigma, sL/min; PLANT_MODEL.md).
Q_G_NOISE_SLPM = (0.013, 0.006, 0.005)


def lhs_design(n: int, q_g_bounds: Sequence[float], p_pump_bounds: Sequence[float], seed: int) -> np.ndarray:
    """``[n, 4]`` Latin hypercube (scipy.stats.qmc) scaled to the bounds."""
    if n < 2:
        raise ValueError(f"doe.n_experiments must be >= 2, got {n}")
    (ql, qh), (pl, ph) = q_g_bounds, p_pump_bounds
    if not (0 < ql < qh and 0 < pl < ph):
        raise ValueError(f"doe bounds must be positive and increasing: Q_g {q_g_bounds}, P_pump {p_pump_bounds}")
    u = qmc.LatinHypercube(d=4, seed=seed).random(n)
    return qmc.scale(u, [ql, ql, ql, pl], [qh, qh, qh, ph])


def correlation(design: np.ndarray) -> tuple[np.ndarray, float]:
    c = np.corrcoef(design, rowvar=False)
    off = np.abs(c - np.eye(c.shape[0]))
    return c, float(off.max())


def simulate(
    design: np.ndarray,
    v_o: Sequence[float],
    duration_s: float,
    dt_s: float,
    sensor_noise: bool,
    seed: int,
    chunk: int = 250,
    progress: Callable[[int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Simulate the design through the extension; flat columns with CONTRACTS.md names."""
    from . import _native

    n = design.shape[0]
    t = int(round(duration_s / dt_s))
    if t < 2:
        raise ValueError(f"doe.duration_s must cover at least 2 samples, got {duration_s} s at {dt_s} s")
    v = np.tile(np.asarray(v_o, dtype=np.float64), (n, 1))
    parts: dict[str, list[np.ndarray]] = {}
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        # Chunks chain like the whole batch: the first experiment of a chunk starts from
        # the steady state of the previous chunk's last design point.
        start = (
            {} if s == 0 else {"start_q_g_slpm": tuple(design[s - 1, :3]), "start_p_pump_bar": float(design[s - 1, 3])}
        )
        out = _native.simulate_batch(
            np.ascontiguousarray(design[s:e, :3]),
            np.ascontiguousarray(design[s:e, 3]),
            np.ascontiguousarray(v[s:e]),
            t,
            dt_s,
            **start,
        )
        for k, a in out.items():
            parts.setdefault(k, []).append(a)
        if progress is not None:
            progress(e - s)
    sim = {k: np.concatenate(v_, axis=0) for k, v_ in parts.items()}  # [N, T, 3]
    rng = np.random.default_rng(seed + 7919)
    data: dict[str, np.ndarray] = {}
    data["experiment"] = np.repeat(np.arange(n), t)
    data["t_s"] = np.arange(n * t) * dt_s
    data["p_pump_bar"] = np.repeat(design[:, 3], t)
    for i in range(N_WELLS):
        q = np.repeat(design[:, i], t)
        if sensor_noise:
            q = q + Q_G_NOISE_SLPM[i] * rng.normal(size=q.shape)
        data[f"well{i + 1}.q_g_slpm"] = q
        data[f"well{i + 1}.q_l_lpm"] = sim["q_l_lpm"][:, :, i].reshape(-1)
        data[f"well{i + 1}.p_rh_bar"] = sim["p_rh_bar"][:, :, i].reshape(-1)
        data[f"well{i + 1}.m_g_kg"] = sim["m_g_kg"][:, :, i].reshape(-1)
        data[f"well{i + 1}.m_l_kg"] = sim["m_l_kg"][:, :, i].reshape(-1)
        data[f"well{i + 1}.v_o"] = v[:, i].repeat(t)
    return data


def write_parquet(data: Mapping[str, np.ndarray], path: str | Path) -> None:
    """Columns with CONTRACTS.md names, ``.`` -> ``_`` (``well1_q_l_lpm``)."""
    table = pa.table({k.replace(".", "_"): np.asarray(v) for k, v in data.items()})
    pq.write_table(table, str(path), compression="zstd")


def read_parquet(path: str | Path) -> dict[str, np.ndarray]:
    table = pq.read_table(str(path))
    out = {}
    for name in table.column_names:
        key = name
        if name.startswith("well") and "_" in name:
            head, rest = name.split("_", 1)
            key = f"{head}.{rest}"
        out[key] = table.column(name).to_numpy()
    if "experiment" not in out:
        raise KeyError(f"{path}: no 'experiment' column")
    return out
