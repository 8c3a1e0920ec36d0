"""river's ADWIN and Page-Hinkley on the sequential test's own residual streams (issue #25 item 2).

``sensitivity batch --streams`` writes, per run, the standardised anchored residual
``z = (r - mu) / sigma`` exactly as the project's CUSUM took it (NaN where it took none: the
operator-move gate, the warm-up, a flagged reading), and the CUSUM's alarm times. This runs
river's drift detectors on the same samples, scores every detector by the rule of
docs/DETECTION.md (ARL lower 95 % bound >= 30 days from the no-fault count, no alarm in the
stressed run; then the most fault runs detected, then the shortest mean delay), and puts them in
one table with the band's count at the shipped tracker and the CUSUM, read from the batch's
``false_alarm.json``. A stretch after a hold starts a fresh detector, as the CUSUM's statistics
restart at zero there; otherwise each detector runs as river ships it (its own reset after a
drift).
"""

from __future__ import annotations

import json
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2
from tqdm.auto import tqdm

INDEX_SCHEMA = 1
DAY_S = 86_400.0


@dataclass(frozen=True)
class Setting:
    detector: str
    params: tuple[tuple[str, float], ...]

    @property
    def label(self) -> str:
        return f"{self.detector}(" + ", ".join(f"{k}={v:g}" for k, v in self.params) + ")"

    def make(self) -> Any:
        from river import drift

        kw = dict(self.params)
        if self.detector == "ADWIN":
            return drift.ADWIN(**kw)
        if self.detector == "PageHinkley":
            return drift.PageHinkley(mode="both", **kw)
        raise ValueError(f"unknown detector {self.detector!r}")


# river's defaults are ADWIN(delta=0.002) and PageHinkley(delta=0.005, threshold=50); the grid
# spans them and the CUSUM's own scale (kappa 1, h 16 sigma on a unit-variance z).
GRID = (
    Setting("ADWIN", (("delta", 2e-3),)),
    Setting("ADWIN", (("delta", 1e-5),)),
    Setting("ADWIN", (("delta", 1e-8),)),
    Setting("PageHinkley", (("delta", 0.5), ("threshold", 16.0))),
    Setting("PageHinkley", (("delta", 1.0), ("threshold", 16.0))),
    Setting("PageHinkley", (("delta", 1.0), ("threshold", 50.0))),
    Setting("PageHinkley", (("delta", 0.005), ("threshold", 50.0))),
)


def poisson_upper95(n: int) -> float:
    """One-sided 95 % upper bound of a Poisson mean after ``n`` events (as the Rust batch)."""
    return float(chi2.ppf(0.95, 2 * (n + 1)) / 2.0)


def load_index(run: Path) -> dict[str, Any]:
    path = run / "streams" / "index.json"
    try:
        idx = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise SystemExit(f"{path}: missing (run `sensitivity batch --streams --out {run}` first)") from e
    if idx.get("schema_version") != INDEX_SCHEMA:
        raise SystemExit(f"{path}: schema_version {idx.get('schema_version')!r}, this reads {INDEX_SCHEMA}")
    for i, r in enumerate(idx["runs"]):
        for k in ("label", "kind", "samples", "file", "cusum_alarms_t_s"):
            if k not in r:
                raise SystemExit(f"{path}: runs[{i}].{k}: missing")
    return idx


def stream(run: Path, idx: dict[str, Any], entry: dict[str, Any]) -> np.ndarray:
    n_t = len(idx["targets"])
    path = run / "streams" / entry["file"]
    z = np.fromfile(path, dtype="<f4")
    if z.size != entry["samples"] * n_t:
        raise SystemExit(f"{path}: {z.size} values, the index says {entry['samples']} samples x {n_t} targets")
    return z.reshape(entry["samples"], n_t)


def alarms_in(setting: Setting, col: np.ndarray, dt_s: float) -> list[float]:
    """Alarm times [s] of one detector on one target's stream."""
    out: list[float] = []
    det = None
    for k, x in enumerate(col.tolist()):
        if x != x:  # NaN: the CUSUM took no residual here (held)
            det = None
            continue
        if det is None:
            det = setting.make()
        det.update(x)
        if det.drift_detected:
            out.append(k * dt_s)
    return out


def _job(args: tuple[str, int, int, int]) -> tuple[int, int, list[float]]:
    run_s, run_i, setting_i, target_i = args
    run = Path(run_s)
    idx = load_index(run)
    col = np.ascontiguousarray(stream(run, idx, idx["runs"][run_i])[:, target_i])
    return setting_i, run_i, alarms_in(GRID[setting_i], col, float(idx["dt_s"]))


