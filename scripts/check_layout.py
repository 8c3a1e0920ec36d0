"""Fail when src/ breaks its floor plan (src/lib.rs, `# Layout`).

One folder per binary; a binary's folder uses its own files, the neutral homes (`shared/`,
`detect/`) and the crates, never another binary's folder: a peer daemon that borrows a
helper from another daemon ties their releases and their restarts together. The neutral
homes use only each other. Two places reach across on purpose: `scenario/`, which starts
every daemon of a run in one process, and `scoring/`, which replays the optimiser's and the
batch analysis's own code after a run. `sensitivity/` is an analysis over known faults and
uses `scoring/`. A `src/bin` main uses only the folders of its binary.

Reads `crate::<folder>` (and `gaslift_twin::<folder>` in src/bin) on code lines; comments and
doc links do not count. Run by scripts/test.sh.

`--long N` also lists the functions of more than N lines in src/, crates/ and the trainer
package (a report, not a failure: issue #26 asked for none over about 250).
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

BINARY_FOLDERS = {
    "plant",
    "twin",
    "optimize",
    "dash",
    "record",
    "replay",
    "secure",
    "scenario",
    "sensitivity",
}
NEUTRAL = {"shared", "detect"}
EVERYTHING = BINARY_FOLDERS | NEUTRAL | {"scoring"}

# What each folder of src/ may use besides itself.
MAY_USE: dict[str, set[str]] = {f: set(NEUTRAL) for f in BINARY_FOLDERS}
MAY_USE["scenario"] = EVERYTHING
MAY_USE["sensitivity"] = NEUTRAL | {"scoring"}
MAY_USE["scoring"] = EVERYTHING
for n in NEUTRAL:
    MAY_USE[n] = set(NEUTRAL)

# What each binary's main may use: its folders (and the neutral homes).
BIN_USES: dict[str, set[str]] = {
    "allocate": set(),
    "dash": {"dash"},
    "hub": {"secure"},
    "optimize": {"optimize"},
    "plant": {"plant"},
    "record": {"record"},
    "replay": {"replay"},
    "scenario": {"scenario", "scoring"},
    "secure": {"secure"},
    "sensitivity": {"sensitivity"},
    "twin": {"twin"},
}

USE = re.compile(r"\b(?:crate|gaslift_twin)::(\w+)")


def code_lines(path: Path) -> list[tuple[int, str]]:
    out = []
    for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        code = line.split("//", 1)[0]
        if code.strip():
            out.append((no, code))
    return out


def errors(root: Path = ROOT) -> list[str]:
    src = root / "src"
    errs = []
    for path in sorted(src.rglob("*.rs")):
        rel = path.relative_to(src)
        parts = rel.parts
        if parts[0] == "lib.rs":
            continue
        if parts[0] == "bin":
            name = path.stem
            if name not in BIN_USES:
                errs.append(
                    f"src/{rel.as_posix()}: a binary that the floor plan does not name"
                )
                continue
            allowed = BIN_USES[name] | NEUTRAL
            folder = None
        else:
            folder = parts[0] if len(parts) > 1 else path.stem
            if folder not in MAY_USE:
                errs.append(
                    f"src/{rel.as_posix()}: not in a folder of the floor plan (src/lib.rs, # Layout)"
                )
                continue
            allowed = MAY_USE[folder] | {folder}
        for no, code in code_lines(path):
            for used in USE.findall(code):
                if used in EVERYTHING and used not in allowed:
                    who = f"the {path.stem} binary" if folder is None else f"{folder}/"
                    errs.append(
                        f"src/{rel.as_posix()}:{no}: {who} uses {used}/: {code.strip()}"
                    )
    return errs


RUST_FN = re.compile(r"^(\s*)(?:pub(?:\([\w:]+\))? )?(?:async )?(?:unsafe )?fn (\w+)")


def long_functions(limit: int, root: Path = ROOT) -> list[tuple[int, str, str]]:
    """(lines, file, name) of every function longer than `limit` lines, longest first: Rust by
    its indentation (rustfmt puts a body's closing brace at the `fn`'s indentation), Python by
    its syntax tree."""
    found = []
    rust = [*(root / "src").rglob("*.rs"), *(root / "crates").glob("*/src/**/*.rs")]
    rust += list((root / "py/offline_train/src").rglob("*.rs"))
    for path in rust:
        lines = path.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            m = RUST_FN.match(line)
            if not m or line.rstrip().endswith(";"):
                continue
            close = m.group(1) + "}"
            end = next(
                (j for j in range(i + 1, len(lines)) if lines[j].rstrip() == close), i
            )
            if end - i + 1 > limit:
                found.append(
                    (end - i + 1, path.relative_to(root).as_posix(), m.group(2))
                )
    for path in (root / "py/offline_train/python/offline_train").rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    found.append((n, path.relative_to(root).as_posix(), node.name))
    return sorted(found, reverse=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--long", type=int, metavar="N", help="also list the functions over N lines"
    )
    args = ap.parse_args()
    if args.long is not None:
        for n, file, name in long_functions(args.long):
            print(f"{n:5d}  {file}  {name}")
    errs = errors()
    for e in errs:
        print(f"error: {e}", file=sys.stderr)
    if not errs:
        n = sum(1 for _ in (ROOT / "src").rglob("*.rs"))
        print(
            f"ok: {n} files in src/ keep the floor plan (no binary's folder uses another's)"
        )
    return 1 if errs else 0


if __name__ == "__main__":
    sys.exit(main())
