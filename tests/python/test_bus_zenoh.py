"""A real client no one here wrote: the eclipse-zenoh Python package (same minor version as the
Rust crate) subscribes to the `plant` binary's `plant/meas` and decodes every sample against the
checked-in JSON Schema.

Needs the binaries: `cargo build --bins` (or set GASLIFT_BIN_DIR to the directory holding them).
"""

from __future__ import annotations

import json
import os
import queue
import subprocess

import jsonschema
import pytest
import zenoh
from busutil import ROOT, TIMEOUT_S, bin_path, client_config, free_port


def test_zenoh_minor_version_matches_the_rust_crate():
    lock = (ROOT / "Cargo.lock").read_text()
    block = lock.split('name = "zenoh"\nversion = "', 1)[1]
    rust_version = block.split('"', 1)[0]
    from importlib.metadata import version

    py_version = version("eclipse-zenoh")
    assert py_version.split(".")[:2] == rust_version.split(".")[:2], (
        py_version,
        rust_version,
    )


def test_python_subscriber_decodes_plant_meas():
    port = free_port()
    site = f"py{os.getpid()}"
    n = 300
    schema = json.loads((ROOT / "schemas" / "gaslift.Meas.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    plant = subprocess.Popen(
        [
            str(bin_path("plant")),
            "--speed",
            "200",
            "--duration",
            str(n),
            "--wait-subscriber",
            "30",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--site",
            site,
        ],
        cwd=ROOT,
    )
    try:
        got: queue.Queue[bytes] = queue.Queue()
        with zenoh.open(client_config(port)) as session:
            sub = session.declare_subscriber(
                f"gaslift/{site}/plant/meas", lambda s: got.put(s.payload.to_bytes())
            )
            msgs = []
            for _ in range(n):
                try:
                    msgs.append(json.loads(got.get(timeout=TIMEOUT_S)))
                except queue.Empty:
                    pytest.fail(f"only {len(msgs)} of {n} samples arrived")
            sub.undeclare()
        assert plant.wait(timeout=TIMEOUT_S) == 0
    finally:
        if plant.poll() is None:
            plant.kill()
    for m in msgs:
        validator.validate(m)
    assert [m["seq"] for m in msgs] == list(range(n))
    run_ids = {m["run_id"] for m in msgs}
    assert len(run_ids) == 1 and run_ids.pop()
    dt = msgs[1]["t_s"] - msgs[0]["t_s"]
    assert dt > 0
    for m in msgs:
        assert m["t_s"] == pytest.approx(m["seq"] * dt)
        assert [w["well"] for w in m["wells"]] == [1, 2, 3]
        # The rig's operating region: pressures above atmosphere, liquid flowing; the
        # simulator's ground truth in its own part (holdups positive, openings in (0, 1]).
        assert m["p_pump_bar"] > 1.0
        for w in m["wells"]:
            assert (
                w["p_rh_bar"] > 0.9
                and w["q_l_lpm"] > 0
                and set(w) == {"well", "q_g_slpm", "q_l_lpm", "p_rh_bar"}
            )
        for w in m["truth"]["wells"]:
            assert w["m_l_kg"] > 0 and w["m_g_kg"] > 0 and 0 < w["v_o"] <= 1
