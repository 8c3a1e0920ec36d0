"""Calibration: the rig model's uncertain parameters fitted to measured records.

``python -m offline_train calibrate TABLE... --hold-out TABLE --out FILE.toml`` reads records in
the data source's table format (docs/DATA_SOURCE.md: a time column and tag columns, the tag map
beside each table), simulates the physics model (plant_sim, through ``_native.simulate_inputs``)
on the recorded inputs (Q_g,i, P_pump) and fits, per well, the reference reservoir-valve opening
v_ref,i and the top-valve constant theta_top,i by weighted least squares (scipy's
``least_squares``) to the measured Q_l,i and P_rh,i over a calibration window of each record
(``--window-s``, by default the first 240 s, when the reservoir valves stand at their reference:
the operator's knowledge, not the record's ground truth). The reservoir-valve constant
theta_res,i stays at its published value: only the product v_o * theta_res is identifiable, so
the opening absorbs it and becomes the estimator's reference.

The result is a physics file (docs/CALIBRATION.md) with 95 % confidence intervals, the sensor
noise measured on the fitting records, and the fit on the held-out records: Q_l and P_rh RMSE per
well before (published parameters) and after, against the sensors' noise. Ground-truth columns
of a table (``[truth]``) are read only to score the held-out records after their valve moves,
and the report says so.
"""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

N_WELLS = 3

# Unit -> (scale, add p_atm): the bus unit (bar a, L/min, sL/min, fraction) is
# value * scale (+ p_atm_bar for gauge pressures), as src/shared/table.rs converts for the data source.
UNITS: dict[str, tuple[float, bool]] = {
    "bar_a": (1.0, False),
    "bar_g": (1.0, True),
    "mbar_a": (1e-3, False),
    "mbar_g": (1e-3, True),
    "kpa_a": (1e-2, False),
    "kpa_g": (1e-2, True),
    "pa_a": (1e-5, False),
    "l_min": (1.0, False),
    "m3_h": (1000.0 / 60.0, False),
    "sl_min": (1.0, False),
    "sm3_h": (1000.0 / 60.0, False),
    "fraction": (1.0, False),
    "percent": (0.01, False),
}

SIGNALS = ["p_pump_bar"] + [f"well{i}.{s}" for i in (1, 2, 3) for s in ("q_g_slpm", "q_l_lpm", "p_rh_bar")]


@dataclass
class Record:
    """One record's signals in bus units (bar a, L/min, sL/min), and its truth for scoring."""

    name: str
    t_s: np.ndarray
    signals: dict[str, np.ndarray]
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    """``well{i}.v_o`` where the tag map has a ``[truth]`` table: for scoring only."""


def tag_map_of(table: Path, tags: Path | None = None) -> Path:
    return tags if tags is not None else table.with_suffix(".tags.toml")


