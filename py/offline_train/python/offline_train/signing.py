"""Sign posteriors for the twin: ed25519 over the file's exact bytes (``bus::signing``).

The twin accepts a pushed posterior only when it carries a signature by a key it trusts
(``config/twin.toml`` ``[signing] trusted_keys``), so a stolen bus credential alone cannot
swap the model. A signature is a small JSON document,
``{"schema_version": 1, "alg": "ed25519", "public_key": HEX, "signature": HEX}``, sent as the
push's zenoh attachment and written beside a file as ``<file>.sig``. Keys are standard PEM
files (PKCS#8 private, SubjectPublicKeyInfo public), the ones ``cargo run --bin secure -- init``
and ``openssl genpkey -algorithm ed25519`` write.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

#: Where ``secure init`` writes the trainer's key (relative to the repository root).
DEFAULT_SIGNING_KEY = Path("state/keys/trainer.key.pem")
SCHEMA_VERSION = 1


def load_key(path: str | Path) -> Ed25519PrivateKey:
    """Read a PEM PKCS#8 ed25519 private key; errors name the file."""
    p = Path(path)
    try:
        key = serialization.load_pem_private_key(p.read_bytes(), password=None)
    except FileNotFoundError:
        raise FileNotFoundError(
            f"signing key {p}: no such file (write one with `cargo run --bin secure -- init`, or pass --signing-key)"
        ) from None
    except ValueError as e:
        raise ValueError(f"signing key {p}: {e}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ValueError(f"signing key {p}: not an ed25519 key ({type(key).__name__})")
    return key


def generate(private: str | Path, public: str | Path) -> Ed25519PrivateKey:
    """A fresh key pair written as PEM (the private file readable by its owner only)."""
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(private, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    Path(public).write_bytes(
        key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    return key


def sign(data: bytes, key: Ed25519PrivateKey) -> bytes:
    """The signature document of ``data`` (JSON bytes, the push's attachment)."""
    pub = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    doc = {
        "schema_version": SCHEMA_VERSION,
        "alg": "ed25519",
        "public_key": pub.hex(),
        "signature": key.sign(data).hex(),
    }
    return json.dumps(doc, separators=(",", ":")).encode()


def sign_file(path: str | Path, key: Ed25519PrivateKey) -> Path:
    """Write ``<path>.sig`` beside a posterior file; return its path."""
    p = Path(path)
    out = p.with_name(p.name + ".sig")
    out.write_bytes(sign(p.read_bytes(), key))
    return out
