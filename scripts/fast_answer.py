#!/usr/bin/env python3
"""The fast answer to a drift the estimator cannot name (issue #25 item 4), measured.

Runs each fault file twice through the whole loop (`scenario`, lockstep, the trainer and the
optimiser on): with the twin's defaults (a first retraining on the 400 samples since the drift,
refined at 1200 and 3600; several wells named at once are "unknown") and as the twin was before
(the paper's wait, `--data-wait-samples 5000 --refine-samples none`, and the estimator's answer
taken whatever it names, `--common-cause-wells 0`), then prints one table. Scoring only: it reads the runs' scorecards and decisions (the
fault time comes from the scenario file), never anything the twin used.

    cargo build --release --bin scenario
    python3 scripts/fast_answer.py [--out DIR] [--duration S] [--modes fast,paper] [FILE ...]
    # the default six files, both modes: about 25 min on 2 cores
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import subprocess
import sys
from pathlib import Path

DEFAULT = [
    "scenarios/faults/choke_restriction.toml",
    "scenarios/faults/choke_scaling.toml",
    "scenarios/faults/productivity_loss.toml",
    "scenarios/faults/production_hydrate.toml",
    "scenarios/faults/bsw_increase.toml",
    "scenarios/faults/choke_and_drift.toml",
]
MODES = {
    "fast": [],
    "paper": [
        "--data-wait-samples",
        "5000",
        "--refine-samples",
        "none",
        "--common-cause-wells",
        "0",
    ],
}


def run(file: str, mode: str, out: Path, duration: float | None) -> Path:
    d = out / f"{Path(file).stem}_{mode}"
    if not (d / "scorecard.json").exists():
        cmd = [
            "target/release/scenario",
            file,
            "--out",
            str(d),
            "--optimizer",
            "on",
            "--no-figure",
            *MODES[mode],
        ]
        cmd += [] if duration is None else ["--duration", f"{duration:g}"]
        print(" ".join(cmd), file=sys.stderr, flush=True)
        with open(out / f"{d.name}.log", "w") as log:
            subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT)
    return d


def row(d: Path) -> dict:
    s = json.loads((d / "scorecard.json").read_text())
    fault = s.get("fault_t_s")
    det = s.get("detection_delay_s")
    decisions = json.loads((d / "decisions.json").read_text())
    after = [x for x in decisions if fault is not None and x["seq"] >= fault]
    # "at the optimum" is a decision to stay; every other hold is the optimiser not deciding.
    held = [
        x
        for x in after
        if x["reason"].startswith("held") and "at the optimum" not in x["reason"]
    ]
    events = json.loads((d / "events.json").read_text())["events"]
    process = sum(
        1
        for e in events
        if "samples of process data" in e["text"] and "-> swapped" in e["text"]
    )
    rec = s.get("recovery_time_s")
    w = s.get("well")
    cov = [
        v
        for k, v in (s.get("coverage_after_swap") or {}).items()
        if w is None or k.startswith(f"well{w}.")
    ]
    opt = s.get("optimizer") or {}
    swap_t = [x["t_s"] for x in s.get("swaps") or []]
    return {
        "hour_coverage": hour_coverage(d, swap_t, w),
        "trainings": trainings(d),
        "width_after_swaps": widths(
            d, fault, [x["t_s"] for x in s.get("swaps") or []], w
        ),
        "detected_s": det,
        "swaps": len(s.get("swaps") or []),
        "process_swaps": process,
        "first_swap_after_detection_s": (s["swaps"][0]["t_s"] - fault - det)
        if s.get("swaps") and det
        else None,
        "recovered_after_detection_s": None
        if rec is None or det is None
        else (0.0 if rec == 0 else rec - det),
        "coverage_after_swap_min": min(cov) if cov else None,
        "held_share": len(held) / len(after) if after else None,
        "gain_captured": (opt.get("twin") or {}).get("gain_captured"),
        "retrain_wall_s": [
            round(x["retrain_wall_s"] or 0, 1) for x in s.get("swaps") or []
        ],
    }


def widths(
    d: Path, fault: float | None, swaps: list[float], well: int | None
) -> list[float]:
    """Per swap, the faulted well's band width from 300 s after it to the next swap, over its
    width in the 600 s before the fault (the largest ratio of its targets)."""
    if fault is None or well is None or not swaps:
        return []
    with open(d / "trace.csv") as f:
        rows = list(csv.DictReader(f))
    targets = [
        c[: -len("_lower")]
        for c in rows[0]
        if c.startswith(f"well{well}_") and c.endswith("_lower")
    ]

    def mean_width(t: str, lo: float, hi: float) -> float | None:
        w = [
            float(r[f"{t}_upper"]) - float(r[f"{t}_lower"])
            for r in rows
            if lo <= float(r["t_s"]) < hi and r[f"{t}_lower"] and r[f"{t}_upper"]
        ]
        return sum(w) / len(w) if w else None

    out = []
    ends = [*swaps[1:], float("inf")]
    for a, b in zip(swaps, ends, strict=True):
        ratios = []
        for t in targets:
            before, after = mean_width(t, fault - 600, fault), mean_width(t, a + 300, b)
            if before and after:
                ratios.append(after / before)
        if ratios:
            out.append(round(max(ratios), 2))
    return out


TRAINED = re.compile(
    r"^\[retrain (?P<id>\S+)\] (?P<net>\S+): fine-tune .*prediction R-hat median (?P<rhat>[\d.]+|nan).*"
    r"epistemic share (?P<epi>[\d.]+)% \((?P<rows>\d+) training rows\)"
)


def trainings(d: Path) -> list[str]:
    """Per retraining, from the trainer's log: training rows, the largest epistemic share of the
    band and the largest prediction R-hat (arviz, median over the rows) of its networks."""
    per: dict[str, list[tuple[int, float, float]]] = {}
    log = d / "trainer.log"
    for line in log.read_text().splitlines() if log.exists() else []:
        m = TRAINED.match(line)
        if m:
            per.setdefault(m["id"], []).append(
                (int(m["rows"]), float(m["epi"]), float(m["rhat"]))
            )
    return [
        f"{max(r for r, _, _ in v)} rows, epi {max(e for _, e, _ in v):.1f} %, R-hat {max(h for _, _, h in v):.2f}"
        for v in per.values()
    ]


def hour_coverage(d: Path, swaps: list[float], well: int | None) -> float | None:
    """The faulted well's coverage over the hour after the first swap (the lower of its
    targets), whatever serves meanwhile; None when the run ends before the hour does."""
    if not swaps or well is None:
        return None
    with open(d / "trace.csv") as f:
        rows = list(csv.DictReader(f))
    t0 = swaps[0]
    if float(rows[-1]["t_s"]) < t0 + 3599:
        return None
    covs = []
    for t in [
        c[: -len("_lower")]
        for c in rows[0]
        if c.startswith(f"well{well}_") and c.endswith("_lower")
    ]:
        n = k = 0
        for r in rows:
            if (
                t0 <= float(r["t_s"]) < t0 + 3600
                and r[f"{t}_lower"]
                and r[f"{t}_measured"]
            ):
                n += 1
                k += (
                    float(r[f"{t}_lower"])
                    <= float(r[f"{t}_measured"])
                    <= float(r[f"{t}_upper"])
                )
        covs.append(k / n)
    return min(covs)


def fmt(v, spec: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return ",".join(f"{x:g}" for x in v) or "-"
    return format(v, spec)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("files", nargs="*", default=DEFAULT)
    ap.add_argument("--out", type=Path, default=Path("runs/fast_answer"))
    ap.add_argument(
        "--duration",
        type=float,
        default=None,
        help="plant time of each run [s] (default: the file's)",
    )
    ap.add_argument(
        "--modes",
        default="fast,paper",
        help="comma-separated: fast (the twin's), paper (5000 samples)",
    )
    a = ap.parse_args()
    modes = a.modes.split(",")
    if any(m not in MODES for m in modes):
        ap.error(f"--modes: each of {', '.join(MODES)}")
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for f in a.files:
        for mode in modes:
            rows.append((Path(f).stem, mode, row(run(f, mode, a.out, a.duration))))
    head = (
        f"{'fault file':22s} {'answer':6s} {'detect':>6} {'swaps':>7} {'1st swap':>8} {'recovered':>9} "
        f"{'cov>swap':>8} {'held':>5} {'gain':>5}  {'width/before per swap':22s} training wall [s]"
    )
    print(head)
    for name, mode, r in rows:
        print(
            f"{name:22s} {mode:6s} {fmt(r['detected_s'], '.0f'):>6} {r['swaps']:>3} ({r['process_swaps']}) "
            f"{fmt(r['first_swap_after_detection_s'], '.0f'):>8} {fmt(r['recovered_after_detection_s'], '.0f'):>9} "
            f"{fmt(r['coverage_after_swap_min'], '.3f'):>8} {fmt(r['held_share'], '.0%'):>5} "
            f"{fmt(r['gain_captured'], '.0%'):>5}  {fmt(r['width_after_swaps']):22s} {fmt(r['retrain_wall_s'])}"
        )
    print(
        "detect: s after the fault; swaps (of them from process data); 1st swap, recovered: s after the "
        "detection (recovered: the faulted well's band covers 95 % of the last MH samples again; 0: it never "
        "fell below); cov>swap: the faulted well's coverage after the first swap (min over "
        "its targets); held: share of the decisions after the fault on which the optimiser did not decide; "
        "gain: share of the optimum's gain over the equal split that the twin-driven optimiser captured; width/before: per swap, the faulted well's band width from 300 s after it to the next swap over its width in the 600 s "
        "before the fault (the larger of its two targets)"
    )
    print(
        "per retraining (rows, the band's largest epistemic share, the largest prediction R-hat):"
    )
    for name, mode, r in rows:
        hour = r["hour_coverage"]
        cov = (
            ""
            if hour is None
            else f"; the hour after the first swap: {hour:.1%} coverage"
        )
        print(f"  {name} {mode}: " + ("; ".join(r["trainings"]) or "none") + cov)
    (a.out / "fast_answer.json").write_text(
        json.dumps([{"file": n, "mode": m, **r} for n, m, r in rows], indent=1)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
