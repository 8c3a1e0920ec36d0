#!/usr/bin/env bash
# Bus benchmark of the authenticated bus: publish-to-receive latency of plant/meas at 1 kHz
# (p50, p99) with TLS and access control off and on, measured in the same run on the same
# machine:
#   1. direct: the plant is the hub (the loopback default), the subscriber a TCP client;
#   2. router, TCP, no access control: plant and subscriber are clients of `hub`;
#   3. router, mutual TLS, default-deny access control (`secure init` configs): the same hop
#      as 2, so 3 vs 2 is the price of TLS + ACL and 2 vs 1 the price of the router.
#
#   scripts/bench_bus_secure.sh [SECONDS_AT_1KHZ=20]
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-20}
target=${CARGO_TARGET_DIR:-target}
cargo build --release --bin plant --bin hub --bin secure -p gaslift-twin
cargo build --release -p bus --example meas_latency
bin="$target/release"
sub="$bin/examples/meas_latency"
work=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
n=$((secs * 1000))
site="bench$$"

measure() { # label subscriber-target plant-args...
  local label=$1 target=$2
  shift 2
  "$sub" "$target" "$site" 3 > "$work/out.txt" &
  local subpid=$!
  "$bin/plant" --speed 1000 --duration "$n" --wait-subscriber 30 --site "$site" "$@" 2>/dev/null
  wait "$subpid"
  echo "$label: $(cat "$work/out.txt")"
}

echo "host: $(nproc) cores, $(uname -sr); ${secs} s at 1 kHz each"

port=$(free_port)
measure "direct (plant hub, TCP)      " "$port" --listen "tcp/127.0.0.1:$port"

port=$(free_port)
cat > "$work/router.json5" <<J
{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:$port"] },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }
J
cat > "$work/client.json5" <<J
{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:$port"], timeout_ms: -1 },
  listen: { endpoints: [] }, scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }
J
"$bin/hub" --config "$work/router.json5" 2>/dev/null &
hub=$!
measure "router, TCP, no ACL          " "$work/client.json5" --config "$work/client.json5"
kill "$hub"; wait "$hub" 2>/dev/null || true

port=$(free_port)
"$bin/secure" init --dir "$work/keys" --endpoint "tls/127.0.0.1:$port" > /dev/null
"$bin/hub" --config "$work/keys/zenoh/router.json5" 2>/dev/null &
hub=$!
measure "router, mutual TLS + ACL     " "$work/keys/zenoh/observer.json5" --config "$work/keys/zenoh/plant.json5"
kill "$hub"; wait "$hub" 2>/dev/null || true
