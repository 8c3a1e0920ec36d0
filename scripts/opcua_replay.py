"""A rig record behind an OPC UA server that is not ours: asyncua's server replays a table
(CSV or Parquet, the tag map of docs/DATA_SOURCE.md with each signal's `node`) row by row,
each tag a Double variable at its NodeId, each value stamped at its recorded time, so that
`plant source opc.tcp://...` can be tested and demonstrated against an independent
implementation of the protocol (docs/OPCUA.md, issue #29).

    python scripts/opcua_replay.py runs/rig/hrto1.parquet --tags hrto1.opcua.tags.toml \\
        --port 4840 --speed 1 --security Basic256Sha256:SignAndEncrypt --cert-dir state/opcua/server

The server's certificate (self-signed, made on first use) is `CERT_DIR/server_cert.der`: copy
it into the source's `PKI/trusted/` to trust it. A missing cell is served as a Bad status
(BadNoData) with no value, the way a historian serves a hole. `--speed N` plays N times the
recorded pace with the stamps still at the recorded times (1 = real time). The tag map's
`[setpoints]` are served as writable Double variables (read-only with
`--read-only-setpoints`, as a controller in local mode refuses writes). The replay waits
for a subscription before its first row (`--wait-subscription`), so that a source that is not
up yet misses nothing; it prints `READY <url>` when it serves, `START <stamp0>` at its first
row and `DONE <rows>` at the end, and then keeps serving the last values until it is stopped.

What a plant floor does to a tag, for the source's tests: `--retype COLUMN@ROW` serves the
tag's value as text from that row on (a PLC program change), `--delete COLUMN@ROW` deletes its
node, and `--bad COLUMN@ROW+N` serves N rows of BadSensorFailure.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import datetime as dt
import ipaddress
import math
import os
import sys
import time
import tomllib
from pathlib import Path

from asyncua import Server, ua
from asyncua.crypto import cert_gen
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.server.user_managers import UserManager
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID
from tqdm import tqdm

APP_URI = "urn:gaslift-twin:opcua-replay"
PASSWORD_ENV = "GASLIFT_OPCUA_PASSWORD"
POLICIES = {
    "Basic256Sha256:SignAndEncrypt": ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    "Basic256Sha256:Sign": ua.SecurityPolicyType.Basic256Sha256_Sign,
    "Aes256Sha256RsaPss:SignAndEncrypt": ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt,
    "Aes256Sha256RsaPss:Sign": ua.SecurityPolicyType.Aes256Sha256RsaPss_Sign,
    "none": ua.SecurityPolicyType.NoSecurity,
}


def read_table(path: Path) -> tuple[list[str], list[list[float | None]]]:
    """Columns and rows of a CSV or Parquet table, `None` for a missing cell."""
    if path.suffix in (".parquet", ".pq"):
        import pyarrow.parquet as pq

        t = pq.read_table(path)
        cols = t.column_names
        data = [t.column(c).to_pylist() for c in cols]
        rows = []
        for vals in zip(*data, strict=True):
            row = []
            for v in vals:
                if isinstance(v, dt.datetime):
                    v = v.timestamp()
                row.append(
                    None
                    if v is None or (isinstance(v, float) and math.isnan(v))
                    else float(v)
                )
            rows.append(row)
        return cols, rows
    with path.open(newline="") as f:
        lines = [ln for ln in f if not ln.lstrip().startswith("#")]
    reader = csv.reader(lines)
    cols = next(reader)
    rows = []
    for r in reader:
        row = []
        for cell in r:
            c = cell.strip()
            row.append(None if c in ("", "NaN", "nan", "NA", "null", "-") else float(c))
        rows.append(row)
    return cols, rows


class OneUser(UserManager):
    """One user name and password (from the environment); anyone else is refused."""

    def __init__(self, name: str, password: str) -> None:
        self.name, self.password = name, password

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if username == self.name and password == self.password:
            return User(role=UserRole.User)
        return None


async def certificate(cert_dir: Path) -> tuple[Path, Path]:
    """The server's key and self-signed certificate, made on first use."""
    cert_dir.mkdir(parents=True, exist_ok=True)
    key_path, cert_path = cert_dir / "server_key.pem", cert_dir / "server_cert.der"
    if not (key_path.exists() and cert_path.exists()):
        key = cert_gen.generate_private_key()
        key_path.write_bytes(cert_gen.dump_private_key_as_pem(key))
        names = [
            x509.UniformResourceIdentifier(APP_URI),
            x509.DNSName("localhost"),
            x509.DNSName("127.0.0.1"),
            x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
        ]
        cert = cert_gen.generate_self_signed_app_certificate(
            key,
            "gaslift-twin OPC UA replay",
            {"organizationName": "gaslift-twin"},
            names,
            extended=[ExtendedKeyUsageOID.SERVER_AUTH],
            days=365,
        )
        from cryptography.hazmat.primitives.serialization import Encoding

        cert_path.write_bytes(cert.public_bytes(Encoding.DER))
    return key_path, cert_path