def score(idx: dict[str, Any], alarms_of_run: list[list[float]]) -> dict[str, Any]:
    """The rule's figures for one detector from its alarm times per run."""
    nofault_days = sum(r["simulated_s"] for r in idx["runs"] if r["kind"] == "nofault") / DAY_S
    fa = stress = 0
    delays: dict[str, list[float | None]] = {}
    for r, al in zip(idx["runs"], alarms_of_run, strict=True):
        if r["kind"] == "nofault":
            fa += len(al)
        elif r["kind"] == "stress":
            stress += len(al)
        else:
            f = r["fault_t_s"]
            fa += sum(1 for t in al if t < f)
            hit = min((t for t in al if t >= f), default=None)
            delays.setdefault(r["label"].split("/")[0], []).append(None if hit is None else hit - f)
    got = [d for v in delays.values() for d in v if d is not None]
    n_runs = sum(len(v) for v in delays.values())
    return {
        "false_alarms": fa,
        "nofault_days": nofault_days,
        "arl_days_lower95": nofault_days / poisson_upper95(fa),
        "stress_false_alarms": stress,
        "detected": len(got),
        "fault_runs": n_runs,
        "mean_delay_s": (sum(got) / len(got)) if got else None,
        "delays_s": delays,
    }


def meets(s: dict[str, Any], min_arl_days: float) -> bool:
    return s["arl_days_lower95"] >= min_arl_days and s["stress_false_alarms"] == 0


def compare(run: Path, workers: int = 2, min_arl_days: float = 30.0) -> dict[str, Any]:
    idx = load_index(run)
    n_t = len(idx["targets"])
    jobs = [(str(run), ri, si, ti) for si in range(len(GRID)) for ri in range(len(idx["runs"])) for ti in range(n_t)]
    # Longest first: the 30-day runs, so that the pool ends together.
    jobs.sort(key=lambda j: -idx["runs"][j[1]]["samples"])
    per: list[list[list[float]]] = [[[] for _ in idx["runs"]] for _ in GRID]
    total = sum(idx["runs"][j[1]]["samples"] for j in jobs)
    with (
        tqdm(total=total, desc="river detectors", unit="sample", unit_scale=True) as bar,
        ProcessPoolExecutor(workers) as pool,
    ):
        for (si, ri, al), j in zip(pool.map(_job, jobs), jobs, strict=True):
            per[si][ri].extend(al)
            bar.update(idx["runs"][j[1]]["samples"])
    rows = []
    for si, st in enumerate(GRID):
        s = score(idx, [sorted(a) for a in per[si]])
        rows.append({"detector": st.label, **s})
    cusum = score(idx, [sorted(r["cusum_alarms_t_s"]) for r in idx["runs"]])
    cusum["detector"] = f"CUSUM (ours; L {idx['gain']:g}, kappa {idx['kappa']:g}, h {idx['h']:g})"
    band = None
    fa_path = run / "false_alarm.json"
    if fa_path.exists():
        sh = json.loads(fa_path.read_text()).get("shipped")
        if sh:
            got = [d for v in sh["delays_s"].values() for d in v if d is not None]
            band = {
                "detector": f"band count (shipped tracker, MH {sh['mh']}, sensitivity {sh['sensitivity']})",
                "false_alarms": sh["false_alarms"],
                "nofault_days": sh["nofault_days"],
                "arl_days_lower95": sh["arl_days_lower95"],
                "stress_false_alarms": sh["stress_false_alarms"],
                "detected": len(got),
                "fault_runs": sum(len(v) for v in sh["delays_s"].values()),
                "mean_delay_s": (sum(got) / len(got)) if got else None,
                "delays_s": sh["delays_s"],
            }
    eligible = [r for r in rows if meets(r, min_arl_days)]
    best = min(
        eligible,
        key=lambda r: (-r["detected"], r["mean_delay_s"] if r["mean_delay_s"] is not None else math.inf),
        default=None,
    )
    return {
        "schema_version": 1,
        "rule": f"ARL lower 95 % bound >= {min_arl_days:g} days, no stressed alarm; then most detected, "
        "then the shortest mean delay",
        "stream": idx["what"],
        "river_best": None if best is None else best["detector"],
        "rows": ([band] if band else []) + [cusum] + rows,
    }


def table(rep: dict[str, Any]) -> str:
    lines = [
        f"{'detector':58s} {'alarms':>6} {'ARL_lo95':>8} {'stress':>6} {'detected':>9} {'mean_delay':>10}",
    ]
    for r in rep["rows"]:
        d = r["mean_delay_s"]
        mark = "  <- river's best by the rule" if r["detector"] == rep["river_best"] else ""
        lines.append(
            f"{r['detector']:58s} {r['false_alarms']:>6} {r['arl_days_lower95']:>8.1f} {r['stress_false_alarms']:>6} "
            f"{r['detected']:>4}/{r['fault_runs']:<4} {'-' if d is None else f'{d:.0f} s':>10}{mark}"
        )
    lines.append("per fault, delays [s] by seed:")
    faults = sorted({f for r in rep["rows"] for f in r["delays_s"]})
    for f in faults:
        cells = []
        for r in rep["rows"]:
            v = r["delays_s"].get(f, [])
            cells.append(",".join("-" if d is None else f"{d:.0f}" for d in v))
        lines.append(f"  {f:26s} " + " | ".join(cells))
    lines.append("  (columns: " + " | ".join(r["detector"].split(" (")[0] for r in rep["rows"]) + ")")
    return "\n".join(lines)


def main(run: Path, workers: int) -> int:
    rep = compare(run, workers)
    (run / "detectors.json").write_text(json.dumps(rep, indent=1))
    print(table(rep))
    print(f"written: {run / 'detectors.json'}")
    return 0