def read_record(table: Path, tags: Path | None = None) -> Record:
    """A table and its tag map (docs/DATA_SOURCE.md); errors name the file and the field."""
    tags = tag_map_of(table, tags)
    try:
        tm = tomllib.loads(tags.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{tags}: cannot read the tag map ({e})") from e
    if tm.get("schema_version") != 1:
        raise ValueError(f"{tags}: schema_version must be 1, got {tm.get('schema_version')!r}")
    t = tm.get("table", {})
    p_atm = float(t.get("p_atm_bar", 1.01325))
    cols = _read_columns(table)
    time_col = t.get("time_column", "time_s")
    if time_col not in cols:
        raise ValueError(f"{table}: no time column {time_col!r} (table.time_column in {tags})")
    t_s = cols[time_col] * (1e-3 if t.get("time_unit", "s") == "ms" else 1.0)

    def convert(where: str, name: str, spec: Any) -> np.ndarray:
        if not isinstance(spec, dict) or "column" not in spec or "unit" not in spec:
            raise ValueError(f"{tags}: {where}.{name} needs a column and a unit")
        if spec["column"] not in cols:
            raise ValueError(f"{table}: no column {spec['column']!r} ({where}.{name} in {tags})")
        if spec["unit"] not in UNITS:
            raise ValueError(f"{tags}: {where}.{name}: unknown unit {spec['unit']!r} (one of {sorted(UNITS)})")
        scale, gauge = UNITS[spec["unit"]]
        return cols[spec["column"]] * scale + (p_atm if gauge else 0.0)

    sig = tm.get("signals", {})
    missing = [s for s in SIGNALS if s not in sig]
    if missing:
        raise ValueError(
            f"{tags}: [signals] lacks {missing} (calibration needs every well's Q_g, Q_l, P_rh and P_pump)"
        )
    signals = {s: convert("signals", s, sig[s]) for s in SIGNALS}
    truth = {k: convert("truth", k, v) for k, v in tm.get("truth", {}).items()}
    return Record(table.stem, t_s, signals, truth)


def _read_columns(table: Path) -> dict[str, np.ndarray]:
    if table.suffix == ".parquet":
        import pyarrow.parquet as pq

        t = pq.read_table(table)
        return {n: np.asarray(t.column(n).to_numpy(zero_copy_only=False), dtype=np.float64) for n in t.column_names}
    if table.suffix == ".csv":
        import csv

        with table.open(newline="") as f:
            rows = list(csv.reader(f))
        head, body = rows[0], rows[1:]
        data = np.array([[float(x) if x.strip() else math.nan for x in r] for r in body], dtype=np.float64)
        return {n: data[:, j] for j, n in enumerate(head)}
    raise ValueError(f"{table}: expected a .parquet or .csv table")


def window(rec: Record, start_s: float, end_s: float) -> np.ndarray:
    """Row indices of the calibration window (time from the record's first row)."""
    rel = rec.t_s - rec.t_s[0]
    idx = np.nonzero((rel >= start_s) & (rel < end_s))[0]
    if len(idx) < 30:
        raise ValueError(f"{rec.name}: the window {start_s}..{end_s} s holds {len(idx)} rows, need at least 30")
    return idx


def noise_std(x: np.ndarray) -> float:
    """White sensor noise from first differences (std(diff)/sqrt 2): slow process moves cancel."""
    d = np.diff(x[np.isfinite(x)])
    return float(np.std(d) / math.sqrt(2.0))


def physics_text(
    reference_v_o: list[float],
    theta_top_m2: list[float] | None,
    noise_q_l: list[float],
    noise_p_rh: list[float],
    description: str,
    fit: dict[str, Any] | None = None,
    residual: tuple[list[float], list[float]] | None = None,
    validate: bool = True,
) -> str:
    """A physics file (TOML), normalised and validated by plant_sim."""
    from . import _native

    nominal = _nominal()
    wells = nominal["plant"]["wells"]
    if theta_top_m2 is not None:
        wells = [
            {"theta_res_m2": w["theta_res_m2"], "theta_top_m2": t} for w, t in zip(wells, theta_top_m2, strict=True)
        ]
    lines = [
        "# Fitted by `python -m offline_train calibrate` (docs/CALIBRATION.md).",
        "schema_version = 1",
        f"description = {_toml_str(description)}",
        f"reference_v_o = {_toml_list(reference_v_o)}",
        "",
        "[plant]",
    ]
    for w in wells:
        lines += [
            "[[plant.wells]]",
            f"theta_res_m2 = {_toml_value(w['theta_res_m2'])}",
            f"theta_top_m2 = {_toml_value(w['theta_top_m2'])}",
        ]
    noise = nominal["sensor_noise"]
    lines += [
        "",
        "[sensor_noise]",
        f"q_l_lpm = {_toml_list(noise_q_l)}",
        f"p_rh_mbar = {_toml_list(noise_p_rh)}",
        f"q_g_slpm = {_toml_list(noise['q_g_slpm'])}",
        f"p_pump_mbar = {_toml_value(noise['p_pump_mbar'])}",
    ]
    if residual is not None:
        lines += [
            "",
            "# The fit's residual on the calibration windows, 1 sigma (model error and noise together):",
            "# the drift-source estimator weighs its innovations by it.",
            "[model_residual]",
            f"q_l_lpm = {_toml_list(residual[0])}",
            f"p_rh_mbar = {_toml_list(residual[1])}",
        ]
    if fit:
        lines += ["", "[fit]", *_toml_table(fit)]
    text = "\n".join(lines) + "\n"
    if validate:
        _native.normalize_physics(text)  # plant_sim's validation: raises naming the field
    return text


@functools.cache
def _nominal() -> dict[str, Any]:
    """The nominal physics file with every default filled in (plant_sim's), parsed once."""
    from . import _native

    return tomllib.loads(_native.normalize_physics(_nominal_text()))


def _nominal_text() -> str:
    return "schema_version = 1\nreference_v_o = [0.8, 0.4, 0.6]\n"


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _toml_list(v: Any) -> str:
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def _toml_value(x: Any) -> str:
    if isinstance(x, str):
        return _toml_str(x)
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, (list, tuple)):
        return _toml_list(x)
    if isinstance(x, (float, np.floating)):
        return repr(float(x)) if math.isfinite(x) else "nan"
    return str(int(x))


