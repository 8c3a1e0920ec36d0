"""The safetensors posterior of docs/CONTRACTS.md: tensors, ``__metadata__`` and read-back."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load, save

from .band import BandSpec
from .narx import NetSpec, flatten, param_shapes, unflatten

FORMAT = "gaslift-twin-posterior"
SCHEMA_VERSION = 1


@dataclass
class PosteriorFile:
    spec: dict[str, Any]
    nets: list[NetSpec]
    thetas: list[np.ndarray]
    """Per network ``[K, P]`` flat parameters (posterior order)."""

    @property
    def k(self) -> int:
        return self.thetas[0].shape[0]


def build_spec(
    nets: Sequence[NetSpec], version: int, band: BandSpec, provenance: Mapping[str, Any], dt_s: float = 1.0
) -> dict[str, Any]:
    if version < 1:
        raise ValueError(f"posterior version must be a positive integer, got {version}")
    return {
        "schema_version": SCHEMA_VERSION,
        "version": int(version),
        "dt_s": float(dt_s),
        "networks": [n.to_json() for n in nets],
        "band": band.to_json(),
        "provenance": dict(provenance),
    }


def to_bytes(
    nets: Sequence[NetSpec],
    thetas: Sequence[np.ndarray],
    version: int,
    band: BandSpec,
    provenance: Mapping[str, Any],
    dtype: str = "float32",
    dt_s: float = 1.0,
) -> bytes:
    """Serialise K members of every network; every network must have the same K."""
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be float32 or float64, got {dtype!r}")
    ks = {t.shape[0] for t in thetas}
    if len(ks) != 1:
        raise ValueError(f"every network needs the same number of members, got {sorted(ks)}")
    tensors: dict[str, np.ndarray] = {}
    for spec, theta in zip(nets, thetas, strict=True):
        if not np.isfinite(theta).all():
            raise ValueError(f"network {spec.name}: non-finite weights")
        parts = unflatten(torch.as_tensor(np.asarray(theta, dtype=np.float64)), spec.layer_sizes)
        for name, _ in param_shapes(spec.layer_sizes):
            tensors[f"{spec.name}.{name}"] = np.ascontiguousarray(parts[name].numpy().astype(dtype))
    meta = {
        "format": FORMAT,
        "schema_version": str(SCHEMA_VERSION),
        "spec": json.dumps(build_spec(nets, version, band, provenance, dt_s)),
    }
    return save(tensors, metadata=meta)


def write(path: str | Path, data: bytes) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(data)


def read(path_or_bytes: str | Path | bytes) -> PosteriorFile:
    """Read a posterior back (tensors and spec), checking names and shapes against the spec."""
    data = path_or_bytes if isinstance(path_or_bytes, bytes) else Path(path_or_bytes).read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    meta = header.get("__metadata__") or {}
    if meta.get("format") != FORMAT:
        raise ValueError(f"__metadata__.format is {meta.get('format')!r}, expected {FORMAT!r}")
    spec = json.loads(meta["spec"])
    tensors = load(data)
    nets = [NetSpec.from_json(d) for d in spec["networks"]]
    thetas = []
    for ns in nets:
        parts = {}
        for name, shape in param_shapes(ns.layer_sizes):
            key = f"{ns.name}.{name}"
            if key not in tensors:
                raise KeyError(f"tensor {key} missing from the posterior file")
            t = tensors[key]
            if tuple(t.shape[1:]) != shape:
                raise ValueError(f"tensor {key}: shape {list(t.shape)}, expected [K, {', '.join(map(str, shape))}]")
            parts[name] = torch.as_tensor(t.astype(np.float64))
        thetas.append(flatten(parts, ns.layer_sizes).numpy())
    return PosteriorFile(spec, nets, thetas)
