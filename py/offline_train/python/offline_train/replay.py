"""Replay one retraining of a scenario run, with another trainer seed or config.

``python -m offline_train replay --run runs/shifted --request 4 --seed 1 --out v_seed1.safetensors``
reads request 4 (the node's number: ``<twin run id>/4``) from the run's recording
(``run.mcap``, ``twin/retrain``), the posterior it was asked of from the run's own files (the
trainer's ``trainer/posterior_v<N>.safetensors``, or the run's signed start model
``keys/model.safetensors``), and trains it again as the service did, with ``--seed`` in place of
the config's. The result is a posterior file the optimiser's ``curve_check`` example can decide
on (docs/OPTIMIZER.md has the replays this made). It reads only what the run recorded and wrote:
the request as the trainer got it, nothing the plant alone knows.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from . import export
from .msgs import RetrainRequest
from .serve import handle_request, load_config, say


def read_request(run: Path, request: str) -> RetrainRequest:
    """Request ``request`` (its full id, or the node's number after the last ``/``) of a run."""
    from mcap.reader import make_reader

    path = run / "run.mcap"
    seen = []
    with path.open("rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(topics=["twin/retrain"]):
            req = RetrainRequest.from_bytes(message.data)
            seen.append(req.request_id)
            if req.request_id == request or req.request_id.rsplit("/", 1)[-1] == request:
                return req
    raise ValueError(f"{path}: no retrain request {request!r} on twin/retrain (it has {', '.join(seen) or 'none'})")


def posterior_of(run: Path, version: int) -> bytes:
    """Posterior ``version`` as the run had it: a pushed one, or the start model."""
    pushed = run / "trainer" / f"posterior_v{version}.safetensors"
    if pushed.is_file():
        return pushed.read_bytes()
    start = run / "keys" / "model.safetensors"
    if start.is_file():
        blob = start.read_bytes()
        v = int(export.read(blob).spec["version"])
        if v == version:
            return blob
    raise ValueError(f"{run}: posterior v{version} is neither {pushed} nor the run's start model {start}")


def replay(run: Path, request: str, seed: int | None, config: str, out: Path) -> Path:
    req = read_request(run, request)
    parent = posterior_of(run, req.posterior_version)
    init = None if req.init_version is None else posterior_of(run, req.init_version)
    cfg = load_config(config)
    if seed is not None:
        cfg = dataclasses.replace(cfg, seed=seed)
    res = handle_request(req, parent, cfg, say, init)
    export.write(out, res.blob)
    return out
