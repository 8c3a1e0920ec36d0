"""The live OPC UA source against a server that is not ours: asyncua's server
(scripts/opcua_replay.py) replays a real rig record over a secure channel
(Basic256Sha256, SignAndEncrypt, a user name), `plant source opc.tcp://...` follows it, and a
Python zenoh subscriber reads what reaches the bus; the same record through `plant source
TABLE` is the reference, sample for sample. Then what a plant floor does to it: an untrusted
certificate, an endpoint without the asked security, a server that restarts.

Needs the binaries: `cargo build --bins` (or set GASLIFT_BIN_DIR).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
import zenoh
from busutil import ROOT, TIMEOUT_S, bin_path, client_config, free_port
from test_data_source import _import, _publish

REPLAY = ROOT / "scripts" / "opcua_replay.py"
PASSWORD = "rig-operator-pw"


def _opcua_tags(tags: Path, out: Path) -> Path:
    """The importer's tag map with each signal's NodeId (ns=2;s=<its column>)."""
    lines = []
    for ln in tags.read_text().splitlines():
        if ln.startswith('"') and "column = " in ln and "unit = " in ln:
            col = ln.split('column = "')[1].split('"')[0]
            ln = ln.replace("{ column", f'{{ node = "ns=2;s={col}", column')
        lines.append(ln)
    out.write_text("\n".join(lines) + "\n")
    return out


def _server(
    table: Path,
    tags: Path,
    cert_dir: Path,
    port: int,
    *extra: str,
    security: str = "Basic256Sha256:SignAndEncrypt",
) -> subprocess.Popen:
    env = {**os.environ, "GASLIFT_OPCUA_PASSWORD": PASSWORD}
    proc = subprocess.Popen(
        [
            sys.executable,
            str(REPLAY),
            str(table),
            "--tags",
            str(tags),
            "--port",
            str(port),
            "--security",
            security,
            "--cert-dir",
            str(cert_dir),
            "--quiet",
            *extra,
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    assert line.startswith("READY "), (
        line,
        proc.stderr.read() if proc.poll() is not None else "",
    )
    return proc


def _source(
    url: str, tags: Path, pki: Path, site: str, port: int, *extra: str
) -> subprocess.Popen:
    env = {**os.environ, "GASLIFT_OPCUA_PASSWORD": PASSWORD}
    return subprocess.Popen(
        [
            str(bin_path("plant")),
            "source",
            url,
            "--tags",
            str(tags),
            "--pki",
            str(pki),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--site",
            site,
            *extra,
        ],
        cwd=ROOT,
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )


def _collect(site: str, port: int, until, idle_s: float = 20.0) -> list[dict]:
    """Every plant/meas message until `until(msgs)` holds or nothing came for `idle_s`."""
    got: queue.Queue[bytes] = queue.Queue()
    msgs: list[dict] = []
    with zenoh.open(client_config(port)) as session:
        sub = session.declare_subscriber(
            f"gaslift/{site}/plant/meas", lambda s: got.put(s.payload.to_bytes())
        )
        while not until(msgs):
            try:
                msgs.append(json.loads(got.get(timeout=idle_s)))
            except queue.Empty:
                break
        sub.undeclare()
    return msgs


def _stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """HRTO trial 1 as a table and its OPC UA tag map, imported once for the module (every
    test only reads them; what a test derives from them it writes under its own name)."""
    d = tmp_path_factory.mktemp("rig")
    table = d / "hrto1.parquet"
    _import(table)
    return table, _opcua_tags(d / "hrto1.tags.toml", d / "hrto1.opcua.tags.toml")


def _with_bad_cells(table: Path, tags: Path) -> tuple[Path, Path]:
    """The record with what a historian has: two empty cells of FI-102 (rows 100, 101) and
    a dead riser-pressure transmitter's reading (PI-101 at row 200)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pq.read_table(table)
    fi = t.column("FI-102").to_pylist()
    fi[100] = fi[101] = None
    pi = t.column("PI-101").to_pylist()
    pi[200] = 99_999.0
    t = t.set_column(
        t.column_names.index("FI-102"), "FI-102", pa.array(fi, pa.float64())
    )
    t = t.set_column(
        t.column_names.index("PI-101"), "PI-101", pa.array(pi, pa.float64())
    )
    out = table.with_name("hrto1_bad.parquet")
    pq.write_table(t, out)
    return out, tags


