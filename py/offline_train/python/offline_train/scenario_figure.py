"""The paper's scenario figure from a ``scenario`` run folder (``python -m offline_train
scenario-figure --run DIR``).

Reads what the Rust ``scenario`` runner writes (docs/SCENARIOS.md):

- ``trace.csv``: one row per sample; ``seq,t_s,posterior_version,p_pump_bar``, then
  ``well{i}_q_g_slpm,truth_well{i}_v_o`` for i = 1..3 (the valve opening is the virtual
  plant's ground truth, empty from a real rig), then for every target ``T`` of the posterior
  (prefix ``P`` = ``T`` with ``.`` -> ``_``) ``P_measured,P_mean,P_lower,P_upper,P_frozen,
  P_z,P_threshold``; an empty cell is "not available";
- ``events.json``: ``{"schema_version": 1, "events": [{"seq", "t_s", "kind", "text", ...}]}``;
- ``scorecard.json``: ``scenario``, ``well`` (the degraded well, or null: plot well 1) and
  ``fault_t_s`` (or null).

and draws, on one time axis: the disturbance (the true v_o of the well, labelled as ground
truth: the twin never sees it), every target of that well (the measured Q_l and P_rh of the
sensor-only twin: band, twin mean, measurement, frozen model) and the tracker counts Z
against their thresholds, with the drift / retrain / swap events on every row and the fault
shaded.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

TARGET_COLUMNS = ("measured", "mean", "lower", "upper", "frozen", "z", "threshold")

# kind -> (label, colour, line style); other kinds (source_identified, note, ...) are not drawn.
EVENT_STYLE = {
    "drift": ("drift detected", "tab:red", ":"),
    "retrain_requested": ("retrain requested", "tab:orange", "--"),
    "swapped": ("posterior swapped", "tab:green", "-"),
    "rejected": ("push rejected", "0.3", "-."),
    "failed": ("retrain failed", "0.3", "-."),
}


def trace_header(path: Path) -> list[str]:
    """The column names of ``trace.csv``."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (the scenario runner writes it)")
    with path.open(newline="") as f:
        header = next(csv.reader(f), None)
    if not header:
        raise ValueError(f"{path}: empty, expected a header row")
    return [h.strip() for h in header]


def well_targets(header: list[str], well: int) -> list[str]:
    """Column prefixes of the targets of ``well`` (``well1_q_l_lpm``), in trace order."""
    return [h[: -len("_measured")] for h in header if h.startswith(f"well{well}_") and h.endswith("_measured")]


# Axis labels of the targets the twins predict: (name, unit).
TARGET_LABELS = {
    "q_l_lpm": ("Q_l", "L/min"),
    "p_rh_bar": ("P_rh", "bar a"),
    "m_g_kg": ("m_g", "kg"),
    "m_l_kg": ("m_l", "kg"),
}


