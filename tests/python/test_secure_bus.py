"""The Python client on the authenticated bus: the configs `secure init` writes open in the
eclipse-zenoh package, the `hub` router (mutual TLS, default-deny roles) routes a trainer's
status to an observer, drops an observer's forged measurement, and refuses a client without a
certificate.

Needs the binaries: `cargo build --bins` (or set GASLIFT_BIN_DIR).
"""

from __future__ import annotations

import queue
import subprocess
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