def _toml_table(d: dict[str, Any], prefix: str = "fit") -> list[str]:
    scalars = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    out = list(scalars)
    for k, v in d.items():
        if isinstance(v, dict):
            out += ["", f'[{prefix}."{k}"]' if "." in k or "-" in k else f"[{prefix}.{k}]"]
            out += _toml_table(v, f'{prefix}."{k}"' if "." in k or "-" in k else f"{prefix}.{k}")
    return out


# ---------------------------------------------------------------------------------------------
# The fit


NOMINAL_V_O = np.array([0.8, 0.4, 0.6])
# Rows of a window simulated before residuals count: the model starts at the steady state of
# the first row, the rig perhaps not quite (the gas mode settles in seconds, the liquid in tens).
BURN_IN_ROWS = 20


@dataclass
class Segment:
    """One record's calibration window, as the forward model needs it."""

    name: str
    q_g: np.ndarray  # [n, 3] sL/min
    p_pump: np.ndarray  # [n] bar a
    q_l: np.ndarray  # [n, 3] L/min, measured
    p_rh: np.ndarray  # [n, 3] bar a, measured
    v_scale: np.ndarray | None = None
    """[n, 3] valve opening relative to the reference, scoring only (from the record's truth)."""


def segment(rec: Record, idx: np.ndarray, with_truth: bool = False) -> Segment:
    s = rec.signals
    q_g = np.column_stack([s[f"well{i}.q_g_slpm"][idx] for i in (1, 2, 3)])
    q_l = np.column_stack([s[f"well{i}.q_l_lpm"][idx] for i in (1, 2, 3)])
    p_rh = np.column_stack([s[f"well{i}.p_rh_bar"][idx] for i in (1, 2, 3)])
    seg = Segment(rec.name, q_g, s["p_pump_bar"][idx], q_l, p_rh)
    if with_truth and all(f"well{i}.v_o" in rec.truth for i in (1, 2, 3)):
        v = np.column_stack([rec.truth[f"well{i}.v_o"][idx] for i in (1, 2, 3)])
        seg.v_scale = v / v[0]
    ok = np.isfinite(seg.q_g).all() and np.isfinite(seg.p_pump).all()
    if not ok:
        raise ValueError(f"{rec.name}: missing inputs (Q_g or P_pump) in the window; the model needs every input row")
    return seg