def test_a_rig_record_from_an_independent_server_is_the_table_source_sample_for_sample(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """HRTO trial 1 (1,184 samples, three bad cells put in) from asyncua's server at 100 times
    its pace, over Basic256Sha256 SignAndEncrypt with a user name and a trusted server
    certificate: every reading reaches the bus as the table source publishes it, value for
    value, flag for flag (an empty cell, served Bad, is flagged `bad` where the table says
    `missing`; both are held), seq consecutive, nothing lost; the messages pass the bus
    schema."""
    table, tags = _with_bad_cells(*rig)
    reference, done = _publish(table, ["--tags", str(tags)])
    assert done.returncode == 0, done.stderr[-2000:]
    n = len(reference)
    assert n == 1184
    port, zport = free_port(), free_port()
    cert_dir, pki = tmp_path / "server", tmp_path / "pki"
    server = _server(
        table, tags, cert_dir, port, "--speed", "100", "--user", "operator"
    )
    (pki / "trusted").mkdir(parents=True)
    shutil.copy(cert_dir / "server_cert.der", pki / "trusted" / "rig-server.der")
    site = f"opc{os.getpid()}"
    src = _source(
        f"opc.tcp://127.0.0.1:{port}/gaslift/",
        tags,
        pki,
        site,
        zport,
        "--user",
        "operator",
        "--samples",
        str(n),
        "--wait-subscriber",
        "30",
    )
    try:
        msgs = _collect(site, zport, lambda m: len(m) >= n)
        _, err = src.communicate(timeout=TIMEOUT_S)
    finally:
        _stop(src, server)
    assert src.returncode == 0, err[-3000:]
    assert len(msgs) == n, (len(msgs), err[-3000:])
    assert [m["seq"] for m in msgs] == list(range(n))
    schema = json.loads((ROOT / "schemas" / "gaslift.Meas.json").read_text())
    for a, b in zip(msgs, reference, strict=True):
        jsonschema.validate(a, schema)
        assert abs(a["t_s"] - b["t_s"]) < 0.01, (a["seq"], a["t_s"], b["t_s"])
        assert a["p_pump_bar"] == b["p_pump_bar"] and a["wells"] == b["wells"], a["seq"]
        # An empty cell is `missing` in a table; the server serves it as Bad (BadNoData).
        want = [
            {**f, "kind": "bad" if f["kind"] == "missing" else f["kind"]}
            for f in (b.get("quality") or {}).get("flags", [])
        ]
        assert (a.get("quality") or {}).get("flags", []) == want, a["seq"]
        assert a.get("truth") is None
    flagged = [
        (m["seq"], f["signal"], f["kind"])
        for m in msgs
        for f in (m.get("quality") or {}).get("flags", [])
    ]
    assert flagged == [
        (100, "well2.q_l_lpm", "bad"),
        (101, "well2.q_l_lpm", "bad"),
        (200, "well1.p_rh_bar", "out_of_range"),
    ], flagged
    assert msgs[100]["wells"][1]["q_l_lpm"] == msgs[99]["wells"][1]["q_l_lpm"], "held"


def test_an_untrusted_server_certificate_is_refused_naming_it(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """No certificate in the trust list: the source stops at once with an error that names
    the server's certificate (subject and thumbprint) and where to put it; nothing is
    published."""
    table, tags = rig
    port = free_port()
    cert_dir = tmp_path / "server"
    server = _server(table, tags, cert_dir, port)
    try:
        src = _source(
            f"opc.tcp://127.0.0.1:{port}/gaslift/",
            tags,
            tmp_path / "pki",
            "u",
            free_port(),
        )
        _, err = src.communicate(timeout=TIMEOUT_S)
    finally:
        _stop(server)
    assert src.returncode != 0
    thumb = hashlib.sha1((cert_dir / "server_cert.der").read_bytes()).hexdigest()
    assert "is not trusted" in err and "gaslift-twin OPC UA replay" in err, err[-2000:]
    assert thumb in err.lower(), (thumb, err[-2000:])
    assert str(tmp_path / "pki" / "trusted") in err


def test_security_none_only_when_asked_for_by_name(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """A server that offers only an insecure endpoint: the source (secure by default) refuses
    it and lists what the server offers; `--security none` connects."""
    table, tags = rig
    port = free_port()
    server = _server(
        table,
        tags,
        tmp_path / "server",
        port,
        "--rows",
        "50",
        "--speed",
        "20",
        security="none",
    )
    url = f"opc.tcp://127.0.0.1:{port}/gaslift/"
    try:
        src = _source(url, tags, tmp_path / "pki", "n", free_port())
        _, err = src.communicate(timeout=TIMEOUT_S)
        assert src.returncode != 0
        assert "offers no endpoint with Basic256Sha256" in err and "None:None" in err, (
            err[-2000:]
        )
        zport = free_port()
        src = _source(
            url,
            tags,
            tmp_path / "pki",
            "n2",
            zport,
            "--security",
            "none",
            "--samples",
            "50",
            "--wait-subscriber",
            "30",
        )
        msgs = _collect("n2", zport, lambda m: len(m) >= 50)
        _, err = src.communicate(timeout=TIMEOUT_S)
    finally:
        _stop(server)
    assert src.returncode == 0 and len(msgs) == 50, err[-2000:]


def test_a_server_restart_is_a_flagged_gap_and_the_source_reconnects_by_itself(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """The server goes away after 100 samples and comes back (a new process, the same
    certificate) 5 s later with the record's stamps 60 s on: the source reconnects by itself,
    makes no sample for the outage, flags the gap on the first sample after it, and goes on."""
    table, tags = rig
    port, zport = free_port(), free_port()
    cert_dir, pki = tmp_path / "server", tmp_path / "pki"
    stamp0 = time.time()
    server = _server(
        table,
        tags,
        cert_dir,
        port,
        "--rows",
        "100",
        "--speed",
        "20",
        "--stamp0",
        str(stamp0),
    )
    (pki / "trusted").mkdir(parents=True)
    shutil.copy(cert_dir / "server_cert.der", pki / "trusted")
    site = f"rs{os.getpid()}"
    src = _source(
        f"opc.tcp://127.0.0.1:{port}/gaslift/",
        tags,
        pki,
        site,
        zport,
        "--samples",
        "150",
        "--stale-after",
        "600",
        "--wait-subscriber",
        "30",
    )
    second = None
    try:
        got: list[dict] = []

        def until(m: list[dict]) -> bool:
            nonlocal server, second
            if len(m) >= 100 and second is None:
                # The first replay is done (its last rows wait for their lag): restart.
                assert server.stdout.readline().startswith("START")
                assert server.stdout.readline().startswith("DONE")
                _stop(server)
                time.sleep(5)
                second = _server(
                    table,
                    tags,
                    cert_dir,
                    port,
                    "--skip-rows",
                    "160",
                    "--rows",
                    "60",
                    "--speed",
                    "20",
                    "--stamp0",
                    str(stamp0 + 160),
                )
            return len(m) >= 150

        got = _collect(site, zport, until, idle_s=60)
        _, err = src.communicate(timeout=TIMEOUT_S)
    finally:
        _stop(src, server, *([second] if second else []))
    assert src.returncode == 0, err[-3000:]
    assert len(got) == 150, (len(got), err[-3000:])
    assert [m["seq"] for m in got] == list(range(150))
    gaps = [
        m["seq"]
        for m in got
        if any(f["kind"] == "gap" for f in (m.get("quality") or {}).get("flags", []))
    ]
    t = [m["t_s"] for m in got]
    # Samples 0..99 from the first server; the second's first stamp is 160 s in.
    assert t[99] == pytest.approx(99.0, abs=0.01) and t[100] == pytest.approx(
        160.0, abs=0.01
    ), t[95:105]
    assert gaps == [100], gaps
    assert "OPC UA link down" in err and "OPC UA link up" in err


@pytest.mark.parametrize(
    "drop_s,speed,rows",
    [
        (12.0, 5.0, 200),
        pytest.param(
            300.0,
            3.0,
            1100,
            marks=pytest.mark.skipif(
                os.environ.get("GASLIFT_SLOW") != "1",
                reason="slow (6.5 min): set GASLIFT_SLOW=1 to run",
            ),
        ),
    ],
    ids=["12s", "5min"],
)
def test_a_network_drop_is_flagged_and_the_source_comes_back_by_itself(
    rig: tuple[Path, Path], tmp_path: Path, drop_s: float, speed: float, rows: int
) -> None:
    """The network between the source and asyncua's server drops (netdrop.DropProxy: nothing
    crosses, what was sent is held as TCP would hold it) after 50 samples, for 12 s (and, with
    GASLIFT_SLOW=1, for 5 minutes, past the session's 60-s timeout, so that the server forgets
    the session and its subscription). The source says the link went down, makes no sample
    from nothing, comes back by itself, and follows the record to its end: `seq` stays
    consecutive, time only moves on, and every hole in time is flagged `gap` on the sample
    after it."""
    from netdrop import DropProxy

    table, tags = rig
    port, zport = free_port(), free_port()
    server = _server(
        table,
        tags,
        tmp_path / "server",
        port,
        "--rows",
        str(rows),
        "--speed",
        str(speed),
        security="none",
    )
    proxy = DropProxy(port)
    site = f"nd{os.getpid()}{port}"
    src = _source(
        f"opc.tcp://127.0.0.1:{proxy.port}/gaslift/",
        tags,
        tmp_path / "pki",
        site,
        zport,
        "--security",
        "none",
        "--wait-subscriber",
        "30",
    )
    dropped_at: list[float] = []

    def restore() -> None:
        proxy.up()
        dropped_at.append(time.monotonic())

    def until(m: list[dict]) -> bool:
        if len(m) >= 50 and not dropped_at:
            proxy.down()
            dropped_at.append(time.monotonic())
            threading.Timer(drop_s, restore).start()
        return bool(m) and m[-1]["t_s"] >= rows - 1

    try:
        # A message may take the whole drop to come: the collector waits that long.
        got = _collect(site, zport, until, idle_s=drop_s + 60)
    finally:
        proxy.up()
        _stop(src, server)
        proxy.close()
    err = src.stderr.read()
    assert len(dropped_at) == 2, (len(got), err[-3000:])
    assert got and got[-1]["t_s"] == pytest.approx(rows - 1, abs=0.01), (
        got[-1:],
        err[-3000:],
    )
    assert [m["seq"] for m in got] == list(range(len(got)))
    t = [m["t_s"] for m in got]
    assert all(b > a for a, b in itertools.pairwise(t)), "time only moves on"
    flagged = {
        m["seq"]
        for m in got
        if any(f["kind"] == "gap" for f in (m.get("quality") or {}).get("flags", []))
    }
    holes = {i for i in range(1, len(t)) if t[i] - t[i - 1] > 1.5}
    assert holes <= flagged, (sorted(holes), sorted(flagged))
    plain = re.sub(r"\x1b\[[0-9;]*m", "", err)
    report = json.loads(
        plain.split("report=")[-1].split("\n")[0].rsplit("}", 1)[0] + "}"
    )
    lost = rows - len(got)
    if drop_s < 30:
        # Shorter than the session's patience: the network held what was sent, and every
        # slot is made from its own readings once it comes, none from the last values.
        assert lost == 0 and report["late"] == 0 and report["incomplete"] == 0, report
    else:
        # The session was lost and made anew: the outage is a hole, flagged.
        assert "OPC UA link down" in err and "OPC UA link up" in err, err[-3000:]
        assert lost > 0 and holes, (lost, report)
    print(
        f"drop {drop_s:.0f} s at {speed}x: {lost} of {rows} samples lost, holes "
        f"{sorted(holes)}, gap flags {sorted(flagged)}, report {report}"
    )


def _value(m: dict, name: str) -> float:
    if name == "p_pump_bar":
        return m["p_pump_bar"]
    well, var = name.split(".")
    return next(w for w in m["wells"] if w["well"] == int(well[4:]))[var]


def _flags(m: dict, name: str) -> set[str]:
    return {
        f["kind"]
        for f in (m.get("quality") or {}).get("flags", [])
        if f["signal"] == name
    }


def test_a_tag_that_changes_type_disappears_or_goes_bad_is_flagged_and_held(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """What a plant floor does to single tags, served by asyncua's server: FI-101 turns into
    text at row 60 (a PLC program change), PI-102's node is deleted at row 100, FI-103 reports
    BadSensorFailure for rows 120-149. Each is flagged on every sample it lost (`bad`, or
    `stale` for the deleted one once `--stale-after` passed) and holds its last good value;
    FI-103 is good again from row 150; the source follows the record to its end without a
    gap, and the other tags read as they were recorded."""
    import tomllib

    table, tags = rig
    name = {
        spec["column"]: n
        for n, spec in tomllib.loads(tags.read_text())["signals"].items()
    }
    retyped, deleted, burst = name["FI-101"], name["PI-102"], name["FI-103"]
    port, zport = free_port(), free_port()
    server = _server(
        table,
        tags,
        tmp_path / "server",
        port,
        "--rows",
        "200",
        "--speed",
        "20",
        "--retype",
        "FI-101@60",
        "--delete",
        "PI-102@100",
        "--bad",
        "FI-103@120+30",
        security="none",
    )
    site = f"tg{os.getpid()}{port}"
    src = _source(
        f"opc.tcp://127.0.0.1:{port}/gaslift/",
        tags,
        tmp_path / "pki",
        site,
        zport,
        "--security",
        "none",
        "--samples",
        "200",
        "--stale-after",
        "5",
        "--wait-subscriber",
        "30",
    )
    try:
        got = _collect(site, zport, lambda m: len(m) >= 200, idle_s=60)
        _, err = src.communicate(timeout=TIMEOUT_S)
    finally:
        _stop(src, server)
    assert src.returncode == 0, err[-3000:]
    assert [m["seq"] for m in got] == list(range(200)), len(got)
    assert [m["t_s"] for m in got] == [float(k) for k in range(200)]
    assert not any(_flags(m, "t_s") for m in got), "no gap"
    # Changed type: bad and held from row 60 to the end.
    assert all(not _flags(m, retyped) for m in got[:60])
    assert all(_flags(m, retyped) == {"bad"} for m in got[60:]), [
        _flags(m, retyped) for m in got[58:64]
    ]
    assert {_value(m, retyped) for m in got[60:]} == {_value(got[59], retyped)}
    # Deleted: flagged from the first sample it lost on (at the latest once stale), held.
    lost = [k for k in range(100, 200) if _flags(got[k], deleted)]
    assert lost and lost[0] <= 100 + 6 and lost == list(range(lost[0], 200)), lost[:5]
    assert all(_flags(got[k], deleted) <= {"bad", "stale"} for k in lost)
    assert {_value(m, deleted) for m in got[100:]} == {_value(got[99], deleted)}
    # A burst of bad values: flagged and held, then good again.
    assert all(_flags(m, burst) == {"bad"} for m in got[120:150])
    assert {_value(m, burst) for m in got[120:150]} == {_value(got[119], burst)}
    assert all(not _flags(m, burst) for m in got[150:])
    assert len({_value(m, burst) for m in got[150:]}) > 1, "it reads again"
    print(
        f"deleted node flagged from sample {lost[0]}: "
        f"{sorted(set().union(*(_flags(got[k], deleted) for k in lost)))}"
    )
    # The others are untouched: never flagged bad or stale.
    for n in set(name.values()) - {retyped, deleted, burst}:
        assert not any(_flags(m, n) & {"bad", "stale"} for m in got), n


def _same_card(a: object, b: object, path: str = "") -> list[str]:
    """Where two scorecards differ: times (`*_t_s`, `delay_s`, a name's time) may differ by
    the record's stamp jitter (the live source puts samples on the 1-s grid; a table keeps
    303.999), everything else must be equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [
            d
            for k in sorted(set(a) | set(b))
            for d in _same_card(a.get(k), b.get(k), f"{path}.{k}")
        ]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in _same_card(x, y, f"{path}[{i}]")
        ]
    timeish = (
        path.endswith(("t_s", "delay_s"))
        or "t_s[" in path
        or (".named[" in path and path.endswith("[0]"))
    )
    if timeish and isinstance(a, float) and isinstance(b, float):
        return [] if abs(a - b) <= 0.01 else [f"{path}: {a} != {b}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def test_a_rig_record_over_opcua_into_the_twin_scores_as_the_file_does(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """`scenario --record FILE --opcua URL`: the record's samples come live from asyncua's
    server (secure channel, 100 times the recorded pace) through the OPC UA source into the
    twin and its cognition; the scorecard (triggers, names, coverage, band) is the one of the
    same record read from the file."""
    table, tags = rig

    def scenario(out: Path, *extra: str) -> dict:
        r = subprocess.run(
            [
                str(bin_path("scenario")),
                "--record",
                str(table),
                "--tags",
                str(tags),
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
                *extra,
            ],
            cwd=ROOT,
            check=False,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads((out / "scorecard.json").read_text())

    from_file = scenario(tmp_path / "file")
    port = free_port()
    cert_dir, pki = tmp_path / "server", tmp_path / "pki"
    server = _server(table, tags, cert_dir, port, "--speed", "100")
    (pki / "trusted").mkdir(parents=True)
    shutil.copy(cert_dir / "server_cert.der", pki / "trusted")
    try:
        live = scenario(
            tmp_path / "live",
            "--opcua",
            f"opc.tcp://127.0.0.1:{port}/gaslift/",
            "--opcua-pki",
            str(pki),
        )
    finally:
        _stop(server)
    assert from_file["triggers_t_s"], (
        "the record's first move is detected (the comparison means something)"
    )
    assert _same_card(from_file, live) == []


def _with_setpoints(tags: Path) -> Path:
    """The tag map with the rig's gas and pump setpoints writable, and their bounds."""
    text = tags.read_text() + "\n[setpoints]\n"
    for w in (1, 2, 3):
        text += f'"well{w}.q_g_slpm" = {{ node = "ns=2;s=FIC-10{w + 3}.SP", unit = "sl_min", min = 0.5, max = 5.0 }}\n'
    text += 'p_pump_bar = { node = "ns=2;s=PI-104.SP", unit = "bar_g", min = 0.1, max = 0.6 }\n'
    out = tags.with_name("setpoints.tags.toml")
    out.write_text(text)
    return out


def _read_node(url: str, node: str) -> float:
    """The node's value, read by an independent client (asyncua's)."""
    import asyncio

    from asyncua import Client

    async def read() -> float:
        async with Client(url) as c:
            return float(await c.get_node(node).read_value())

    return asyncio.run(read())


def _commands(site: str, port: int, cmds: list[dict]) -> list[dict]:
    """Send each command on plant/cmd once the source publishes, and collect each one's result."""
    status: queue.Queue[dict] = queue.Queue()
    meas: queue.Queue[bytes] = queue.Queue()
    results = []
    with zenoh.open(client_config(port)) as session:
        session.declare_subscriber(
            f"gaslift/{site}/plant/status",
            lambda s: status.put(json.loads(s.payload.to_bytes())),
        )
        session.declare_subscriber(
            f"gaslift/{site}/plant/meas", lambda s: meas.put(s.payload.to_bytes())
        )
        meas.get(timeout=TIMEOUT_S)
        for cmd in cmds:
            session.put(
                f"gaslift/{site}/plant/cmd", json.dumps({"schema_version": 1, **cmd})
            )
            while True:
                ev = status.get(timeout=TIMEOUT_S)["event"]
                if ev.get("id") == cmd["id"]:
                    results.append(ev)
                    break
    return results


def test_setpoints_reach_the_plant_only_in_auto_mode_within_bounds_and_read_back(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """The command path against asyncua's server, its setpoints read back by asyncua's own
    client: advise (the default) writes nothing; auto writes a setpoint within the tag map's
    bounds, in its unit, and reads it back; out of bounds, too soon after the last write, a
    setpoint the tag map lacks, or a server that refuses the write: refused, with the reason;
    only the failed write is marked `write_failed`, the mark the optimiser holds on."""
    table, tags = rig
    tags = _with_setpoints(tags)
    gas = [{"kind": "gas_lift", "well": 1, "q_g_slpm": q} for q in (3.0, 3.2)]

    def run(
        mode: list[str], cmds: list[dict], *server_flags: str
    ) -> tuple[list[dict], str]:
        port, zport = free_port(), free_port()
        server = _server(
            table,
            tags,
            tmp_path / "server",
            port,
            "--rows",
            "50",
            *server_flags,
            security="none",
        )
        url = f"opc.tcp://127.0.0.1:{port}/gaslift/"
        site = f"c{os.getpid()}{port}"
        src = _source(
            url,
            tags,
            tmp_path / "pki",
            site,
            zport,
            "--security",
            "none",
            "--wait-subscriber",
            "30",
            *mode,
        )
        try:
            results = _commands(site, zport, cmds)
            after = _read_node(url, "ns=2;s=FIC-104.SP")
        finally:
            _stop(src, server)
        return results, after

    first_sp = pq_first(table, "FIC-104.SP")
    results, after = run([], [{"id": "a1", "action": gas[0]}])
    assert (
        results[0]["kind"] == "cmd_rejected" and "advise mode" in results[0]["reason"]
    ), results
    assert after == first_sp, "advise wrote nothing"

    results, after = run(
        ["--commands", "auto", "--write-interval", "60"],
        [
            {"id": "b1", "action": gas[0]},
            {"id": "b2", "action": gas[1]},
            {"id": "b3", "action": {"kind": "gas_lift", "well": 2, "q_g_slpm": 9.0}},
            {"id": "b4", "action": {"kind": "pump_pressure", "p_pump_bar": 1.31325}},
            {"id": "b5", "action": {"kind": "valve", "well": 1, "v_o": 0.5}},
        ],
    )
    kinds = [(r["id"], r["kind"]) for r in results]
    assert kinds == [
        ("b1", "cmd_accepted"),
        ("b2", "cmd_rejected"),
        ("b3", "cmd_rejected"),
        ("b4", "cmd_accepted"),
        ("b5", "cmd_rejected"),
    ], results
    assert "at most one write per 60" in results[1]["reason"]
    assert "outside the tag map's bounds 0.5..5" in results[2]["reason"]
    assert "not the twin's to move" in results[4]["reason"]
    assert after == 3.0, "the accepted write is on the server"

    results, after = run(
        ["--commands", "auto"],
        [{"id": "r1", "action": gas[0]}],
        "--read-only-setpoints",
    )
    assert (
        results[0]["kind"] == "cmd_rejected"
        and "refused the write" in results[0]["reason"]
    ), results
    assert after == first_sp


def test_confirm_mode_writes_only_what_an_operator_approves_and_lets_the_rest_expire(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """`--commands confirm` against asyncua's server, each setpoint read back by asyncua's own
    client: a move is announced as `cmd_pending` and never written without an approval; it
    expires; a newer move of the same setpoint supersedes the older; an operator's refusal
    writes nothing; an approval by `plant approve` and one by the dashboard's button
    (`POST /api/approval`, a dashboard with controls on) are written and read back; an
    approval for a move that does not wait gets no answer."""
    import urllib.request

    table, tags = rig
    tags = _with_setpoints(tags)
    port, zport, http = free_port(), free_port(), free_port()
    server = _server(
        table, tags, tmp_path / "server", port, "--rows", "300", security="none"
    )
    url = f"opc.tcp://127.0.0.1:{port}/gaslift/"
    site = f"k{os.getpid()}{port}"
    expiry_s = 15.0
    src = _source(
        url,
        tags,
        tmp_path / "pki",
        site,
        zport,
        "--security",
        "none",
        "--commands",
        "confirm",
        "--confirm-expiry",
        str(expiry_s),
        "--write-interval",
        "0",
    )
    dash_cfg = tmp_path / "dash.toml"
    dash_cfg.write_text(f'http = "127.0.0.1:{http}"\n[controls]\nenabled = true\n')
    dash = subprocess.Popen(
        [
            str(bin_path("dash")),
            "--dash-config",
            str(dash_cfg),
            "--connect",
            f"tcp/127.0.0.1:{zport}",
            "--site",
            site,
        ],
        cwd=ROOT,
        stderr=subprocess.DEVNULL,
    )
    status: queue.Queue[dict] = queue.Queue()
    first_sp = pq_first(table, "FIC-104.SP")

    def approve(*args: str, wait: float = 10) -> subprocess.CompletedProcess:
        return subprocess.run(
            [str(bin_path("plant")), "approve", *args, "--connect"]
            + [f"tcp/127.0.0.1:{zport}", "--site", site, "--wait", str(wait)],
            check=False,
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
        )

    def until(pred, timeout: float = TIMEOUT_S) -> dict:
        end = time.monotonic() + timeout
        while True:
            ev = status.get(timeout=max(0.1, end - time.monotonic()))["event"]
            if pred(ev):
                return ev

    try:
        with zenoh.open(client_config(zport)) as session:
            session.declare_subscriber(
                f"gaslift/{site}/plant/status",
                lambda s: status.put(json.loads(s.payload.to_bytes())),
            )

            def send(id_: str, action: dict) -> dict:
                session.put(
                    f"gaslift/{site}/plant/cmd",
                    json.dumps({"schema_version": 1, "id": id_, "action": action}),
                )
                return until(lambda e: e.get("id") == id_)

            until(lambda e: e["kind"] == "heartbeat" and e["samples_published"] > 0)

            def gas(q: float) -> dict:
                return {"kind": "gas_lift", "well": 1, "q_g_slpm": q}

            # Nobody answers: announced, never written, expired.
            t0 = time.monotonic()
            ev = send("k1", gas(3.0))
            assert ev["kind"] == "cmd_pending", ev
            assert (ev["setpoint"], ev["value"]) == ("well1.q_g_slpm", 3.0), ev
            assert 0 < ev["expires_in_s"] <= expiry_s, ev
            assert _read_node(url, "ns=2;s=FIC-104.SP") == first_sp
            ev = until(lambda e: e.get("id") == "k1" and e["kind"] != "cmd_pending")
            waited = time.monotonic() - t0
            assert ev["kind"] == "cmd_rejected" and "expired" in ev["reason"], ev
            assert not ev.get("write_failed"), ev
            assert expiry_s - 1 <= waited <= expiry_s + 5, waited
            assert _read_node(url, "ns=2;s=FIC-104.SP") == first_sp, "never written"

            # Approved on the bus by `plant approve`: written and read back.
            assert send("k2", gas(3.2))["kind"] == "cmd_pending"
            listed = approve("--list", wait=6)
            assert (
                listed.returncode == 0 and "k2: well1.q_g_slpm = 3.2" in listed.stdout
            ), (
                listed.stdout,
                listed.stderr,
            )
            done = approve("k2", "--by", "shift-lead")
            assert done.returncode == 0, done.stderr
            assert "k2: approved, written and read back" in done.stdout, done.stdout
            assert (
                until(lambda e: e.get("id") == "k2" and e["kind"] != "cmd_pending")[
                    "kind"
                ]
                == "cmd_accepted"
            )
            assert _read_node(url, "ns=2;s=FIC-104.SP") == 3.2

            # Superseded, then refused: nothing written.
            assert send("k3", gas(3.4))["kind"] == "cmd_pending"
            session.put(
                f"gaslift/{site}/plant/cmd",
                json.dumps({"schema_version": 1, "id": "k4", "action": gas(3.6)}),
            )
            ev = until(lambda e: e.get("id") == "k3" and e["kind"] != "cmd_pending")
            assert ev["kind"] == "cmd_rejected" and "superseded by k4" in ev["reason"]
            refused = approve("k4", "--reject", "--by", "shift-lead")
            assert "k4: not written: refused by the operator (shift-lead)" in (
                refused.stdout
            ), (refused.stdout, refused.stderr)
            assert _read_node(url, "ns=2;s=FIC-104.SP") == 3.2

            # The dashboard's button: the move shows on the page's status, the approval
            # goes through its HTTP API, the pump setpoint (bar g on the server) is written.
            assert (
                send("k5", {"kind": "pump_pressure", "p_pump_bar": 1.41325})["kind"]
                == "cmd_pending"
            )
            end = time.monotonic() + TIMEOUT_S
            while True:
                try:
                    with urllib.request.urlopen(
                        f"http://127.0.0.1:{http}/api/snapshot", timeout=5
                    ) as r:
                        snap = json.loads(r.read())
                    moves = snap["status"]["pending_moves"]
                    if [m["id"] for m in moves] == ["k5"]:
                        break
                except OSError:
                    pass
                assert time.monotonic() < end, "the dashboard never showed k5"
                time.sleep(0.3)
            req = urllib.request.Request(
                f"http://127.0.0.1:{http}/api/approval",
                data=json.dumps(
                    {"schema_version": 1, "id": "k5", "approve": True, "by": "dash"}
                ).encode(),
                headers={"content-type": "application/json"},
                method="POST",
            )
            with urllib.request.urlopen(req, timeout=10) as r:
                assert r.status == 202
            ev = until(lambda e: e.get("id") == "k5" and e["kind"] != "cmd_pending")
            assert ev["kind"] == "cmd_accepted", ev
            assert abs(_read_node(url, "ns=2;s=PI-104.SP") - 0.4) < 1e-9

            # An approval for what does not wait: no answer, said so.
            late = approve("k1", wait=3)
            assert late.returncode != 0 and "no answer from the source" in late.stderr
    finally:
        _stop(dash, src, server)


def pq_first(table: Path, column: str) -> float:
    import pyarrow.parquet as pq

    return next(
        v for v in pq.read_table(table).column(column).to_pylist() if v is not None
    )


def test_an_outage_is_no_drift_to_the_twin(
    rig: tuple[Path, Path], tmp_path: Path
) -> None:
    """The twin (the rig's adapted posterior, its cognition on the calibrated physics) follows
    the live source through a server restart in the quiet first 300 s of HRTO trial 1: 50
    recorded seconds are lost, the first sample after them is flagged `gap`, and the twin
    restarts its lags there instead of scoring stale ones (its first prediction after the gap
    comes once the lags refilled, flagged): no drift, no trigger."""
    table, tags = rig
    port, zport = free_port(), free_port()
    cert_dir, pki = tmp_path / "server", tmp_path / "pki"
    stamp0 = time.time()
    server = _server(
        table,
        tags,
        cert_dir,
        port,
        "--rows",
        "150",
        "--speed",
        "10",
        "--stamp0",
        str(stamp0),
    )
    (pki / "trusted").mkdir(parents=True)
    shutil.copy(cert_dir / "server_cert.der", pki / "trusted")
    site = f"og{os.getpid()}"
    src = _source(
        f"opc.tcp://127.0.0.1:{port}/gaslift/",
        tags,
        pki,
        site,
        zport,
        "--samples",
        "250",
        "--stale-after",
        "600",
        "--lockstep",
    )
    twin = subprocess.Popen(
        [
            str(bin_path("twin")),
            "--model",
            str(ROOT / "models" / "rig_adapted.safetensors"),
            "--unsigned-model",
            "--physics",
            str(ROOT / "models" / "physics" / "rig_calibrated.toml"),
            "--state-dir",
            str(tmp_path / "state"),
            "--connect",
            f"tcp/127.0.0.1:{zport}",
            "--site",
            site,
        ],
        cwd=ROOT,
        stderr=subprocess.DEVNULL,
    )
    got: queue.Queue[dict] = queue.Queue()
    cog: list[dict] = []
    preds: list[dict] = []
    second = None
    try:
        with zenoh.open(client_config(zport)) as session:
            session.declare_subscriber(
                f"gaslift/{site}/twin/cognitive",
                lambda s: got.put(json.loads(s.payload.to_bytes())),
            )
            session.declare_subscriber(
                f"gaslift/{site}/twin/pred",
                lambda s: preds.append(json.loads(s.payload.to_bytes())),
            )
            restarted = False
            while True:
                try:
                    c = got.get(timeout=60)
                except queue.Empty:
                    break
                cog.append(c)
                if c["seq"] >= 149 and not restarted:
                    assert server.stdout.readline().startswith("START")
                    assert server.stdout.readline().startswith("DONE")
                    _stop(server)
                    time.sleep(3)
                    second = _server(
                        table,
                        tags,
                        cert_dir,
                        port,
                        "--skip-rows",
                        "200",
                        "--rows",
                        "100",
                        "--speed",
                        "10",
                        "--stamp0",
                        str(stamp0 + 200),
                    )
                    restarted = True
                if c["seq"] >= 249:
                    break
        _, err = src.communicate(timeout=TIMEOUT_S)
    finally:
        _stop(src, twin, server, *([second] if second else []))
    assert src.returncode == 0, err[-3000:]
    seqs = sorted({c["seq"] for c in cog})
    assert seqs[-1] == 249 and 150 in seqs, seqs[-5:]
    drifts = [
        (c["seq"], e)
        for c in cog
        for e in c["events"]
        if e["kind"] in ("drift", "retrain_requested")
    ]
    assert drifts == [], drifts
    assert {c["state"] for c in cog if c["seq"] >= 150} <= {"tracking", "warming_up"}, {
        c["state"] for c in cog
    }
    # The lags restarted at the gap: no prediction from the stale ones at the first sample
    # after it, and the first one after it is flagged.
    after = sorted((p for p in preds if p["seq"] >= 150), key=lambda p: p["seq"])
    assert after and after[0]["seq"] > 150 and after[0]["gap"] is True, after[:2]
