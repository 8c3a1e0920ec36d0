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

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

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


def public_key(key: Ed25519PrivateKey) -> Ed25519PublicKey:
    """The public half of a signing key (a trainer trusts what it signed itself)."""
    return key.public_key()


def load_public_keys(paths: list[str | Path]) -> list[Ed25519PublicKey]:
    """Read PEM public keys (SubjectPublicKeyInfo, ed25519); errors name the file."""
    out = []
    for path in paths:
        p = Path(path)
        try:
            k = serialization.load_pem_public_key(p.read_bytes())
        except (OSError, ValueError) as e:
            raise ValueError(f"trusted key {p}: {e}") from None
        if not isinstance(k, Ed25519PublicKey):
            raise ValueError(f"trusted key {p}: not an ed25519 public key ({type(k).__name__})")
        out.append(k)
    return out


def verify(data: bytes, sig: bytes | None, trusted: list[Ed25519PublicKey]) -> str:
    """Check a signature document over ``data`` against ``trusted`` (``bus::signing``'s rule).

    Returns the signer's key as hex; raises ``ValueError`` with the reason to report (unsigned,
    unreadable, an untrusted key, a signature that does not match the bytes)."""
    if sig is None:
        raise ValueError("unsigned posterior: only posteriors signed by a trusted key are taken")
    try:
        doc = json.loads(sig)
        if doc.get("schema_version") != SCHEMA_VERSION or doc.get("alg") != "ed25519":
            raise ValueError(f"schema_version {doc.get('schema_version')!r}, alg {doc.get('alg')!r}")
        pub = bytes.fromhex(doc["public_key"])
        raw = bytes.fromhex(doc["signature"])
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"signature: unreadable ({e})") from None
    raw_of = {k.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw): k for k in trusted}
    key = raw_of.get(pub)
    if key is None:
        raise ValueError(f"signed by an untrusted key {pub.hex()[:16]}… ({len(trusted)} trusted key(s))")
    try:
        key.verify(raw, data)
    except InvalidSignature:
        raise ValueError("bad signature: it does not match the posterior's bytes") from None
    return pub.hex()


def verify_file(path: str | Path, trusted: list[Ed25519PublicKey]) -> bytes:
    """A posterior file's bytes, once ``<path>.sig`` verifies under ``trusted``."""
    p = Path(path)
    data = p.read_bytes()
    sp = p.with_name(p.name + ".sig")
    try:
        sig = sp.read_bytes()
    except OSError as e:
        raise ValueError(f"{sp}: {e}") from None
    try:
        verify(data, sig, trusted)
    except ValueError as e:
        raise ValueError(f"{sp}: {e}") from None
    return data