def simulate(seg: Segment, v_ref: np.ndarray, physics: str) -> tuple[np.ndarray, np.ndarray]:
    """Model Q_l [n, 3] (L/min) and P_rh [n, 3] (bar a) on the segment's recorded inputs."""
    from . import _native

    n = len(seg.p_pump)
    v = np.tile(v_ref, (n, 1)) if seg.v_scale is None else v_ref * seg.v_scale
    out = _native.simulate_inputs(
        np.ascontiguousarray(seg.q_g), np.ascontiguousarray(seg.p_pump), np.ascontiguousarray(v), 1.0, physics
    )
    q = np.column_stack([out[f"well{i}.q_l_lpm"] for i in (1, 2, 3)])
    p = np.column_stack([out[f"well{i}.p_rh_bar"] for i in (1, 2, 3)])
    return q, p


@dataclass
class Fit:
    v_ref: np.ndarray
    theta_top: np.ndarray
    ci95_v_ref: np.ndarray
    ci95_theta_top: np.ndarray
    noise_q_l: np.ndarray
    noise_p_rh_mbar: np.ndarray
    reduced_chi2: float
    evaluations: int


def _physics_for(theta_top: np.ndarray, v_ref: np.ndarray, noise_q: np.ndarray, noise_p: np.ndarray) -> str:
    # One per model run: simulate_inputs parses and validates it in plant_sim anyway.
    return physics_text(list(v_ref), list(theta_top), list(noise_q), list(noise_p), "calibration trial", validate=False)


def nominal_theta_top() -> np.ndarray:
    return np.array([w["theta_top_m2"] for w in _nominal()["plant"]["wells"]])


def fit(segments: list[Segment], progress: Any = None) -> Fit:
    """Weighted least squares of (v_ref,i, theta_top,i), i = 1..3, on the segments."""
    from scipy.optimize import least_squares

    noise_q = np.array([np.median([noise_std(s.q_l[:, i]) for s in segments]) for i in range(N_WELLS)])
    noise_p = np.array([np.median([noise_std(s.p_rh[:, i]) for s in segments]) for i in range(N_WELLS)])
    theta0 = nominal_theta_top()
    evals = 0

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # theta_top as a factor on the published value: both unknowns O(1) for the solver.
        return x[:3], theta0 * x[3:]

    def residuals(x: np.ndarray) -> np.ndarray:
        nonlocal evals
        evals += 1
        if progress is not None:
            progress.update(1)
        v, th = unpack(x)
        phys = _physics_for(th, v, noise_q, noise_p * 1e3)
        parts = []
        for s in segments:
            q, p = simulate(s, v, phys)
            sl = slice(BURN_IN_ROWS, None)
            parts.append(((q[sl] - s.q_l[sl]) / noise_q).ravel())
            parts.append(((p[sl] - s.p_rh[sl]) / noise_p).ravel())
        r = np.concatenate(parts)
        return np.where(np.isfinite(r), r, 1e3)

    x0 = np.concatenate([NOMINAL_V_O, np.ones(3)])
    sol = least_squares(residuals, x0, bounds=([0.05] * 3 + [0.3] * 3, [1.0] * 3 + [3.0] * 3), x_scale="jac")
    v, th = unpack(sol.x)
    r = sol.fun
    dof = max(1, len(r) - len(sol.x))
    red = float(r @ r / dof)
    # Residuals of a 1 Hz record are not independent (the model's slow errors): the AR(1)
    # factor (1 + rho)/(1 - rho) widens the intervals to the effective number of samples.
    rho = float(np.clip(np.corrcoef(r[:-1], r[1:])[0, 1], 0.0, 0.99))
    jtj = sol.jac.T @ sol.jac
    cov = np.linalg.pinv(jtj) * max(red, 1.0) * (1 + rho) / (1 - rho)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return Fit(
        v_ref=v,
        theta_top=th,
        ci95_v_ref=1.96 * sd[:3],
        ci95_theta_top=1.96 * sd[3:] * theta0,
        noise_q_l=noise_q,
        noise_p_rh_mbar=noise_p * 1e3,
        reduced_chi2=red,
        evaluations=evals,
    )