async def subscribed(server: Server) -> bool:
    """Whether any client has a subscription with monitored items."""
    subs = server.iserver.subscription_service.subscriptions
    return any(s.monitored_item_srv._monitored_items for s in subs.values())


async def main(a: argparse.Namespace) -> int:
    tags = tomllib.loads(a.tags.read_text())
    cols, rows = read_table(a.table)
    tcol = cols.index(tags["table"]["time_column"])
    scale = 1e-3 if tags["table"].get("time_unit", "s") == "ms" else 1.0
    signals = []
    for name, spec in tags["signals"].items():
        if "node" not in spec:
            print(f"tag map {a.tags}: signals.{name!r}.node: missing", file=sys.stderr)
            return 2
        signals.append(
            (name, ua.NodeId.from_string(spec["node"]), cols.index(spec["column"]))
        )
    user_manager = None
    if a.user:
        pw = os.environ.get(PASSWORD_ENV)
        if pw is None:
            print(
                f"--user {a.user}: set the password in ${PASSWORD_ENV}", file=sys.stderr
            )
            return 2
        user_manager = OneUser(a.user, pw)
    server = Server(user_manager=user_manager)
    await server.init()
    url = f"opc.tcp://127.0.0.1:{a.port}/gaslift/"
    server.set_endpoint(url)
    server.set_server_name("gaslift-twin OPC UA replay (asyncua)")
    await server.set_application_uri(APP_URI)
    server.set_security_policy([POLICIES[a.security]])
    if a.user:
        server.set_identity_tokens([ua.UserNameIdentityToken])
    if a.security != "none":
        key_path, cert_path = await certificate(a.cert_dir)
        await server.load_certificate(str(cert_path))
        await server.load_private_key(str(key_path))
    top = max(n.NamespaceIndex for _, n, _ in signals)
    k = 0
    while len(await server.get_namespace_array()) <= top:
        await server.register_namespace(f"urn:gaslift-twin:replay:{k}")
        k += 1
    rig = await server.nodes.objects.add_object(
        ua.NodeId("Rig", top), ua.QualifiedName("Rig", top)
    )
    for name, node, _ in signals:
        var = await rig.add_variable(
            node,
            ua.QualifiedName(name, node.NamespaceIndex),
            0.0,
            varianttype=ua.VariantType.Double,
        )
        await var.set_writable(False)
        # Until the replay writes it, a tag has no value: say so, as a plant's server does.
        await server.write_attribute_value(
            node,
            ua.DataValue(
                StatusCode=ua.StatusCode(ua.StatusCodes.BadWaitingForInitialData)
            ),
        )
    # The setpoints a client may write (the tag map's [setpoints]), as a plant's controller
    # exposes them; their first value is the table's column of the same name, if any.
    for name, spec in tags.get("setpoints", {}).items():
        node = ua.NodeId.from_string(spec["node"])
        col = node.Identifier if isinstance(node.Identifier, str) else None
        first = next(
            (
                r[cols.index(col)]
                for r in rows
                if col in cols and r[cols.index(col)] is not None
            ),
            0.0,
        )
        var = await rig.add_variable(
            node,
            ua.QualifiedName(f"{name}.sp", node.NamespaceIndex),
            float(first),
            varianttype=ua.VariantType.Double,
        )
        await var.set_writable(not a.read_only_setpoints)
    async with server:
        print(f"READY {url}", flush=True)
        deadline = time.monotonic() + a.wait_subscription
        while (
            a.wait_subscription > 0
            and not await subscribed(server)
            and time.monotonic() < deadline
        ):
            await asyncio.sleep(0.05)
        body = [r for r in rows if r[tcol] is not None][a.skip_rows :]
        if a.rows:
            body = body[: a.rows]
        t_first = body[0][tcol] * scale
        stamp0 = time.time() if a.stamp0 is None else a.stamp0
        start = time.monotonic()
        print(f"START {stamp0:.6f}", flush=True)
        deleted: set[str] = set()
        for i, r in enumerate(
            tqdm(body, desc="replay", unit="row", disable=a.quiet, file=sys.stderr)
        ):
            t_rec = r[tcol] * scale - t_first
            wait = t_rec / a.speed - (time.monotonic() - start)
            if wait > 0:
                await asyncio.sleep(wait)
            stamp = dt.datetime.fromtimestamp(stamp0 + t_rec, dt.UTC)
            for _, node, col in signals:
                v = r[col]
                column = cols[col]
                if column in deleted:
                    continue
                if a.delete.get(column) == i:
                    # The tag disappears from the server's address space.
                    await server.delete_nodes([server.get_node(node)])
                    deleted.add(column)
                    continue
                lo, n = a.bad.get(column, (-1, 0))
                if lo <= i < lo + n:
                    dv = ua.DataValue(
                        StatusCode=ua.StatusCode(ua.StatusCodes.BadSensorFailure),
                        SourceTimestamp=stamp,
                        ServerTimestamp=stamp,
                    )
                elif v is not None and i >= a.retype.get(column, len(body)):
                    # The tag changes type (a PLC program change): its DataType becomes
                    # String and its value is cleared (asyncua checks a write against the
                    # type of the value it holds), then it is served as text.
                    if i == a.retype[column]:
                        await server.write_attribute_value(
                            node,
                            ua.DataValue(
                                ua.Variant(
                                    ua.NodeId(ua.ObjectIds.String),
                                    ua.VariantType.NodeId,
                                )
                            ),
                            ua.AttributeIds.DataType,
                        )
                        cleared = ua.DataValue(
                            SourceTimestamp=stamp, ServerTimestamp=stamp
                        )
                        cleared.Value = None
                        await server.write_attribute_value(node, cleared)
                    dv = ua.DataValue(
                        ua.Variant(f"{v:.3f}", ua.VariantType.String),
                        SourceTimestamp=stamp,
                        ServerTimestamp=stamp,
                    )
                elif v is None:
                    dv = ua.DataValue(
                        StatusCode=ua.StatusCode(ua.StatusCodes.BadNoData),
                        SourceTimestamp=stamp,
                        ServerTimestamp=stamp,
                    )
                else:
                    dv = ua.DataValue(
                        ua.Variant(v, ua.VariantType.Double),
                        SourceTimestamp=stamp,
                        ServerTimestamp=stamp,
                    )
                await server.write_attribute_value(node, dv)
        print(f"DONE {len(body)}", flush=True)
        while True:
            await asyncio.sleep(3600)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("table", type=Path)
    p.add_argument(
        "--tags",
        type=Path,
        required=True,
        help="the tag map, each signal with its `node`",
    )
    p.add_argument("--port", type=int, default=4840)
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="N times the recorded pace (stamps stay at the recorded times)",
    )
    p.add_argument(
        "--security", choices=sorted(POLICIES), default="Basic256Sha256:SignAndEncrypt"
    )
    p.add_argument("--cert-dir", type=Path, default=Path("state/opcua/server"))
    p.add_argument(
        "--user", help=f"require this user name (the password from ${PASSWORD_ENV})"
    )
    p.add_argument("--skip-rows", type=int, default=0, help="start at row N")
    p.add_argument("--rows", type=int, default=0, help="replay only N rows")
    p.add_argument(
        "--stamp0",
        type=float,
        help="the first row's stamp [s since the epoch; default: now]",
    )
    p.add_argument(
        "--wait-subscription",
        type=float,
        default=60.0,
        help="wait up to S s for a subscription first",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--retype",
        action="append",
        default=[],
        metavar="COLUMN@ROW",
        help="from replayed row ROW on, serve COLUMN's value as a String (repeatable)",
    )
    p.add_argument(
        "--delete",
        action="append",
        default=[],
        metavar="COLUMN@ROW",
        help="delete COLUMN's node at replayed row ROW (repeatable)",
    )
    p.add_argument(
        "--bad",
        action="append",
        default=[],
        metavar="COLUMN@ROW+N",
        help="serve COLUMN with BadSensorFailure for N rows from ROW (repeatable)",
    )
    p.add_argument(
        "--read-only-setpoints",
        action="store_true",
        help="refuse every write (a controller in local mode)",
    )
    a = p.parse_args(argv)

    def at(flag: str, items: list[str]) -> dict:
        out = {}
        for it in items:
            col, _, where = it.rpartition("@")
            lo, _, n = where.partition("+")
            if not col or not lo.isdigit() or (flag == "--bad") != n.isdigit():
                form = "COLUMN@ROW+N" if flag == "--bad" else "COLUMN@ROW"
                p.error(f"{flag} {it}: expected {form}")
            out[col] = (int(lo), int(n)) if flag == "--bad" else int(lo)
        return out

    a.retype, a.delete, a.bad = (
        at("--retype", a.retype),
        at("--delete", a.delete),
        at("--bad", a.bad),
    )
    if not a.speed > 0:
        p.error(f"--speed {a.speed}: must be positive")
    return a


if __name__ == "__main__":
    try:
        sys.exit(asyncio.run(main(parse())))
    except KeyboardInterrupt:
        sys.exit(0)
