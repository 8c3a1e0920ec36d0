"""Fail when a domain crate pulls in IO machinery.

The domain crates (plant_sim, twin_core, cognitive, field_alloc,
ensemble_alloc) are pure: input to output. Only `bus`
talks to the network and to recordings, and only the pyo3 crate links Python. This walks the
resolved dependency graph from `cargo metadata` (normal dependencies, transitively) so that an
indirect pull through some helper crate is caught too.
"""

from __future__ import annotations

import json
import subprocess
import sys

DOMAIN = ("plant_sim", "twin_core", "cognitive", "field_alloc", "ensemble_alloc")
FORBIDDEN = ("zenoh", "tokio", "mcap", "pyo3", "async-std")


def main() -> int:
    meta = json.loads(
        subprocess.check_output(
            ["cargo", "metadata", "--format-version", "1", "--locked"], text=True
        )
    )
    names = {p["id"]: p["name"] for p in meta["packages"]}
    nodes = {n["id"]: n for n in meta["resolve"]["nodes"]}
    failures = []
    for node_id in nodes:
        if names[node_id] not in DOMAIN:
            continue
        seen, stack = set(), [node_id]
        while stack:
            cur = stack.pop()
            for dep in nodes[cur]["deps"]:
                # Only normal (non-dev, non-build) edges ship with the crate.
                if not any(k["kind"] is None for k in dep["dep_kinds"]):
                    continue
                if dep["pkg"] in seen:
                    continue
                seen.add(dep["pkg"])
                stack.append(dep["pkg"])
        bad = sorted({names[d] for d in seen if names[d] in FORBIDDEN})
        if bad:
            failures.append(f"{names[node_id]} depends on {', '.join(bad)}")
        else:
            print(
                f"ok: {names[node_id]} ({len(seen)} crates, none of {', '.join(FORBIDDEN)})"
            )
    for f in failures:
        print(f"error: domain crate {f}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