def rmse(seg: Segment, v_ref: np.ndarray, physics: str) -> tuple[np.ndarray, np.ndarray]:
    """Q_l [L/min] and P_rh [mbar] RMSE per well after the burn-in rows."""
    q, p = simulate(seg, v_ref, physics)
    sl = slice(BURN_IN_ROWS, None)
    eq = np.sqrt(np.nanmean((q[sl] - seg.q_l[sl]) ** 2, axis=0))
    ep = np.sqrt(np.nanmean((p[sl] - seg.p_rh[sl]) ** 2, axis=0)) * 1e3
    return eq, ep


def score(
    rec: Record,
    window_s: tuple[float, float],
    v_ref: np.ndarray,
    fitted: str,
    nominal: str,
    role: str,
    whole_record: bool = True,
) -> dict[str, Any]:
    """One record's scores: Q_l and P_rh RMSE on its window with the published (``nominal``) and
    the fitted physics, against its sensors' noise there; with ``whole_record``, and where the
    record has its valve openings (ground truth, scoring only), over the whole record too.

    The physics files' sensor noise does not enter (the model runs noise-free), so a shipped
    physics file's own text scores as ``fitted``: its stored scores can be recomputed from the
    records (py/offline_train/tests/test_calibrate.py)."""
    seg = segment(rec, window(rec, *window_s))
    before_q, before_p = rmse(seg, NOMINAL_V_O, nominal)
    after_q, after_p = rmse(seg, v_ref, fitted)
    noise_q = np.array([noise_std(seg.q_l[:, i]) for i in range(N_WELLS)])
    noise_p = np.array([noise_std(seg.p_rh[:, i]) for i in range(N_WELLS)]) * 1e3
    entry: dict[str, Any] = {
        "role": role,
        "window_s": list(window_s),
        "q_l_rmse_lpm_nominal": before_q.tolist(),
        "q_l_rmse_lpm_calibrated": after_q.tolist(),
        "q_l_noise_lpm": noise_q.tolist(),
        "p_rh_rmse_mbar_nominal": before_p.tolist(),
        "p_rh_rmse_mbar_calibrated": after_p.tolist(),
        "p_rh_noise_mbar": noise_p.tolist(),
    }
    full = segment(rec, np.arange(len(rec.t_s)), with_truth=True) if whole_record else None
    if full is not None and full.v_scale is not None:
        # Scoring only: the record's applied openings (ground truth) drive the model over
        # the whole record, valve moves included, relative to the reference.
        bq, bp = rmse(full, NOMINAL_V_O, nominal)
        aq, ap = rmse(full, v_ref, fitted)
        entry["whole_record_with_truth_openings"] = {
            "q_l_rmse_lpm_nominal": bq.tolist(),
            "q_l_rmse_lpm_calibrated": aq.tolist(),
            "p_rh_rmse_mbar_nominal": bp.tolist(),
            "p_rh_rmse_mbar_calibrated": ap.tolist(),
        }
    return entry


def nominal_physics(noise_q_l: list[float], noise_p_rh_mbar: list[float]) -> str:
    """The published parameters at the published openings (what ``nominal`` scores use)."""
    return physics_text(list(NOMINAL_V_O), None, list(noise_q_l), list(noise_p_rh_mbar), "nominal")


def seen(table: Path, rec: Record, window_s: tuple[float, float], role: str) -> dict[str, Any]:
    """Provenance of one record: its file, its role, and the seconds of it that were read, as
    [start, end) from the record's first row and in the record's own clock."""
    idx = window(rec, *window_s)
    rel = rec.t_s - rec.t_s[0]
    dt = float(np.median(np.diff(rec.t_s))) if len(rec.t_s) > 1 else 1.0
    entry: dict[str, Any] = {
        "file": table.name,
        "role": role,
        "used_for": "the fit, its scores and the model residual" if role == "fitted" else "scores only",
        "window_s": [round(float(rel[idx[0]]), 3), round(float(rel[idx[-1]] + dt), 3)],
        "record_time_s": [round(float(rec.t_s[idx[0]]), 3), round(float(rec.t_s[idx[-1]] + dt), 3)],
        "rows": len(idx),
    }
    if all(f"well{i}.v_o" in rec.truth for i in (1, 2, 3)):
        # The report's whole-record score (not in this file) reads every row with the record's
        # valve openings, ground truth, for scoring only.
        entry["whole_record_scored_s"] = [0.0, round(float(rel[-1] + dt), 3)]
    return entry


