#!/usr/bin/env bash
# Bus benchmark: publish-to-receive latency of plant/meas between two processes on loopback at
# 1 kHz for 60 s (p50, p99; target p99 < 500 us), then the sustained message rate at
# --speed max. Release builds; prints the figures.
#
#   scripts/bench_bus_latency.sh [SECONDS_AT_1KHZ=60] [SAMPLES_AT_MAX=200000]
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-60}
nmax=${2:-200000}
target=${CARGO_TARGET_DIR:-target}
cargo build --release --bin plant -p gaslift-twin
cargo build --release -p bus --example meas_latency
plant="$target/release/plant"
sub="$target/release/examples/meas_latency"

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

run() { # label speed samples
  local port site
  port=$(free_port)
  site="bench$$"
  "$sub" "$port" "$site" 3 > "/tmp/bench_bus_$$.txt" &
  local subpid=$!
  "$plant" --speed "$2" --duration "$3" --wait-subscriber 30 \
    --listen "tcp/127.0.0.1:$port" --site "$site" 2>/dev/null
  wait "$subpid"
  echo "$1: $(cat "/tmp/bench_bus_$$.txt")"
  rm -f "/tmp/bench_bus_$$.txt"
}

echo "host: $(nproc) cores, $(uname -sr)"
# dt = 1 s of plant time, so --speed 1000 is 1000 samples per wall second.
run "1 kHz for ${secs} s (--speed 1000)" 1000 "$((secs * 1000))"
run "--speed max, ${nmax} samples" max "$nmax"
