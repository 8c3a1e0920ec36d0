"""The data source as a user runs it: a real rig record converted by `import-rig` (Parquet, and
CSV), published by `plant source` and read back by a Python zenoh subscriber; and the failures
a user meets with a bad file (the file, line and column named, nothing published).

Needs the binaries: `cargo build --bins` (or set GASLIFT_BIN_DIR).
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pyarrow.parquet as pq
import zenoh
from busutil import ROOT, TIMEOUT_S, bin_path, client_config, free_port

# A real record (CC BY 4.0, attribution in tests/data/rig/README.md), copied into the
# repository so that a clean clone tests on it.
RECORD = ROOT / "tests" / "data" / "rig" / "HRTO_results_trial_1.mat"


def _import(out: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "offline_train",
            "import-rig",
            str(RECORD),
            "--out",
            str(out),
        ],
        check=True,
        cwd=ROOT,
    )


def _publish(
    table: Path, extra: list[str] | None = None
) -> tuple[list[dict], subprocess.CompletedProcess]:
    """Run `plant source TABLE --speed max` and collect every plant/meas message."""
    port = free_port()
    site = f"src{os.getpid()}"
    proc = subprocess.Popen(
        [
            str(bin_path("plant")),
            "source",
            str(table),
            "--speed",
            "max",
            "--wait-subscriber",
            "30",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--site",
            site,
            *(extra or []),
        ],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
    )
    got: queue.Queue[bytes] = queue.Queue()
    msgs = []
    try:
        with zenoh.open(client_config(port)) as session:
            sub = session.declare_subscriber(
                f"gaslift/{site}/plant/meas", lambda s: got.put(s.payload.to_bytes())
            )
            while True:
                try:
                    msgs.append(json.loads(got.get(timeout=5.0)))
                except queue.Empty:
                    break
            sub.undeclare()
        _, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    return msgs, subprocess.CompletedProcess(proc.args, proc.returncode, "", err)


def _refused(table: Path) -> str:
    """Run `plant source` on a file it must refuse: it exits non-zero before opening the bus."""
    r = subprocess.run(
        [
            str(bin_path("plant")),
            "source",
            str(table),
            "--speed",
            "max",
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert r.returncode != 0, r.stderr
    return r.stderr


def test_a_real_record_is_published_sensors_only_with_its_values_in_bus_units(
    tmp_path: Path,
) -> None:
    table = tmp_path / "hrto1.parquet"
    _import(table)
    tags = tmp_path / "hrto1.tags.toml"
    assert tags.exists() and "CC BY 4.0" in tags.read_text()
    cols = pq.read_table(table).to_pydict()
    n = len(cols["time_s"])
    assert n > 1000 and "dist_well1" in cols

    msgs, done = _publish(table)
    assert done.returncode == 0, done.stderr
    assert len(msgs) == n, f"{len(msgs)} of {n} samples"
    schema = json.loads((ROOT / "schemas" / "gaslift.Meas.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    for m in msgs:
        validator.validate(m)
        assert "truth" not in m, "a data source never publishes ground truth"
    assert [m["seq"] for m in msgs] == list(range(n))
    t = np.array([m["t_s"] for m in msgs])
    np.testing.assert_allclose(
        t, np.array(cols["time_s"]) - cols["time_s"][0], atol=1e-9
    )
    # Units: PI-104 bar g and PI-10i mbar g become bar a (1.01325), flows are as recorded.
    p_pump = np.array([m["p_pump_bar"] for m in msgs])
    np.testing.assert_allclose(p_pump, np.array(cols["PI-104"]) + 1.01325, atol=1e-12)
    for i in (1, 2, 3):
        q_l = np.array([m["wells"][i - 1]["q_l_lpm"] for m in msgs])
        p_rh = np.array([m["wells"][i - 1]["p_rh_bar"] for m in msgs])
        q_g = np.array([m["wells"][i - 1]["q_g_slpm"] for m in msgs])
        np.testing.assert_allclose(q_l, cols[f"FI-10{i}"], atol=1e-12)
        np.testing.assert_allclose(
            p_rh, np.array(cols[f"PI-10{i}"]) * 1e-3 + 1.01325, atol=1e-12
        )
        np.testing.assert_allclose(q_g, cols[f"FIC-10{3 + i}"], atol=1e-12)
    assert "published" in done.stderr


def test_bad_readings_are_flagged_and_held_and_a_bad_cell_names_line_and_column(
    tmp_path: Path,
) -> None:
    csv = tmp_path / "r.csv"
    _import(csv)
    lines = csv.read_text().splitlines()
    header = lines[0].split(",")
    q1 = header.index("FI-101")
    # Row 10 (file line 11): FI-101 missing; row 20: FI-101 far outside its range.
    for row, value in ((10, ""), (20, "500")):
        cells = lines[row + 1].split(",")
        cells[q1] = value
        lines[row + 1] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    msgs, done = _publish(csv)
    assert done.returncode == 0, done.stderr
    by_seq = {m["seq"]: m for m in msgs}
    for row in (10, 20):
        flags = by_seq[row]["quality"]["flags"]
        assert {
            "signal": "well1.q_l_lpm",
            "kind": "missing" if row == 10 else "out_of_range",
        } in flags
        # The held value: the last good reading.
        assert (
            by_seq[row]["wells"][0]["q_l_lpm"] == by_seq[row - 1]["wells"][0]["q_l_lpm"]
        )
    assert "quality" not in by_seq[11]

    cells = lines[31].split(",")
    cells[q1] = "7x"
    lines[31] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    err = _refused(csv)
    assert 'r.csv: line 32, column "FI-101"' in err and '"7x" is not a number' in err, (
        err
    )


def test_the_converter_refuses_a_non_record(tmp_path: Path) -> None:
    bad = tmp_path / "x.mat"
    bad.write_bytes(b"not a mat file")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "offline_train",
            "import-rig",
            str(bad),
            "--out",
            str(tmp_path / "x.parquet"),
        ],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "x.mat" in r.stderr, r.stderr
    assert not (tmp_path / "x.parquet").exists()


def test_the_data_source_needs_a_tag_map(tmp_path: Path) -> None:
    table = tmp_path / "t.parquet"
    _import(table)
    (tmp_path / "t.tags.toml").unlink()
    err = _refused(table)
    assert "t.tags.toml" in err, err


def test_a_record_refuses_commands_and_says_why(tmp_path: Path) -> None:
    table = tmp_path / "c.parquet"
    _import(table)
    port = free_port()
    site = f"cmd{os.getpid()}"
    proc = subprocess.Popen(
        [
            str(bin_path("plant")),
            "source",
            str(table),
            "--speed",
            "100",
            "--wait-subscriber",
            "30",
        ]
        + ["--listen", f"tcp/127.0.0.1:{port}", "--site", site],
        cwd=ROOT,
        stderr=subprocess.DEVNULL,
    )
    status: queue.Queue[dict] = queue.Queue()
    meas: queue.Queue[bytes] = queue.Queue()
    try:
        with zenoh.open(client_config(port)) as session:
            session.declare_subscriber(
                f"gaslift/{site}/plant/status",
                lambda s: status.put(json.loads(s.payload.to_bytes())),
            )
            session.declare_subscriber(
                f"gaslift/{site}/plant/meas", lambda s: meas.put(s.payload.to_bytes())
            )
            meas.get(timeout=TIMEOUT_S)
            cmd = {
                "schema_version": 1,
                "id": "c1",
                "action": {"kind": "gas_lift", "well": 1, "q_g_slpm": 3.0},
            }
            session.put(f"gaslift/{site}/plant/cmd", json.dumps(cmd))
            deadline = TIMEOUT_S
            while True:
                ev = status.get(timeout=deadline)["event"]
                if "c1" in json.dumps(ev):
                    break
            assert (
                ev["kind"] == "cmd_rejected" and "takes no commands" in ev["reason"]
            ), ev
    finally:
        proc.kill()
        proc.wait()


def test_scenario_on_a_real_record_scores_it_from_its_ground_truth(
    tmp_path: Path,
) -> None:
    """`scenario --record`: the data source in the plant's place, the twin (the shipped
    posterior adapted to the rig) and its cognition on the calibrated physics, and a per-record scorecard from the record's valve openings
    (ground truth the twin never saw). No trainer: the first move is detected and the
    estimator's answer scored; retraining is the online service's (tested in test_serve)."""
    table = tmp_path / "hrto1.parquet"
    _import(table)
    out = tmp_path / "run"
    r = subprocess.run(
        [
            str(bin_path("scenario")),
            "--record",
            str(table),
            "--out",
            str(out),
            "--model",
            str(ROOT / "models" / "rig_adapted.safetensors"),
            "--no-trainer",
            "--clock",
            "realtime",
            "--speed",
            "max",
            "--python",
            sys.executable,
        ],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    card = json.loads((out / "scorecard.json").read_text())
    assert card["record"] == "hrto1.parquet" and card["physics"].endswith(
        "rig_calibrated.toml"
    )
    # HRTO_results_trial_1 was fitted on: not held out (the physics file says which was).
    assert card["held_out"] is False
    moves = card["moves"]
    assert [
        (m["well"], round(m["from_v_o"], 2), round(m["to_v_o"], 2)) for m in moves
    ] == [
        (1, 0.8, 0.3),
        (3, 0.6, 0.25),
    ]
    # No false alarm on the real plant before the first move; the first move is detected
    # and the estimator names the moved well, never one that had not moved.
    assert card["triggers_before_first_move"] == 0
    assert moves[0]["detected_t_s"] is not None and moves[0]["named_moved_well"], moves[
        0
    ]
    assert card["wrong_names"] == []
    assert {t["target"] for t in card["targets"]} == {
        f"well{i}.{v}" for i in (1, 2, 3) for v in ("q_l_lpm", "p_rh_bar")
    }
    # The truth reaches the trace (for the figure) only after the run, labelled as truth.
    header = (out / "trace.csv").read_text().splitlines()[0].split(",")
    assert "truth_well1_v_o" in header
    summary = json.loads((out / "summary.json").read_text())
    assert (
        summary["samples_published"] == len(pq.read_table(table))
        and summary["missed_predictions"] == 0
    )
    assert (out / "run.mcap").stat().st_size > 100_000
