#!/usr/bin/env bash
# The project's test command (README, CI): formatting, lints, Rust tests, Python tests.
# Runs scripts/setup.sh first, so it works on a fresh clone.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

# Each step prints the wall time since the start, so a slow CI run says where its time went.
step() { printf '\n\033[1m== %s\033[0m (at %d s)\n' "$*" "$SECONDS"; }

step "rustfmt"
cargo fmt --all -- --check
step "clippy"
cargo clippy --workspace --all-targets --locked -- -D warnings
step "domain crates stay pure"
.venv/bin/python scripts/check_crate_deps.py
step "the sensor-only paths read no ground truth"
.venv/bin/python scripts/check_ground_truth.py
step "src/ keeps its floor plan (no daemon borrows another's helpers)"
.venv/bin/python scripts/check_layout.py
step "dashboard assets match the pinned chart library"
(cd web && npm run --silent check)
step "cargo test"
cargo test --workspace --locked
step "ruff"
.venv/bin/ruff format --check scripts py tests
.venv/bin/ruff check scripts py tests
if compgen -G "tests/python/test_*.py" >/dev/null || [ -d py/offline_train/tests ]; then
  step "pytest"
  # Two workers, each taking whole files (a file's module fixtures are made once, and its
  # tests keep their order); --durations still lists the slowest.
  .venv/bin/python -m pytest -q -n 2 --dist loadfile --durations=15 tests/python $( [ -d py/offline_train/tests ] && echo py/offline_train/tests )
fi
step "done"
