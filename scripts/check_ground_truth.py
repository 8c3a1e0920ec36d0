"""Fail when code on the loop's paths names the virtual plant's ground truth.

A virtual plant publishes its ground truth (true holdups, true valve openings) in a separate,
optional part of `plant/meas` (`truth` in `bus::msg::Meas`, `offline_train.msgs.Meas`) for
scoring only; a recorded table keeps its applied openings in the tag map's `[truth]` table; a
real rig has neither. Nothing that predicts, detects, identifies, retrains or decides may read
them: not the twin, the cognitive node, the drift-source estimator, the optimiser, the trainer
nor the pyo3 extension it runs on.

This scans EVERY source file under those paths (the globs in SCANNED: new files are scanned
without being listed), the whole text, comments and string literals included, so that
`msg["truth"]` fails as `meas.truth` does. A file that may read the truth is in ALLOWED, with
why; a line elsewhere that names it without reading it is in EXCEPTIONS, by its exact text,
with why. An exception that no longer matches a line fails too, so the list stays true.

The static check has a behavioural twin: tests/scenario_run.rs runs the loop, optimiser on,
with the plant's truth replaced by random values, and asserts identical outputs.

Run by scripts/test.sh; `--list` prints every scanned file and how it was treated.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# The paths that run the loop from sensors, or that it runs on: the binaries' library (the
# twin daemon and its cognition wiring, the optimiser, the data source, the dashboard, every
# src/bin main), every crate (twin_core, cognitive, bus, plant_sim), the pyo3 extension, and
# the trainer package (online and offline, its stubs included).
SCANNED = [
    "src/**/*.rs",
    "crates/*/src/**/*.rs",
    "py/offline_train/src/**/*.rs",
    "py/offline_train/python/offline_train/**/*.py",
    "py/offline_train/python/offline_train/**/*.pyi",
]

# What names the ground truth (case-insensitive, anywhere in a line, literals included):
# - `truth`: the `truth` field and key, `GroundTruth`, `WellTruth`, `ground_truth`, the
#   trace's `truth_well{i}_v_o` columns, a tag map's `[truth]` table;
# - `m_g_kg`, `m_l_kg`: the holdups by their CONTRACTS.md names, in the plant's output
#   (`well1.m_g_kg`, a simulate CSV's `well1_m_g_kg`), which no sensor measures;
# - `dist_well`: the rig records' applied-opening columns (rig.py's import names them so);
# - `OptimumOracle`, `TrueOptimum`, `true_q_l`: the true optimum, from the true plant;
# - the scenario's schedule (issue #25's faults are in it): `first_fault`, `Fault::of`,
#   `plant_params()` (the drawn plant of `[mismatch]`), `scheduled_inputs`, and a
#   scenario's `.faults` or `.mismatch`.
# (The bare states m_g, m_l and the opening v_o are not flagged: the estimator has its own.)
FORBIDDEN = re.compile(
    r"truth|m_[gl]_kg|dist_well|OptimumOracle|TrueOptimum|true_q_l"
    r"|first_fault|Fault::of|plant_params\(|scheduled_inputs|\.faults\b|\.mismatch\b",
    re.IGNORECASE,
)

# Files (or folders, ending in /) that may read the truth. Each was read to check that it is
# scoring code, or produces or defines the truth, and that what the loop takes from it has
# none (the data source takes table.rs's RecordSample::to_meas, with `truth: None`).
ALLOWED = {
    "crates/bus/src/msg.rs": "defines the type: Meas::truth, GroundTruth, WellTruth, and "
    "Meas::into_sensors, which drops the truth part",
    "crates/plant_sim/src/": "the plant simulator: its states and openings are the truth it produces",
    "src/plant/daemon.rs": "the plant daemon: publishes the truth part of plant/meas (or poisons it, for the test)",
    "src/shared/meas.rs": "a simulator sample as plant/meas: the truth part only when the plant daemon asks; the batch "
    "analysis and the optimiser's scoring ask for none",
    "src/plant/simulate.rs": "`plant simulate`: writes the simulator's samples, states included, to a CSV",
    "src/scoring/": "scoring: the scorecards (scenario_report, record_report, band_score), the true "
    "optimum from the true plant (optimum) and the optimiser's decisions against it "
    "(optimizer_score), the sensor check's alarms against the batch's faults "
    "(false_alarm_sensor); nothing on the loop imports it",
    "src/scenario/run.rs": "the scenario runner: reads the recorded truth after the run, for "
    "trace.csv and the scorecards",
    "src/shared/table.rs": "the record reader: keeps the tag map's [truth] columns apart in "
    "RecordSample::truth for scoring; its to_meas publishes `truth: None` (plant/source.rs, "
    "which publishes, is scanned)",
    "py/offline_train/python/offline_train/rig.py": "imports the rig's records: labels their "
    "applied openings as the tag map's [truth] (it produces a record's truth)",
    "py/offline_train/python/offline_train/scenario_figure.py": "the figure: draws trace.csv's truth column",
}

# Lines on the scanned paths that name the truth without reading it, per file ("*": any
# file), each group with why: the exact line without its indentation. Narrow on purpose: the
# same words on another line or in another file are flagged.
HOLDUP_TARGET = (
    "a tracker's target name: the paper's holdup twin names its networks so, and the "
    "twin refuses such a model (src/twin/daemon.rs sensors_only)"
)
DOE_STATES = (
    "the trainer's own DoE simulation on the request's physics file: its model states, "
    "read to drop unphysical experiments"
)
CALIBRATE_SCORE = (
    "scoring only: a held-out record's applied openings score the fitted model over the "
    "whole record (score, seen, figure); the fit's segments are read without them"
)
MSGS_TYPE = (
    "the Python mirror of the type (Meas.truth, WellTruth) and its JSON round trip: a "
    "trainer that parses a sample holds its truth apart, and reads it nowhere"
)
EXCEPTIONS: dict[str, list[tuple[str, list[str]]]] = {
    "*": [
        (
            "a Meas built without a truth part (a struct literal): writes none, reads none",
            ["truth: None,"],
        ),
    ],
    "src/twin/daemon.rs": [
        (
            "the doc of sensors_only(), which refuses a model that names a holdup",
            [
                "/// sensor variable of `plant/meas`. The paper's holdup networks (`well1.m_g_kg`, ...) need the",
                "/// virtual plant's ground truth and serve fidelity studies offline only. (A push must match",
            ],
        ),
        (
            "the comment on into_sensors(), which drops the truth part",
            [
                "// A virtual plant's ground-truth part is dropped on arrival: from here on the twin",
            ],
        ),
    ],
    "src/plant/source.rs": [
        (
            "says that the data source publishes none",
            [
                "//! `plant/meas` the way a rig's data acquisition would: sensors only, never a ground-truth",
            ],
        ),
    ],
    "crates/ensemble_alloc/src/lib.rs": [
        (
            "says that the optimiser reads none",
            ["//! outputs as the members' starting point): no ground truth."],
        ),
    ],
    "src/sensitivity/false_alarm.rs": [
        (
            (
                "scoring and the plant: the batch's fault scenarios (`--faults FILE`), each one's "
                "first fault time, which scores the detection delay, and the no-fault plants' "
                "mismatch draw; the twins of the batch run without them"
            ),
            [
                "for f in &args.faults {",
                "s.mismatch = mismatch_of(args, 999);",
                "s.mismatch = mismatch_of(args, seed);",
                "let fault = Fault::of(&s);",
                "faults: args.faults.clone(),",
                "r.model, r.posterior_version, r.nofault_days, r.seeds, r.faults, r.wall_s_per_simulated_day",
            ],
        ),
    ],
    "src/detect/sequential.rs": [
        (
            "a test's scoring: the fault's start, to assert the delay; the test under it runs without it",
            ["let (t0, _) = s.first_fault().unwrap();"],
        ),
    ],
    "src/sensitivity/mod.rs": [
        (
            "scoring: the fault's time scores the grid's detection delays (recorded predictions)",
            ["Some(p) => Fault::of(&Scenario::from_file(p)?).map(|f| f.t_s),"],
        ),
        (
            "a test's prediction, named after a holdup target",
            ['name: "well1.m_l_kg".into(),'],
        ),
    ],
    "crates/cognitive/src/lib.rs": [
        (HOLDUP_TARGET, ['//!     target: "well1.m_l_kg".into(),']),
    ],
    "crates/cognitive/src/node.rs": [
        (HOLDUP_TARGET, ['assert_eq!(well_of("well2.m_l_kg"), Some(2));']),
    ],
    "crates/cognitive/src/tracker.rs": [
        (
            HOLDUP_TARGET,
            [
                "/// Target variable, e.g. `well1.m_g_kg`.",
                'target: "well1.m_g_kg".into(),',
                'target: "well2.m_l_kg".into(),',
                'assert!(err.to_string().contains("well2.m_l_kg"), "{err}");',
                'assert_eq!(bank.get("well1.m_g_kg").unwrap().z(), 1);',
            ],
        ),
    ],
    "py/offline_train/python/offline_train/narx.py": [
        (
            "the paper's holdup twin as a target kind, trained on simulated DoE data only",
            ['"holdups": (("m_g", "m_g_kg"), ("m_l", "m_l_kg")),'],
        ),
    ],
    "py/offline_train/python/offline_train/doe.py": [
        (
            DOE_STATES,
            [
                'm_l, m_g, p_rh = data[f"well{i}.m_l_kg"], data[f"well{i}.m_g_kg"], data[f"well{i}.p_rh_bar"]',
            ],
        ),
    ],
    "py/offline_train/python/offline_train/serve.py": [
        (
            "says that the process data's truth part is not read",
            [
                "# The sensors only: a virtual plant's ground-truth part, if a sender left it in, is",
                "# never read (scripts/check_ground_truth.py).",
            ],
        ),
    ],
    "py/offline_train/python/offline_train/adapt.py": [
        (
            "says that adapt reads none",
            [
                "table format, docs/DATA_SOURCE.md: sensors only, never the tag map's ``[truth]``) and retrains",
            ],
        ),
    ],
    "py/offline_train/python/offline_train/msgs.py": [
        (
            MSGS_TYPE,
            [
                '"""``gaslift.Meas`` 2: the sensors per well, the virtual plant\'s ground truth apart (``truth``)."""',
                'TRUTH_FIELDS = ("m_g_kg", "m_l_kg", "v_o")',
                "class WellTruth:",
                '"""A virtual plant\'s ground truth of one well: for scoring code only."""',
                "m_g_kg: float",
                "m_l_kg: float",
                'return {"well": self.well, **{k: getattr(self, k) for k in TRUTH_FIELDS}}',
                "def from_json(cls, d: Any, where: str) -> WellTruth:",
                'd = _obj(d, where, {"well", *TRUTH_FIELDS})',
                'vals = {k: _float(d[k], f"{where}.{k}") for k in TRUTH_FIELDS}',
                'only) ground truth, which the trainer never reads."""',
                "truth: list[WellTruth] | None = None",
                "if self.truth is not None:",
                'out["truth"] = {"wells": [w.to_json() for w in self.truth]}',
                'd, where, {"schema_version", "run_id", "seq", "t_s", "p_pump_bar", "wells"}, frozenset({"truth", "quality"})',
                "truth = None",
                'if d.get("truth") is not None:',
                't = _obj(d["truth"], f"{where}.truth", {"wells"})',
                "raise MessageError(f\"{where}.truth.wells: expected a list, got {t['wells']!r}\")",
                'truth = [WellTruth.from_json(w, f"{where}.truth.wells[{i}]") for i, w in enumerate(t["wells"])]',
                "truth=truth,",
            ],
        ),
    ],
    "py/offline_train/python/offline_train/calibrate.py": [
        (
            "says that the fit reads none",
            [
                "the operator's knowledge, not the record's ground truth). The reservoir-valve constant",
            ],
        ),
        (
            CALIBRATE_SCORE,
            [
                "well before (published parameters) and after, against the sensors' noise. Ground-truth columns",
                "of a table (``[truth]``) are read only to score the held-out records after their valve moves,",
                '"""One record\'s signals in bus units (bar a, L/min, sL/min), and its truth for scoring."""',
                "truth: dict[str, np.ndarray] = field(default_factory=dict)",
                '"""``well{i}.v_o`` where the tag map has a ``[truth]`` table: for scoring only."""',
                'truth = {k: convert("truth", k, v) for k, v in tm.get("truth", {}).items()}',
                "return Record(table.stem, t_s, signals, truth)",
                '"""[n, 3] valve opening relative to the reference, scoring only (from the record\'s truth)."""',
                "def segment(rec: Record, idx: np.ndarray, with_truth: bool = False) -> Segment:",
                'if with_truth and all(f"well{i}.v_o" in rec.truth for i in (1, 2, 3)):',
                'v = np.column_stack([rec.truth[f"well{i}.v_o"][idx] for i in (1, 2, 3)])',
                "record has its valve openings (ground truth, scoring only), over the whole record too.",
                "full = segment(rec, np.arange(len(rec.t_s)), with_truth=True) if whole_record else None",
                "# Scoring only: the record's applied openings (ground truth) drive the model over",
                'entry["whole_record_with_truth_openings"] = {',
                'if all(f"well{i}.v_o" in rec.truth for i in (1, 2, 3)):',
                "# valve openings, ground truth, for scoring only.",
                "full = segment(rec, np.arange(len(rec.t_s)), with_truth=True)",
                'truth = " (after the window: the record\'s valve openings, scoring only)" if full.v_scale is not None else ""',
                'fig.suptitle(f"held-out record {rec.name}{truth}", fontsize=10)',
            ],
        ),
    ],
}


