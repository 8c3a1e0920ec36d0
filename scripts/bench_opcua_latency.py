"""Sample-to-prediction latency over OPC UA, on loopback, in real time (docs/OPCUA.md).

asyncua's server (scripts/opcua_replay.py) serves a rig record at RATE samples per second,
each value stamped when it is written; `scenario --record --opcua` runs the live source, the
twin and its cognition; the run's MCAP recording gives when each `plant/meas` and each
`twin/pred` reached the recorder. Latency = that time minus the sample's stamp at the server
(the same host clock): the OPC UA hop, the sample clock, the bus and the twin's step.

    python scripts/bench_opcua_latency.py --rate 1 --seconds 120
    python scripts/bench_opcua_latency.py --rate 10 --seconds 60

Needs the binaries (`cargo build --release --bins`, or GASLIFT_BIN_DIR) and the Python
package (`offline_train import-rig`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
RECORD = ROOT / "tests" / "data" / "rig" / "HRTO_results_trial_1.mat"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bin_dir() -> Path:
    d = os.environ.get("GASLIFT_BIN_DIR")
    if d:
        return Path(d)
    rel = ROOT / "target" / "release"
    return rel if (rel / "scenario").exists() else ROOT / "target" / "debug"


def prepare(work: Path, rate: float, rows: int) -> tuple[Path, Path]:
    """The rig record at `rate` samples per second (its time column divided by `rate`) and its
    tag map with each signal's NodeId."""
    table = work / "rig.parquet"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "offline_train",
            "import-rig",
            str(RECORD),
            "--out",
            str(table),
        ],
        check=True,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
    )
    t = pq.read_table(table).slice(0, rows)
    time_s = np.asarray(t.column("time_s").to_pylist()) / rate
    t = t.set_column(t.column_names.index("time_s"), "time_s", pa.array(time_s))
    pq.write_table(t, table)
    lines = []
    for ln in (work / "rig.tags.toml").read_text().splitlines():
        if ln.startswith("dt_s"):
            ln = f"dt_s = {1.0 / rate}"
        if ln.startswith('"') and "column = " in ln and "unit = " in ln:
            col = ln.split('column = "')[1].split('"')[0]
            ln = ln.replace("{ column", f'{{ node = "ns=2;s={col}", column')
        lines.append(ln)
    tags = work / "rig.tags.toml"
    tags.write_text("\n".join(lines) + "\n")
    return table, tags


def pct(x: np.ndarray) -> str:
    p50, p99, p999 = np.percentile(x, [50, 99, 99.9])
    return f"p50 {p50:7.2f} ms   p99 {p99:7.2f} ms   p99.9 {p999:7.2f} ms   max {x.max():7.2f} ms   (n = {len(x)})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1.0, help="samples per second")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--security", default="Basic256Sha256:SignAndEncrypt")
    a = ap.parse_args()
    rows = int(a.seconds * a.rate)
    work = Path(tempfile.mkdtemp(prefix="opcua-bench-"))
    try:
        table, tags = prepare(work, a.rate, rows)
        port = free_port()
        server = subprocess.Popen(
            [
                sys.executable,
                str(ROOT / "scripts" / "opcua_replay.py"),
                str(table),
                "--tags",
                str(tags),
                "--port",
                str(port),
                "--security",
                a.security,
                "--cert-dir",
                str(work / "server"),
                "--quiet",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert server.stdout.readline().startswith("READY")
        pki = work / "pki"
        (pki / "trusted").mkdir(parents=True)
        if a.security != "none":
            shutil.copy(work / "server" / "server_cert.der", pki / "trusted")
        out = work / "run"
        print(
            f"{rows} samples at {a.rate:g} Hz ({a.seconds:g} s real time), {a.security} ...",
            file=sys.stderr,
            flush=True,
        )
        scen = subprocess.Popen(
            [
                str(bin_dir() / "scenario"),
                "--record",
                str(table),
                "--tags",
                str(tags),
                "--opcua",
                f"opc.tcp://127.0.0.1:{port}/gaslift/",
                "--opcua-security",
                a.security,
                "--opcua-pki",
                str(pki),
                "--out",
                str(out),
                "--model",
                str(ROOT / "models" / "rig_adapted.safetensors"),
                "--no-trainer",
                "--no-figure",
                "--clock",
                "realtime",
                "--python",
                sys.executable,
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        stamp0 = float(server.stdout.readline().split()[1])
        _, err = scen.communicate(timeout=a.seconds * 3 + 120)
        server.terminate()
        server.wait(timeout=10)
        if scen.returncode != 0:
            print(err[-3000:], file=sys.stderr)
            return 1
        lat: dict[str, list[float]] = {"plant/meas": [], "twin/pred": []}
        with (out / "run.mcap").open("rb") as f:
            for _schema, channel, msg in make_reader(f).iter_messages():
                topic = channel.topic.split("/", 2)[-1]
                if topic in lat:
                    m = json.loads(msg.data)
                    lat[topic].append((msg.log_time * 1e-9 - (stamp0 + m["t_s"])) * 1e3)
        print(
            f"OPC UA ({a.security}) on loopback, {a.rate:g} Hz, {a.seconds:g} s, asyncua server -> plant source -> bus -> twin:"
        )
        for topic, v in lat.items():
            print(f"  server stamp -> {topic:10s}  {pct(np.asarray(v))}")
        return 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
