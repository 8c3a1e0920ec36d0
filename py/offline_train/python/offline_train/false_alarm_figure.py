"""The trade-off figure of ``sensitivity batch`` (``python -m offline_train false-alarm-figure
--run DIR``): false alarms per 24 h of no-fault plant time against the detection delay, for
every band level and tracker setting, with the chosen default and the paper's (MH 100,
sensitivity 1) marked.

Reads ``DIR/false_alarm.json`` (``gaslift_twin::false_alarm::BatchReport``) and writes
``DIR/false_alarm.png``. Left: the mean detection delay over the fault scenarios against the
false-alarm rate (a setting with no false alarm sits on the floor line, at the rate one alarm
in the whole no-fault time would give); right: the average run length's 95 % lower bound
against the sensitivity, one line per band level, at the chosen MH.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def _load(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (run `sensitivity batch` first)")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON: {e}") from e
    if not isinstance(doc, dict) or doc.get("schema_version") != 1:
        raise ValueError(f"{path}: field 'schema_version': expected 1, got {doc.get('schema_version')!r}")
    if not isinstance(doc.get("settings"), list) or not doc["settings"]:
        raise ValueError(f"{path}: field 'settings': expected a non-empty list")
    return doc


def false_alarm_figure(run: str | Path, out: str | Path | None = None) -> Path:
    """Draw ``run/false_alarm.png`` (or ``out``); return its path."""
    run = Path(run)
    doc = _load(run / "false_alarm.json")
    settings = doc["settings"]
    days = float(doc["nofault_days"])
    floor = 1.0 / max(days, 1e-9)
    levels = sorted({(s["noise_k"], s["level"]) for s in settings})
    mhs = sorted({s["mh"] for s in settings})
    markers = dict(zip(mhs, "osD^v<>p", strict=False))
    cmap = plt.get_cmap("viridis")
    colour = {lv: cmap(i / max(1, len(levels) - 1)) for i, lv in enumerate(levels)}

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    for s in settings:
        if s["mean_delay_s"] is None:
            continue
        lv = (s["noise_k"], s["level"])
        fa = max(s["false_alarms_per_24h"], floor * 0.5)
        ax.scatter(s["mean_delay_s"], fa, color=colour[lv], marker=markers[s["mh"]], s=22, alpha=0.8)
    for lv in levels:
        ax.scatter([], [], color=colour[lv], marker="o", label=f"band {lv[1]} (noise_k {lv[0]:.2f})")
    for mh in mhs:
        ax.scatter([], [], color="0.4", marker=markers[mh], label=f"MH {mh}")

    def mark(s: dict[str, Any] | None, text: str, colour_: str) -> None:
        if s is None or s["mean_delay_s"] is None:
            return
        fa = max(s["false_alarms_per_24h"], floor * 0.5)
        ax.scatter(s["mean_delay_s"], fa, s=160, facecolors="none", edgecolors=colour_, linewidths=2)
        ax.annotate(
            f"{text}: MH {s['mh']}, sens {s['sensitivity']}",
            (s["mean_delay_s"], fa),
            textcoords="offset points",
            xytext=(8, 8),
            color=colour_,
            fontsize=9,
        )

    mark(doc.get("chosen"), "chosen", "tab:red")
    mark(doc.get("paper"), "paper", "tab:orange")
    ax.axhline(floor * 0.5, color="0.5", lw=0.8, ls=":")
    ax.text(ax.get_xlim()[0], floor * 0.55, f"  no false alarm in {days:.0f} days", fontsize=8, color="0.4")
    ax.set_yscale("log")
    ax.set_xscale("log")
    ax.set_xlabel("mean detection delay over the fault scenarios [s]")
    ax.set_ylabel("false alarms per 24 h (no fault, noise, operator moves)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("false alarms vs detection delay, every setting", fontsize=10)

    chosen_mh = (doc.get("chosen") or {}).get("mh", mhs[len(mhs) // 2])
    for lv in levels:
        rows = sorted(
            (s for s in settings if s["mh"] == chosen_mh and (s["noise_k"], s["level"]) == lv),
            key=lambda s: s["sensitivity"],
        )
        if rows:
            ax2.plot(
                [s["sensitivity"] for s in rows],
                [s["arl_days_lower95"] for s in rows],
                marker="o",
                color=colour[lv],
                label=f"band {lv[1]}",
            )
    ax2.axhline(30.0, color="tab:red", ls="--", lw=1, label="30 days")
    ax2.set_yscale("log")
    ax2.set_xlabel(f"sensitivity (MH {chosen_mh})")
    ax2.set_ylabel("ARL to a false alarm, 95 % lower bound [days]")
    ax2.grid(alpha=0.3, which="both")
    ax2.legend(fontsize=8)
    ax2.set_title(f"measured on {days:.0f} no-fault days; bound limited by the days run", fontsize=10)
    fig.suptitle(f"False-alarm analysis of {Path(doc['model']).name} (v{doc['posterior_version']})")
    fig.tight_layout()
    out = run / "false_alarm.png" if out is None else Path(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
