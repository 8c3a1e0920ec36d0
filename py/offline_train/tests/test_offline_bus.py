"""push_posterior over real zenoh on loopback, against a queryable that validates with twin_core."""

import json
import socket
import time

import numpy as np
import pytest
from conftest import require
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from offline_train import band as bandmod
from offline_train import bus, export, narx, signing
from offline_train.bus import PushRejected, parse_reply, push_posterior

zenoh = require("zenoh")
native = require("offline_train._native")


def test_parse_reply_understands_the_bus_message() -> None:
    ok = json.dumps({"schema_version": 1, "outcome": {"status": "accepted", "version": 7}}).encode()
    assert parse_reply(ok) == 7
    bad = json.dumps({"schema_version": 1, "outcome": {"status": "rejected", "reason": "tensor well1.q_l.w1: NaN"}})
    with pytest.raises(PushRejected, match=r"well1.q_l.w1: NaN"):
        parse_reply(bad.encode())
    with pytest.raises(PushRejected, match="unrecognised"):
        parse_reply(b'{"foo": 1}')


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _posterior(version: int, nan: bool = False) -> bytes:
    regs = narx.gaslift_regressors(1, 5, 2)
    spec = narx.NetSpec("well1.q_l", "well1.q_l_lpm", regs, [8], "relu", np.zeros(14), np.ones(14), 7.5, 1.0, 0.2)
    th = np.random.default_rng(0).normal(size=(4, narx.n_params(spec.layer_sizes)))
    blob = export.to_bytes([spec], [th], version, bandmod.BandSpec(), {})
    if nan:
        # Corrupt one weight after serialisation (the exporter refuses NaN itself).
        hdr = int.from_bytes(blob[:8], "little")
        b = bytearray(blob)
        b[8 + hdr : 8 + hdr + 4] = np.array([np.nan], dtype=np.float32).tobytes()
        blob = bytes(b)
    return blob


def test_push_posterior_round_trip(tmp_path) -> None:
    key = signing.generate(tmp_path / "k.pem", tmp_path / "k.pub.pem")
    port = _free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    serving = {"version": 1}

    def handler(query) -> None:
        try:
            # The signature travels as the attachment; check it as the twin does.
            doc = json.loads(query.attachment.to_bytes()) if query.attachment is not None else None
            if doc is None:
                raise ValueError("unsigned posterior")
            pub = Ed25519PublicKey.from_public_bytes(bytes.fromhex(doc["public_key"]))
            try:
                pub.verify(bytes.fromhex(doc["signature"]), query.payload.to_bytes())
            except InvalidSignature:
                raise ValueError("bad signature") from None
            p = native.Posterior.from_bytes(query.payload.to_bytes())
            v = json.loads(p.spec_json)["version"]
            if v <= serving["version"]:
                raise ValueError(f"version {v} is not newer than {serving['version']}")
            serving["version"] = v
            out = {"status": "accepted", "version": v}
        except (ValueError, native.NativeError) as e:
            out = {"status": "rejected", "reason": str(e)}
        query.reply(query.key_expr, json.dumps({"schema_version": 1, "outcome": out}))

    with zenoh.open(conf) as session:
        q = session.declare_queryable("gaslift/lab/twin/posterior", handler)
        time.sleep(0.3)
        ep = f"tcp/127.0.0.1:{port}"
        # Signed with a key object through the Rust client, and with the key file through
        # a Python session.
        assert push_posterior(_posterior(5), connect=ep, signing_key=key) == 5
        with zenoh.open(bus._session_config(ep)) as s2:
            time.sleep(0.3)
            assert push_posterior(_posterior(6), connect=ep, session=s2, signing_key=tmp_path / "k.pem") == 6
        with pytest.raises(PushRejected, match="unsigned"):
            push_posterior(_posterior(7), connect=ep)
        with pytest.raises(PushRejected, match="not newer"):
            push_posterior(_posterior(4), connect=ep, signing_key=key)
        with pytest.raises(PushRejected, match=r"(?i)finite|nan"):
            push_posterior(_posterior(9, nan=True), connect=ep, signing_key=key)
        q.undeclare()
    assert serving["version"] == 6


def test_native_push_reports_a_missing_hub_and_a_missing_twin(tmp_path) -> None:
    # Nothing listens on the port: the Rust client gives up after its timeout.
    dead = f"tcp/127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match="connect to"):
        native.push_posterior(_posterior(2), connect=dead, timeout_s=1.0)
    assert time.monotonic() - t0 < 15
    # A hub without a twin's queryable: the query times out, naming the key.
    port = _free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf):
        with pytest.raises(TimeoutError, match="twin/posterior"):
            native.push_posterior(_posterior(2), connect=f"tcp/127.0.0.1:{port}", timeout_s=1.0)
    # Paths work as well as bytes, and a missing file names itself.
    with pytest.raises(native.NativeError, match=r"nope\.safetensors"):
        native.push_posterior(tmp_path / "nope.safetensors", connect=dead)
    with pytest.raises(native.NativeError, match="bytes or a path"):
        native.push_posterior(42, connect=dead)