def read_trace(path: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """The named columns of ``trace.csv`` as float arrays (NaN for empty cells)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (the scenario runner writes it)")
    with path.open(newline="") as f:
        rows = csv.reader(f)
        header = next(rows, None)
        if not header:
            raise ValueError(f"{path}: empty, expected a header row")
        index = {name.strip(): i for i, name in enumerate(header)}
        for c in columns:
            if c not in index:
                raise ValueError(
                    f"{path}: missing column '{c}' (has {len(header)} columns: {', '.join(header[:8])}, ...)"
                )
        want = [(c, index[c]) for c in columns]
        out: dict[str, list[float]] = {c: [] for c in columns}
        for line_no, row in enumerate(rows, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise ValueError(f"{path}: line {line_no} has {len(row)} cells, the header {len(header)}")
            for c, i in want:
                cell = row[i].strip()
                if cell == "":
                    out[c].append(math.nan)
                    continue
                try:
                    out[c].append(float(cell))
                except ValueError:
                    raise ValueError(f"{path}: line {line_no}, column '{c}': not a number: {cell!r}") from None
    data = {c: np.asarray(v, dtype=np.float64) for c, v in out.items()}
    if len(data["t_s"]) == 0:
        raise ValueError(f"{path}: no samples after the header")
    return data


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (the scenario runner writes it)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON: {e}") from e


def _num(v: Any, path: Path, where: str, optional: bool = False) -> float | None:
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{path}: field '{where}': expected a number{' or null' if optional else ''}, got {v!r}")
    return float(v)


def read_events(path: Path) -> list[dict[str, Any]]:
    doc = _read_json(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("events"), list):
        raise ValueError(f"{path}: field 'events': expected a list of events")
    if doc.get("schema_version") != 1:
        raise ValueError(f"{path}: field 'schema_version': expected 1, got {doc.get('schema_version')!r}")
    out = []
    for i, e in enumerate(doc["events"]):
        if not isinstance(e, dict):
            raise ValueError(f"{path}: field 'events[{i}]': expected an object")
        if not isinstance(e.get("kind"), str):
            raise ValueError(f"{path}: field 'events[{i}].kind': expected a string, got {e.get('kind')!r}")
        t = _num(e.get("t_s"), path, f"events[{i}].t_s")
        out.append({"t_s": t, "kind": e["kind"], "text": str(e.get("text", ""))})
    return out


def read_scorecard(path: Path) -> tuple[str, int | None, float | None]:
    doc = _read_json(path)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected an object")
    for f in ("scenario", "well", "fault_t_s"):
        if f not in doc:
            raise ValueError(f"{path}: missing field '{f}'")
    if not isinstance(doc["scenario"], str):
        raise ValueError(f"{path}: field 'scenario': expected a string, got {doc['scenario']!r}")
    well = doc["well"]
    if well is not None and (isinstance(well, bool) or not isinstance(well, int) or well < 1):
        raise ValueError(f"{path}: field 'well': expected a well number >= 1 or null, got {well!r}")
    fault = _num(doc["fault_t_s"], path, "fault_t_s", optional=True)
    return doc["scenario"], well, fault


def scenario_figure(run: str | Path, out: str | Path | None = None) -> Path:
    """Draw ``run/scenario.png`` (or ``out``); return its path."""
    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: no such run folder")
    name, well, fault_t = read_scorecard(run / "scorecard.json")
    events = read_events(run / "events.json")
    w = well or 1
    header = trace_header(run / "trace.csv")
    pre = well_targets(header, w)
    if not pre:
        raise ValueError(f"{run / 'trace.csv'}: no target columns of well {w} (well{w}_*_measured)")
    truth = f"truth_well{w}_v_o"
    cols = ["seq", "t_s", "posterior_version"] + ([truth] if truth in header else [])
    cols += [f"{p}_{c}" for p in pre for c in TARGET_COLUMNS]
    tr = read_trace(run / "trace.csv", cols)

    t = tr["t_s"]
    span = float(np.nanmax(t) - np.nanmin(t))
    scale, unit = (3600.0, "h") if span > 2 * 3600 else (1.0, "s")
    x = t / scale

    ratios = [1.0] + [2.0] * len(pre) + [1.3]
    fig, axes = plt.subplots(
        len(ratios), 1, figsize=(10, 2.6 * len(ratios)), sharex=True, gridspec_kw={"height_ratios": ratios}
    )
    ax_v, ax_z, target_axes = axes[0], axes[-1], axes[1:-1]
    v = tr.get(truth)
    if v is not None and np.isfinite(v).any():
        ax_v.plot(x, v, color="k", lw=1.2, label=f"v_o,{w} (ground truth, scoring only)")
    else:
        ax_v.text(0.5, 0.5, "no ground truth (sensors only)", ha="center", va="center", transform=ax_v.transAxes)
    ax_v.set_ylabel(f"v_o,{w} [1]")
    ax_v.set_title("disturbance: reservoir valve opening (ground truth, unseen by the twin)", fontsize=10, loc="right")

    for ax, p in zip(target_axes, pre, strict=True):
        short, unit_y = TARGET_LABELS.get(p.split("_", 1)[1], (p, ""))
        lo, hi = tr[f"{p}_lower"], tr[f"{p}_upper"]
        ax.fill_between(x, lo, hi, color="tab:blue", alpha=0.25, lw=0, label="twin band")
        ax.plot(x, tr[f"{p}_measured"], color="k", lw=0.6, label="measured")
        ax.plot(x, tr[f"{p}_frozen"], color="tab:purple", lw=1.0, ls="--", label="frozen model")
        ax.plot(x, tr[f"{p}_mean"], color="tab:blue", lw=1.2, label="twin mean", zorder=3)
        ax.ticklabel_format(axis="y", style="plain", useOffset=False)
        ax.set_ylabel(f"{short},{w} [{unit_y}]")
        ax.set_title(f"well {w} {short}", fontsize=10, loc="right")

    colours = ["tab:blue", "tab:brown", "tab:green", "tab:red"]
    for p, colour in zip(pre, colours, strict=False):
        short = TARGET_LABELS.get(p.split("_", 1)[1], (p, ""))[0]
        ax_z.step(x, tr[f"{p}_z"], where="post", color=colour, lw=1.0, label=f"Z {short}")
        ax_z.step(x, tr[f"{p}_threshold"], where="post", color=colour, lw=0.8, ls="--", label=f"threshold {short}")
    ax_z.set_ylabel("Z [1]")
    ax_z.set_title("tracker: samples outside the band in the moving horizon", fontsize=10, loc="right")
    ax_z.set_xlabel(f"plant time [{unit}]")

    drawn: set[str] = set()
    for ax in axes:
        if fault_t is not None:
            ax.axvspan(fault_t / scale, x[-1], color="tab:red", alpha=0.06, lw=0, label="after the fault")
        for e in events:
            style = EVENT_STYLE.get(e["kind"])
            if style is None:
                continue
            label, colour, ls = style
            ax.axvline(e["t_s"] / scale, color=colour, ls=ls, lw=1.0, label=label)
            drawn.add(label)
        ax.grid(alpha=0.3)

    # One legend per data row (its own lines) and one for the markers, from the first row.
    for ax in (target_axes[0], ax_z):
        h, lab = ax.get_legend_handles_labels()
        keep = {lb: hh for hh, lb in zip(h, lab, strict=True) if lb not in drawn and lb != "after the fault"}
        ax.legend(keep.values(), keep.keys(), fontsize=8, loc="upper left", ncol=4)
    h, lab = ax_v.get_legend_handles_labels()
    marks = {lb: hh for hh, lb in zip(h, lab, strict=True)}
    ax_v.legend(marks.values(), marks.keys(), fontsize=8, loc="lower left", ncol=3)

    fault_txt = "no fault" if fault_t is None else f"fault on well {w} at {fault_t / scale:g} {unit}"
    fig.suptitle(f"Scenario {name}: {fault_txt}")
    fig.tight_layout()
    out = run / "scenario.png" if out is None else Path(out)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out