def run(
    tables: list[Path],
    hold_out: list[Path],
    out: Path,
    window_s: tuple[float, float] = (0.0, 240.0),
    report_dir: Path | None = None,
) -> dict[str, Any]:
    """Fit on ``tables``' windows, score on ``hold_out``, write the physics file (and a report)."""
    from tqdm import tqdm

    if not tables:
        raise ValueError("calibrate: give at least one table to fit on")
    overlap = {t.resolve() for t in tables} & {h.resolve() for h in hold_out}
    if overlap:
        raise ValueError(f"calibrate: {sorted(map(str, overlap))} both fitted on and held out")
    fit_recs = [read_record(t) for t in tables]
    held = [read_record(h) for h in hold_out]
    segs = [segment(r, window(r, *window_s)) for r in fit_recs]
    with tqdm(desc="calibrate (model runs)", unit="run") as bar:
        f = fit(segs, bar)
    nominal = nominal_physics(list(f.noise_q_l), list(f.noise_p_rh_mbar))
    fitted = _physics_for(f.theta_top, f.v_ref, f.noise_q_l, f.noise_p_rh_mbar)
    scores = {
        r.name: score(r, window_s, f.v_ref, fitted, nominal, "held_out" if r in held else "fitted")
        for r in fit_recs + held
    }
    fit_table = {
        "method": "weighted least squares (scipy.optimize.least_squares), per-sample residuals scaled by sensor noise",
        "fitted_on": [t.name for t in tables],
        "held_out": [h.name for h in hold_out],
        "window_s": list(window_s),
        # Which records, and which seconds of each, this file saw (issue 28), per record.
        "seen": {
            r.name: seen(t, r, window_s, "held_out" if r in held else "fitted")
            for t, r in zip(tables + hold_out, fit_recs + held, strict=True)
        },
        "parameters": "reference_v_o[i] (theta_res at its published value), plant.wells[i].theta_top_m2",
        "reference_v_o_ci95": f.ci95_v_ref.tolist(),
        "theta_top_m2_ci95": f.ci95_theta_top.tolist(),
        "reduced_chi2": f.reduced_chi2,
        "model_runs": f.evaluations,
        "scores": {k: {kk: vv for kk, vv in v.items() if not isinstance(vv, dict)} for k, v in scores.items()},
    }
    text = physics_text(
        list(f.v_ref),
        list(f.theta_top),
        list(f.noise_q_l),
        list(f.noise_p_rh_mbar),
        f"fitted to {len(tables)} record(s) ({', '.join(t.name for t in tables)}), "
        f"window {window_s[0]:g}..{window_s[1]:g} s",
        fit_table,
        residual=(
            [_rms([scores[r.name]["q_l_rmse_lpm_calibrated"][i] for r in fit_recs]) for i in range(N_WELLS)],
            [_rms([scores[r.name]["p_rh_rmse_mbar_calibrated"][i] for r in fit_recs]) for i in range(N_WELLS)],
        ),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    report = {
        "physics_file": str(out),
        "reference_v_o": f.v_ref.tolist(),
        "reference_v_o_ci95": f.ci95_v_ref.tolist(),
        "theta_top_m2": f.theta_top.tolist(),
        "theta_top_m2_ci95": f.ci95_theta_top.tolist(),
        "theta_top_m2_nominal": nominal_theta_top().tolist(),
        "sensor_noise": {"q_l_lpm": f.noise_q_l.tolist(), "p_rh_mbar": f.noise_p_rh_mbar.tolist()},
        "reduced_chi2": f.reduced_chi2,
        "records": scores,
    }
    if report_dir is not None:
        import json

        report_dir.mkdir(parents=True, exist_ok=True)
        (report_dir / "calibration.json").write_text(json.dumps(report, indent=2))
        if held:
            figure(held[0], f.v_ref, fitted, nominal, window_s, report_dir / "calibration.png")
    return report


def figure(
    rec: Record, v_ref: np.ndarray, fitted: str, nominal: str, window_s: tuple[float, float], path: Path
) -> None:
    """Measured Q_l and P_rh of a held-out record against the nominal and the fitted model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    full = segment(rec, np.arange(len(rec.t_s)), with_truth=True)
    t = rec.t_s - rec.t_s[0]
    qn, pn = simulate(full, NOMINAL_V_O, nominal)
    qf, pf = simulate(full, v_ref, fitted)
    fig, ax = plt.subplots(2, 3, figsize=(13, 6), sharex=True)
    for i in range(N_WELLS):
        for row, (meas, a, b, unit, k) in enumerate(
            [
                (full.q_l[:, i], qn[:, i], qf[:, i], "Q_l [L/min]", 1.0),
                (full.p_rh[:, i], pn[:, i], pf[:, i], "P_rh [mbar g]", 1e3),
            ]
        ):
            off = 0.0 if row == 0 else 1.01325 * 1e3
            x = ax[row, i]
            x.plot(t, meas * k - off, ".", ms=2, color="0.6", label="measured")
            x.plot(t, a * k - off, color="tab:red", lw=1, label="published parameters")
            x.plot(t, b * k - off, color="tab:blue", lw=1.2, label="calibrated")
            x.axvspan(*window_s, color="tab:green", alpha=0.08, label="calibration window")
            x.set_ylabel(unit)
            if row == 0:
                x.set_title(f"well {i + 1}")
            if row == 1:
                x.set_xlabel("t [s]")
    ax[0, 0].legend(fontsize=7)
    truth = " (after the window: the record's valve openings, scoring only)" if full.v_scale is not None else ""
    fig.suptitle(f"held-out record {rec.name}{truth}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _rms(v: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(v))))


def window_arg(text: str) -> tuple[float, float]:
    """``START:END`` seconds."""
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError as e:
        raise ValueError(f"--window-s {text!r}: expected START:END in seconds, e.g. 0:240") from e
    if not (0 <= a < b):
        raise ValueError(f"--window-s {text!r}: need 0 <= START < END")
    return a, b


def print_report(r: dict[str, Any]) -> None:
    """The fit and the per-record errors as a table."""
    print(f"wrote {r['physics_file']}  (reduced chi2 {r['reduced_chi2']:.2f})")
    for i in range(N_WELLS):
        print(
            f"  well {i + 1}: reference v_o {r['reference_v_o'][i]:.4f} +- {r['reference_v_o_ci95'][i]:.4f}, "
            f"theta_top {r['theta_top_m2'][i]:.4e} +- {r['theta_top_m2_ci95'][i]:.1e} m2 "
            f"(published {r['theta_top_m2_nominal'][i]:.4e})"
        )
    print("record                      role      well  Q_l RMSE nominal -> calibrated (noise) [L/min]   P_rh [mbar]")
    for name, e in r["records"].items():
        for i in range(N_WELLS):
            print(
                f"{name:<28}{e['role']:<10}{i + 1:>4}  {e['q_l_rmse_lpm_nominal'][i]:6.3f} -> "
                f"{e['q_l_rmse_lpm_calibrated'][i]:6.3f} ({e['q_l_noise_lpm'][i]:.3f}, "
                f"x{e['q_l_rmse_lpm_calibrated'][i] / e['q_l_noise_lpm'][i]:.2f})"
                f"        {e['p_rh_rmse_mbar_nominal'][i]:5.2f} -> {e['p_rh_rmse_mbar_calibrated'][i]:5.2f} "
                f"({e['p_rh_noise_mbar'][i]:.2f})"
            )
