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

DESIGN_COLUMNS = ["well1.q_g_slpm", "well2.q_g_slpm", "well3.q_g_slpm", "p_pump_bar"]


def lhs_design(
    n: int, q_g_bounds: Sequence[float], p_pump_bounds: Sequence[float], seed: int, extra_dims: int = 0
) -> np.ndarray:
    """``[n, 4]`` Latin hypercube (scipy.stats.qmc) scaled to the bounds.

    ``extra_dims`` more columns of the same hypercube follow, left in [0, 1] (the online
    service draws each experiment's valve openings along a degradation with one).
    """
    if n < 2:
        raise ValueError(f"doe.n_experiments must be >= 2, got {n}")
    (ql, qh), (pl, ph) = q_g_bounds, p_pump_bounds
    if not (0 < ql < qh and 0 < pl < ph):
        raise ValueError(f"doe bounds must be positive and increasing: Q_g {q_g_bounds}, P_pump {p_pump_bounds}")
    u = qmc.LatinHypercube(d=4 + extra_dims, seed=seed).random(n)
    u[:, :4] = qmc.scale(u[:, :4], [ql, ql, ql, pl], [qh, qh, qh, ph])
    return u if extra_dims else u[:, :4]


def correlation(design: np.ndarray) -> tuple[np.ndarray, float]:
    c = np.corrcoef(design, rowvar=False)
    off = np.abs(c - np.eye(c.shape[0]))
    return c, float(off.max())


def simulate(
    design: np.ndarray,
    v_o: Sequence[float] | np.ndarray,
    duration_s: float,
    dt_s: float,
    sensor_noise: bool,
    seed: int,
    chunk: int = 250,
    progress: Callable[[int], None] | None = None,
    newton_max_iter: int = 10,
    physics_toml: str | None = None,
) -> dict[str, np.ndarray]:
    """Simulate the design through the extension (plant_sim's batch API, sensor noise there).

    ``physics_toml``: the physics file (docs/CALIBRATION.md) whose parameters and sensor noise
    the model runs on; ``None``, the rig's nominal ones.

    Returns flat columns with CONTRACTS.md names plus ``experiment`` (int) and ``t_s`` as the
    time of the whole chained run.  Chunks exist only for the progress bar; each chunk's first
    experiment starts from the previous chunk's last design point, as in one batch.
    ``v_o``: the three valve openings for every experiment, or ``[n, 3]``, one row each.
    """
    from . import _native

    n = design.shape[0]
    t = round(duration_s / dt_s)
    if t < 2:
        raise ValueError(f"doe.duration_s must cover at least 2 samples, got {duration_s} s at {dt_s} s")
    v = np.asarray(v_o, dtype=np.float64)
    v = np.ascontiguousarray(np.tile(v, (n, 1)) if v.ndim == 1 else v)
    if v.shape != (n, 3):
        raise ValueError(f"doe: v_o must hold 3 openings or one row of 3 per experiment, got shape {v.shape}")
    parts: dict[str, list[np.ndarray]] = {}
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        start = (
            {} if s == 0 else {"start_q_g_slpm": tuple(design[s - 1, :3]), "start_p_pump_bar": float(design[s - 1, 3])}
        )
        try:
            out = _native.simulate_batch(
                np.ascontiguousarray(design[s:e, :3]),
                np.ascontiguousarray(design[s:e, 3]),
                v[s:e],
                t,
                dt_s,
                noise=sensor_noise,
                # Noise streams are per (seed, experiment index in the call): offset by chunk.
                seed=seed * 1_000_003 + s,
                newton_max_iter=newton_max_iter,
                physics_toml=physics_toml,
                **start,
            )
        except _native.NativeError as err:
            raise RuntimeError(
                f"doe: simulating experiments {s}..{e - 1} (indices below are relative to {s}): {err}"
            ) from err
        out["experiment"] = out["experiment"] + s
        for k, a in out.items():
            parts.setdefault(k, []).append(a)
        if progress is not None:
            progress(e - s)
    data = {k: np.concatenate(v_) for k, v_ in parts.items()}
    data["experiment"] = data["experiment"].astype(np.int64)
    data["t_s"] = np.arange(len(data["experiment"])) * dt_s
    return data


def simulate_settled(
    rows: np.ndarray, v_o: Sequence[float], duration_s: float, dt_s: float, physics_toml: str | None = None
) -> dict[str, np.ndarray]:
    """Each design row ``[N, 4]`` held for ``duration_s`` from its own steady state, noise-free:
    experiment ``j`` of the result is row ``j``. The batch chains its experiments (each starts
    on the steady state of the one before), so every row runs twice and the second is kept."""
    data = simulate(np.repeat(rows, 2, axis=0), v_o, duration_s, dt_s, False, 0, physics_toml=physics_toml)
    keep = data["experiment"] % 2 == 1
    out = {k: v[keep] for k, v in data.items()}
    out["experiment"] = (out["experiment"] - 1) // 2
    return out


# Physical envelope of the rig model (PLANT_MODEL.md): the pipe volume A*(L_w+L_r) =
# 1.2566e-3 m3 holds at most rho_l*V = 1.2523 kg of liquid, and the riser head cannot fall
# below atmospheric pressure (1.01 bar a) while fluid flows out through the top valve.
M_L_MAX_KG = 1.2523
P_RH_MIN_BAR = 1.0


def unphysical_experiments(data: Mapping[str, np.ndarray]) -> np.ndarray:
    """Experiments with a non-finite or non-physical sample (to drop and report)."""
    bad = np.zeros(len(data["experiment"]), dtype=bool)
    for i in (1, 2, 3):
        m_l, m_g, p_rh = data[f"well{i}.m_l_kg"], data[f"well{i}.m_g_kg"], data[f"well{i}.p_rh_bar"]
        bad |= ~np.isfinite(m_l) | ~np.isfinite(m_g) | ~np.isfinite(p_rh)
        bad |= (m_l > M_L_MAX_KG) | (m_l <= 0) | (m_g <= 0) | (p_rh < P_RH_MIN_BAR)
    return np.unique(data["experiment"][bad])


def drop_experiments(data: dict[str, np.ndarray], bad: np.ndarray) -> dict[str, np.ndarray]:
    keep = ~np.isin(data["experiment"], bad)
    return {k: v[keep] for k, v in data.items()}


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
