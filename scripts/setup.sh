#!/usr/bin/env bash
# Set up a fresh machine for gaslift-twin: Python environment (pinned), the Python package with
# its Rust extension, and the Node.js packages the MCAP interoperability test uses.
# Idempotent: a second run only checks what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }

command -v cargo >/dev/null || { echo "setup: cargo not found: install Rust (rustup) first" >&2; exit 1; }
command -v python3 >/dev/null || { echo "setup: python3 not found" >&2; exit 1; }

# Python: one venv at .venv with the pinned resolution in py/requirements.txt.
if [ ! -x .venv/bin/python ]; then
  log "creating .venv"
  python3 -m venv .venv
fi
stamp=.venv/.requirements.sha
want=$(sha256sum py/requirements.txt | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  log "installing pinned Python requirements (torch is large: a few minutes on a fresh machine)"
  .venv/bin/pip install -q --upgrade pip
  .venv/bin/pip install -q -r py/requirements.txt
  echo "$want" >"$stamp"
fi

# The Python package and its pyo3 extension (built by maturin through pip). With
# --no-build-isolation, maturin's PEP 517 hook runs the `maturin` executable from PATH, so the
# venv's bin folder must be on it (CI does not activate the venv).
export PATH="$PWD/.venv/bin:$PATH"
if [ -f py/offline_train/pyproject.toml ]; then
  log "installing py/offline_train (builds the Rust extension)"
  # Built with cargo's dev profile (its numerics crates are optimised there, see Cargo.toml):
  # the extension then shares target/debug with `cargo test`, which a release build does not,
  # and a clean machine compiles zenoh and the rest once instead of twice (about 10 minutes
  # of CI). `pip install ./py/offline_train` on its own still builds the release profile.
  MATURIN_PEP517_ARGS="${MATURIN_PEP517_ARGS:---profile dev}" \
    .venv/bin/pip install -q --no-build-isolation ./py/offline_train
fi

# Node.js packages, pinned by their lock files: the official MCAP reader (@mcap/core) for the
# recording test, and the dashboard's chart library plus playwright-core for the browser test.
for dir in tests/node web; do
  if [ -f "$dir/package-lock.json" ]; then
    command -v npm >/dev/null || { echo "setup: npm not found (needed for $dir)" >&2; exit 1; }
    if [ ! -d "$dir/node_modules" ] || [ "$dir/package-lock.json" -nt "$dir/node_modules" ]; then
      log "installing $dir packages"
      (cd "$dir" && npm ci --no-audit --no-fund --loglevel=error)
    fi
  fi
done

# Debian's Chromium for the dashboard's browser test (playwright-core drives it; no browser
# download). Only where we may install system packages (root, as in CI).
if [ ! -x /usr/bin/chromium ] && [ -z "${CHROMIUM:-}" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    log "installing Debian's chromium"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "setup: /usr/bin/chromium missing: install Debian's chromium (or set CHROMIUM) for the browser test" >&2
  fi
fi
log "done"