def exception_lines() -> list[tuple[str, str]]:
    """Every exception as (file or "*", line)."""
    return [
        (f, line)
        for f, groups in EXCEPTIONS.items()
        for _, lines in groups
        for line in lines
    ]


def files(root: Path = ROOT) -> list[Path]:
    """Every scanned file, sorted."""
    found: set[Path] = set()
    for pattern in SCANNED:
        found.update(p for p in root.glob(pattern) if p.is_file())
    return sorted(found)


def allowed(rel: str) -> str | None:
    """Why `rel` (a path relative to the root) may read the truth, or None."""
    for path, why in ALLOWED.items():
        if rel == path or (path.endswith("/") and rel.startswith(path)):
            return why
    return None


def errors(root: Path = ROOT) -> list[str]:
    """Every line on the scanned paths that names the truth without an allowance or an
    exception, every allowance whose path is gone and every exception that matches nothing."""
    bad = []
    excepted = exception_lines()
    used: set[int] = set()
    scanned = files(root)
    if not scanned:
        return [f"no file matches {SCANNED} under {root}"]
    for path in scanned:
        rel = path.relative_to(root).as_posix()
        if allowed(rel) is not None:
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            m = FORBIDDEN.search(line)
            if not m:
                continue
            text = line.strip()
            hits = [
                k for k, (f, t) in enumerate(excepted) if f in (rel, "*") and t == text
            ]
            if hits:
                used.update(hits)
            else:
                bad.append(f"{rel}:{i}: names ground truth ({m.group(0)}): {text}")
    for path in ALLOWED:
        if not (root / path).exists():
            bad.append(
                f"allowed path {path} does not exist (update ALLOWED in this script)"
            )
    for k, (f, t) in enumerate(excepted):
        if k not in used:
            bad.append(
                f"exception matches no line (remove it from EXCEPTIONS): {f}: {t}"
            )
    return bad


def main() -> int:
    if "--list" in sys.argv:
        for p in files():
            rel = p.relative_to(ROOT).as_posix()
            why = allowed(rel)
            print(f"{rel}: {'allowed, ' + why if why else 'scanned'}")
        return 0
    bad = errors()
    for b in bad:
        print(f"error: {b}", file=sys.stderr)
    if not bad:
        n = len(files())
        n_allowed = sum(
            allowed(p.relative_to(ROOT).as_posix()) is not None for p in files()
        )
        print(
            f"ok: {n - n_allowed} files on the loop's paths name no ground truth "
            f"({n_allowed} scoring or plant files allowed, {len(exception_lines())} commented exceptions)"
        )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
