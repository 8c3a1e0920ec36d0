"""Push a posterior to a running twin over zenoh (the `twin/posterior` queryable).

A push on its own session goes through the Rust extension (``_native.push_posterior``: the
bus crate's client, the one the twin's own tests use).  A caller that keeps a session open
(the online service) pushes through the ``eclipse-zenoh`` Python package (same wire protocol
and minor version as the Rust bus crate) with ``session=``.  The twin answers a push with a
``bus::msg::PosteriorReply`` JSON document (accepted with the version now serving, or
rejected with the reason); a plain-text ``accepted N`` / ``rejected REASON`` reply is
understood too.
"""

from __future__ import annotations

import json
from pathlib import Path


class PushRejected(RuntimeError):
    """The twin refused the posterior; ``reason`` is its message."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"posterior rejected by the twin: {reason}")
        self.reason = reason


def _session_config(connect: str):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def parse_reply(payload: bytes) -> int:
    """The accepted version from a reply, or raise PushRejected with the reason."""
    text = payload.decode("utf-8", errors="replace").strip()
    try:
        msg = json.loads(text)
    except json.JSONDecodeError:
        msg = None
    if isinstance(msg, dict):
        # bus::msg::PosteriorReply: {"schema_version": 1, "outcome": {"status": "accepted",
        # "version": N}} or {"status": "rejected", "reason": "..."}.
        outcome = msg.get("outcome", msg)
        status = str(outcome.get("status", "")).lower() if isinstance(outcome, dict) else ""
        if status == "accepted":
            return int(outcome["version"])
        if status == "rejected":
            raise PushRejected(str(outcome.get("reason", text)))
        raise PushRejected(f"unrecognised reply from the twin: {text[:200]}")
    words = text.split(None, 1)
    if words and words[0].lower() == "accepted" and len(words) == 2:
        return int(words[1].strip().strip("{}"))
    raise PushRejected(words[1] if len(words) == 2 and words[0].lower() == "rejected" else text)


def push_posterior(
    path_or_bytes: str | Path | bytes,
    connect: str = "tcp/127.0.0.1:7447",
    site: str = "lab",
    timeout_s: float = 10.0,
    session=None,
    signing_key=None,
) -> int:
    """Send a posterior to ``gaslift/<site>/twin/posterior``; return the accepted version.

    ``session``: an open ``zenoh.Session`` to push through (a long-running caller such as the
    online service keeps one, with its routes already known); ``None``: the Rust client
    connects to ``connect`` for this push (``ConnectionError`` when nothing listens there).
    ``signing_key``: an ``Ed25519PrivateKey`` or the path of its PEM file
    (``offline_train.signing``); the twin rejects an unsigned push, so ``None`` is only for
    showing that it does.
    """
    data = path_or_bytes if isinstance(path_or_bytes, bytes) else Path(path_or_bytes).read_bytes()
    key = f"gaslift/{site}/twin/posterior"
    sig = None
    if signing_key is not None:
        from . import signing

        sk = signing.load_key(signing_key) if isinstance(signing_key, (str, Path)) else signing_key
        sig = signing.sign(data, sk)
    if session is not None:
        return _push(session, key, data, timeout_s, connect, sig)
    from . import _native

    try:
        return _native.push_posterior(data, connect=connect, site=site, timeout_s=timeout_s, signature=sig)
    except _native.PushRejected as e:
        raise PushRejected(str(e)) from None


def _push(session, key: str, data: bytes, timeout_s: float, connect: str, sig: bytes | None = None) -> int:
    for reply in session.get(key, payload=data, timeout=timeout_s, attachment=sig):
        if reply.ok is not None:
            return parse_reply(reply.ok.payload.to_bytes())
        raise PushRejected(reply.err.payload.to_string())
    raise TimeoutError(f"no twin answered on {key} via {connect} within {timeout_s} s")
