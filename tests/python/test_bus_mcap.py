"""Recordings read back by the official MCAP readers that no one here wrote: the `mcap` Python
package (CRCs validated, every JSON message checked against its channel's JSON Schema with
`jsonschema`) and `@mcap/core`'s indexed reader under Node (tests/node: `npm ci` first). A
recording cut short by killing the recorder still yields every chunk that was flushed.

Needs the binaries: `cargo build --bins` (or set GASLIFT_BIN_DIR).
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import shutil
import signal
import subprocess
import time

import jsonschema
import pytest
import zenoh
from busutil import ROOT, TIMEOUT_S, bin_path, client_config_file, free_port, hub_config
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

N_SAMPLES = 3000


def wait_for(pred, what: str, timeout: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def stop(proc: subprocess.Popen, sig=signal.SIGINT) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"{proc.args[0]} did not stop on {sig!r}")


POSTERIOR_BYTES = [bytes([i]) * (100 + i) for i in range(3)]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> pathlib.Path:
    """plant --speed max for N_SAMPLES, recorded, plus posterior bytes and one malformed
    payload published from Python during the run."""
    out = tmp_path_factory.mktemp("rec") / "run.mcap"
    port = free_port()
    site = f"pymcap{os.getpid()}"
    # The recorder starts first and retries until the plant (the hub) is up; the plant waits
    # for a subscriber to plant/meas (the recorder) before its first sample.
    # This test is the hub: the recorder subscribes, then the plant (a client too) starts and
    # waits for that subscriber; this session puts its posterior bytes and a malformed payload
    # once the recorder's subscription has reached it (a session drops writes that match no
    # subscriber it knows of).
    client = client_config_file(out.parent / "client.json5", port)
    procs: list[subprocess.Popen] = []
    try:
        with zenoh.open(hub_config(port)) as session:
            posterior_pub = session.declare_publisher(f"gaslift/{site}/twin/posterior")
            meas_pub = session.declare_publisher(f"gaslift/{site}/plant/meas")
            rec = subprocess.Popen(
                [str(bin_path("record")), "--out", str(out), "--config", str(client)]
                + ["--site", site],
                cwd=ROOT,
            )
            procs.append(rec)
            wait_for(
                lambda: (
                    posterior_pub.matching_status.matching
                    and meas_pub.matching_status.matching
                ),
                "the recorder's subscription",
            )
            for b in POSTERIOR_BYTES:
                posterior_pub.put(b)
            meas_pub.put(b"{ not json")
            plant = subprocess.Popen(
                [str(bin_path("plant")), "--speed", "max", "--duration", str(N_SAMPLES)]
                + ["--wait-subscriber", "30", "--config", str(client), "--site", site],
                cwd=ROOT,
            )
            procs.append(plant)
            assert plant.wait(timeout=TIMEOUT_S) == 0
            # Let the last samples reach the recorder before stopping it.
            time.sleep(1.5)
            assert stop(rec) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return out


def test_python_reader_validates_crcs_and_every_message_against_its_schema(recording):
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    counts: dict[tuple[str, str], int] = {}
    meas_seq = []
    posterior = []
    with open(recording, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, (
            "no summary or chunk index"
        )
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            key = (channel.topic, channel.message_encoding)
            counts[key] = counts.get(key, 0) + 1
            if channel.message_encoding == "json":
                assert schema is not None and schema.encoding == "jsonschema", (
                    channel.topic
                )
                if schema.id not in validators:
                    validators[schema.id] = jsonschema.Draft202012Validator(
                        json.loads(schema.data)
                    )
                obj = json.loads(message.data)
                validators[schema.id].validate(obj)
                if channel.topic.endswith("/plant/meas"):
                    assert schema.name == "gaslift.Meas"
                    meas_seq.append(obj["seq"])
            elif channel.message_encoding == "safetensors":
                posterior.append(bytes(message.data))
        stats = summary.statistics
    assert meas_seq == list(range(N_SAMPLES))
    assert posterior == POSTERIOR_BYTES
    raw = [k for k in counts if k[1] == "application/octet-stream"]
    assert len(raw) == 1 and raw[0][0].endswith("/plant/meas") and counts[raw[0]] == 1
    assert any(t.endswith("/plant/status") for t, _ in counts)
    assert stats is not None and stats.message_count == sum(counts.values())


def test_node_mcap_core_indexed_reader_reads_the_recording(recording):
    node = shutil.which("node")
    if node is None:
        pytest.fail("node not found on PATH (install Node.js >= 18)")
    if not (ROOT / "tests" / "node" / "node_modules" / "@mcap" / "core").exists():
        pytest.fail("tests/node/node_modules missing: run `npm ci` in tests/node")
    out = subprocess.run(
        [node, str(ROOT / "tests" / "node" / "read_mcap.mjs"), str(recording)],
        check=False,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    with open(recording, "rb") as f:
        total = sum(1 for _ in make_reader(f).iter_messages())
    assert r["messages"] == total == r["statistics_messages"]
    assert r["compression"] == ["zstd"] and r["chunks"] >= 1
    assert "gaslift.Meas:jsonschema" in r["schemas"]
    assert r["meas_seq_first"] == 0 and r["meas_seq_last"] == N_SAMPLES - 1
    assert r["meas_seq_in_order"] is True


class _Unseekable(io.RawIOBase):
    """Hides seek() so that make_reader streams the file (a killed recorder's file has no
    summary for the seeking reader)."""

    def __init__(self, f):
        self._f = f

    def readable(self):
        return True

    def readinto(self, b):
        return self._f.readinto(b)


def read_streaming(path: pathlib.Path) -> tuple[list[int], str | None]:
    """meas seq of every message up to the first damaged record, and the error there."""
    seqs: list[int] = []
    err = None
    with open(path, "rb") as f:
        reader = make_reader(io.BufferedReader(_Unseekable(f)), validate_crcs=True)
        assert isinstance(reader, NonSeekingReader)
        try:
            # Not log_time_order: ordering buffers every message, and the damaged end would
            # then discard them all.
            for _, channel, message in reader.iter_messages(log_time_order=False):
                if (
                    channel.topic.endswith("/plant/meas")
                    and channel.message_encoding == "json"
                ):
                    seqs.append(json.loads(message.data)["seq"])
        except (McapError, EOFError, ValueError) as e:
            err = f"{type(e).__name__}: {e}"
    return seqs, err


def test_killed_recorder_leaves_every_flushed_chunk_readable(tmp_path):
    out = tmp_path / "killed.mcap"
    port = free_port()
    site = f"pykill{os.getpid()}"
    rec = subprocess.Popen(
        [str(bin_path("record")), "--out", str(out), "--flush-s", "0.2"]
        + ["--connect", f"tcp/127.0.0.1:{port}", "--site", site],
        cwd=ROOT,
    )
    plant = subprocess.Popen(
        [str(bin_path("plant")), "--speed", "500", "--duration", "1000000"]
        + [
            "--wait-subscriber",
            "30",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--site",
            site,
        ],
        cwd=ROOT,
    )
    snapshot = tmp_path / "snapshot.mcap"
    try:
        # Several flushes have happened once the file holds a few hundred samples.
        def flushed_enough() -> bool:
            if not out.exists() or out.stat().st_size < 2000:
                return False
            shutil.copyfile(out, snapshot)
            return len(read_streaming(snapshot)[0]) >= 300

        wait_for(flushed_enough, "the recorder to flush several chunks")
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=TIMEOUT_S)
    finally:
        stop(plant)
        if rec.poll() is None:
            rec.kill()
    before, _ = read_streaming(snapshot)
    seqs, err = read_streaming(out)
    # No summary was written, so the reader stops at the end of the data with an error ...
    assert err is not None
    # ... after every message of every complete chunk: at least what was on disk before the
    # kill, consecutive from the first sample.
    assert len(seqs) >= len(before) >= 300
    assert seqs == list(range(len(seqs)))
