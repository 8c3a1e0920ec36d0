"""Helpers shared by the Python bus tests: where the binaries are, a free port, and the
loopback client config the Rust spokes use."""

from __future__ import annotations

import json
import os
import pathlib
import socket

import pytest
import zenoh

ROOT = pathlib.Path(__file__).resolve().parents[2]
TIMEOUT_S = 60.0


def bin_path(name: str) -> pathlib.Path:
    d = pathlib.Path(os.environ.get("GASLIFT_BIN_DIR", ROOT / "target" / "debug"))
    p = d / name
    if not p.exists():
        pytest.fail(f"{p} not found: run `cargo build --bins` or set GASLIFT_BIN_DIR")
    return p


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_config(port: int) -> zenoh.Config:
    """Client mode on loopback, no scouting: the same default the Rust spokes use."""
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                # Wait for the plant (the hub) to listen, as the Rust spokes do.
                "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"], "timeout_ms": -1},
                "listen": {"endpoints": []},
                "scouting": {
                    "multicast": {"enabled": False},
                    "gossip": {"enabled": False},
                },
            }
        )
    )


def _client_dict(port: int) -> dict:
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"], "timeout_ms": -1},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def hub_config(port: int) -> zenoh.Config:
    """A peer listening on loopback: the test itself is the hub, so that daemons that come and
    go (a plant at --speed max is done in milliseconds) never take the routes with them."""
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "connect": {"endpoints": []},
                "scouting": {
                    "multicast": {"enabled": False},
                    "gossip": {"enabled": False},
                },
            }
        )
    )


def client_config_file(path: pathlib.Path, port: int) -> pathlib.Path:
    """The client config as a zenoh JSON5 file, for a binary's --config."""
    path.write_text(json.dumps(_client_dict(port)))
    return path
