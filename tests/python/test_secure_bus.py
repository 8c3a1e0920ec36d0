"""The Python client on the authenticated bus: the configs `secure init` writes open in the
eclipse-zenoh package, the `hub` router (mutual TLS, default-deny roles) routes a trainer's
status to an observer, drops an observer's forged measurement, and refuses a client without a
certificate.

Needs the binaries: `cargo build --bins` (or set GASLIFT_BIN_DIR).
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import time

import pytest
import zenoh
from busutil import ROOT, bin_path, free_port


@pytest.fixture()
def secure_hub(tmp_path):
    port = free_port()
    keys = tmp_path / "keys"
    subprocess.run(
        [
            str(bin_path("secure")),
            "init",
            "--dir",
            str(keys),
            "--endpoint",
            f"tls/127.0.0.1:{port}",
        ],
        check=True,
        cwd=ROOT,
        capture_output=True,
    )
    hub = subprocess.Popen(
        [str(bin_path("hub")), "--config", str(keys / "zenoh" / "router.json5")],
        cwd=ROOT,
    )
    try:
        yield keys, port
    finally:
        hub.kill()
        hub.wait()


def _open(keys, role: str):
    return zenoh.open(zenoh.Config.from_file(str(keys / "zenoh" / f"{role}.json5")))


def test_python_roles_through_the_hub(secure_hub) -> None:
    keys, port = secure_hub
    got: queue.Queue[tuple[str, bytes]] = queue.Queue()
    with (
        _open(keys, "observer") as watcher,
        _open(keys, "trainer") as trainer,
        _open(keys, "observer") as other,
    ):
        watcher.declare_subscriber(
            "gaslift/py/**", lambda s: got.put((str(s.key_expr), s.payload.to_bytes()))
        )
        time.sleep(0.5)
        other.put("gaslift/py/plant/meas", b"forged")
        trainer.put("gaslift/py/trainer/status", b"ok")
        key, payload = got.get(timeout=20)
        assert (key, payload) == ("gaslift/py/trainer/status", b"ok")
        time.sleep(0.5)
        assert got.empty(), "the observer's forged measurement got through"

    # The CA alone, no client certificate: the TLS handshake fails and no session opens.
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["tls/127.0.0.1:{port}"]')
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5(
        "transport/link/tls/root_ca_certificate", f'"{keys / "tls" / "ca.pem"}"'
    )
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def _posterior_v(version: int, out) -> None:
    """The shipped posterior relabelled as `version` (a push must be newer than what serves)."""
    from safetensors.numpy import load, save

    blob = (ROOT / "models" / "default.safetensors").read_bytes()
    n = int.from_bytes(blob[:8], "little")
    meta = json.loads(blob[8 : 8 + n])["__metadata__"]
    spec = json.loads(meta["spec"])
    spec["version"] = version
    out.write_bytes(save(load(blob), metadata={**meta, "spec": json.dumps(spec)}))


def test_python_push_on_the_secure_bus_is_the_trainers_alone(
    secure_hub, tmp_path
) -> None:
    """`offline_train push --zenoh-config` with the trainer's config reaches the real twin and is
    accepted; the same signed file pushed with the operator's config never reaches it."""
    keys, _port = secure_hub
    z = keys / "zenoh"
    procs = [
        subprocess.Popen(
            [
                str(bin_path("plant")),
                "--config",
                str(z / "plant.json5"),
                "--speed",
                "20",
            ]
            + ["--duration", "100000", "--site", "pysec"],
            cwd=ROOT,
            stderr=subprocess.DEVNULL,
        ),
        subprocess.Popen(
            [
                str(bin_path("twin")),
                "--config",
                str(z / "twin.json5"),
                "--site",
                "pysec",
                "--no-cognition",
            ]
            + [
                "--trusted-key",
                str(keys / "trainer.pub.pem"),
                "--state-dir",
                str(tmp_path / "state"),
            ],
            cwd=ROOT,
            stderr=subprocess.DEVNULL,
        ),
    ]
    try:
        post = tmp_path / "v7.safetensors"
        _posterior_v(7, post)

        def push(role: str) -> subprocess.CompletedProcess:
            cmd = [
                sys.executable,
                "-m",
                "offline_train",
                "push",
                str(post),
                "--site",
                "pysec",
            ]
            cmd += [
                "--zenoh-config",
                str(z / f"{role}.json5"),
                "--signing-key",
                str(keys / "trainer.key.pem"),
            ]
            return subprocess.run(
                cmd,
                check=False,
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=120,
                env={**os.environ},
            )

        # The twin needs a moment to come up behind the router.
        for _ in range(20):
            r = push("trainer")
            if r.returncode == 0:
                break
            time.sleep(1)
        assert r.returncode == 0 and "accepted version 7" in r.stdout, (
            r.stdout + r.stderr
        )
        r = push("operator")
        assert r.returncode != 0 and "no twin answered" in r.stderr, r.stdout + r.stderr
    finally:
        for p in procs:
            p.kill()
            p.wait()
