"""Fail when code that predicts, detects, identifies, retrains or decides reads ground truth.

A virtual plant publishes its ground truth (true holdups, true valve openings) in a separate,
optional part of `plant/meas` (`truth` in `bus::msg::Meas` and in `offline_train.msgs.Meas`)
for scoring only; a real rig has none. The twin, the cognitive node, the drift-source
estimator and the trainer must never read it. This scans their sources, comments and
docstrings stripped, for any use of that part: the field `truth` and its types
(`GroundTruth`, `WellTruth`), and the `value` lookup that reads it.

Scoring code (scenario_report.rs, the scenario runner, the figure) may read it and is not
scanned. Run by scripts/test.sh; `--list` prints the files checked.
"""

from __future__ import annotations

import io
import re
import sys
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# The paths that run the loop from sensors: the twin daemon and its cognition wiring, the pure
# twin and cognitive crates, the optimiser (allocation and its daemon), and the trainer package's online and offline code that sees bus
# data. (Scoring, figures and the plant itself are outside.)
RUST = [
    "src/twin_daemon.rs",
    "src/twin_cognition.rs",
    "src/allocation.rs",
    "src/optimize_daemon.rs",
    "crates/twin_core/src",
    "crates/cognitive/src",
]
PYTHON = [
    "py/offline_train/python/offline_train/serve.py",
    "py/offline_train/python/offline_train/train.py",
    "py/offline_train/python/offline_train/mcmc.py",
    "py/offline_train/python/offline_train/band.py",
    "py/offline_train/python/offline_train/bus.py",
    "py/offline_train/python/offline_train/adapt.py",
    "py/offline_train/python/offline_train/freerun.py",
]
FORBIDDEN = re.compile(r"\b(truth|GroundTruth|WellTruth|ground_truth)\b")


def rust_code(text: str) -> str:
    """The Rust source without comments (line and block) and string literals."""
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.DOTALL)
    text = re.sub(r'"(?:\\.|[^"\\])*"', '""', text)
    return re.sub(r"//[^\n]*", "", text)


def python_code(text: str) -> str:
    """The Python source as its tokens, without comments and string literals (docstrings)."""
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type in (tokenize.COMMENT, tokenize.STRING):
            continue
        out.append((tok.start[0], tok.string))
    lines: dict[int, list[str]] = {}
    for line, s in out:
        lines.setdefault(line, []).append(s)
    return "\n".join(
        " ".join(lines.get(i, [])).strip() for i in range(1, max(lines, default=0) + 1)
    )


def files(entries: list[str], suffix: str) -> list[Path]:
    found = []
    for e in entries:
        p = ROOT / e
        if p.is_dir():
            found += sorted(p.rglob(f"*{suffix}"))
        elif p.is_file():
            found.append(p)
        else:
            raise SystemExit(
                f"check_ground_truth: {e} does not exist (update the list in this script)"
            )
    return found


def violations() -> list[str]:
    bad = []
    for path, strip in [(p, rust_code) for p in files(RUST, ".rs")] + [
        (p, python_code) for p in files(PYTHON, ".py")
    ]:
        code = strip(path.read_text())
        for i, line in enumerate(code.splitlines(), 1):
            m = FORBIDDEN.search(line)
            if m:
                bad.append(
                    f"{path.relative_to(ROOT)}: reads ground truth ({m.group(1)}): {line.strip()}"
                )
    return bad


def main() -> int:
    if "--list" in sys.argv:
        for p in files(RUST, ".rs") + files(PYTHON, ".py"):
            print(p.relative_to(ROOT))
        return 0
    bad = violations()
    for b in bad:
        print(f"error: {b}", file=sys.stderr)
    if not bad:
        n = len(files(RUST, ".rs")) + len(files(PYTHON, ".py"))
        print(f"ok: {n} files on the sensor-only paths name no ground truth")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
