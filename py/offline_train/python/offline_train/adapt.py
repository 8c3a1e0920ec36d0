"""Transfer learning of a posterior to a real plant before its records stream.

``python -m offline_train adapt --model models/default.safetensors TABLE... --window-s 0:240
--out FILE.safetensors`` takes the calibration windows of the given records (the data source's
table format, docs/DATA_SOURCE.md: sensors only, never the tag map's ``[truth]``) and retrains
the posterior's networks on them exactly as the online service retrains on process data
(``serve.handle_request`` with a process-data request: fine-tuning from the serving networks,
then MCMC from the fine-tuned mean, the band's noise term refitted): the twin adapts to the
plant it is going to watch, on data it is allowed to see (the first minutes, other records).

The posterior's provenance (``provenance.adapt``) lists the records and the seconds of each
that it saw: per record the window, and inside it the blocks the networks were trained on and
the validation blocks (early stopping, the free run's validation and the band's noise_std
calibration). The coverage the retraining reports (``val_coverage``) is on those validation
blocks, the rows the noise term was calibrated on, so it meets its target by construction;
``hold_out`` records, never trained or calibrated on, give the band's coverage on data it never
saw (``provenance.adapt.held_out``). ``python -m offline_train.adapt`` takes ``--hold-out``
(and ``--score``: a posterior's held-out coverage without retraining it; ``--annotate``: the
provenance written into a posterior adapted before it was recorded, its tensors untouched).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from . import calibrate
from .msgs import Meas, ProcessData, RetrainRequest, WellMeas


def samples_of(tables: list[Path], window_s: tuple[float, float]) -> list[Meas]:
    """The windows' rows as plant/meas samples; each record (and each hole) is a new segment."""
    out: list[Meas] = []
    seq = 0
    for t in tables:
        rec = calibrate.read_record(t)
        s = rec.signals
        for k in calibrate.window(rec, *window_s):
            vals = [s[name][k] for name in calibrate.SIGNALS]
            if not np.isfinite(vals).all():
                seq += 2  # a seq gap: process_data starts a new experiment after a hole
                continue
            wells = [
                WellMeas(
                    well=i,
                    q_g_slpm=float(s[f"well{i}.q_g_slpm"][k]),
                    q_l_lpm=float(s[f"well{i}.q_l_lpm"][k]),
                    p_rh_bar=float(s[f"well{i}.p_rh_bar"][k]),
                )
                for i in (1, 2, 3)
            ]
            out.append(Meas(rec.name, seq, float(rec.t_s[k] - rec.t_s[0]), float(s["p_pump_bar"][k]), wells))
            seq += 1
        seq += 2
    return out


def _columns(samples: list[Meas]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Samples as regressor columns (the signal names) and a segment id per row (a seq gap, a
    hole or a new record, starts a new one: no lag reaches across)."""
    cols = {"p_pump_bar": np.array([m.p_pump_bar for m in samples])}
    for i in (1, 2, 3):
        for v in ("q_g_slpm", "q_l_lpm", "p_rh_bar"):
            cols[f"well{i}.{v}"] = np.array([getattr(m.wells[i - 1], v) for m in samples])
    seq = np.array([m.seq for m in samples])
    seg = np.cumsum(np.r_[0, seq[1:] != seq[:-1] + 1])
    return cols, seg


def held_out_coverage(posterior: bytes, tables: list[Path], window_s: tuple[float, float]) -> dict[str, Any]:
    """One-step-ahead coverage of the posterior's band, per network, on the records' windows."""
    from . import band as bandmod
    from . import export, narx

    post = export.read(posterior)
    b = post.spec["band"]
    spec = bandmod.BandSpec(kind=b["kind"], lower_q=b["lower_q"], upper_q=b["upper_q"], noise_k=b["noise_k"])
    samples = samples_of(tables, window_s)
    cols, seg = _columns(samples)
    out: dict[str, Any] = {}
    for net, theta in zip(post.nets, post.thetas, strict=True):
        x, y, _ = narx.build_xy(cols, seg, net.regressors, net.target)
        _, lo, hi = bandmod.band(bandmod.ensemble_predict(net, theta, x), net.noise_std, spec)
        out[net.name] = {"coverage": bandmod.coverage(y, lo, hi), "rows": len(y)}
    return {
        "records": [t.name for t in tables],
        "window_s": list(window_s),
        "one_step_coverage": out,
        "target_coverage": (post.spec.get("provenance") or {}).get("band", {}).get("target_coverage"),
    }


def _spans(t_s: np.ndarray, dt_s: float) -> list[list[float]]:
    """[start, end) seconds of the runs of consecutive samples in ``t_s`` (sorted)."""
    if len(t_s) == 0:
        return []
    breaks = np.flatnonzero(np.diff(t_s) > 1.5 * dt_s)
    starts = np.r_[0, breaks + 1]
    ends = np.r_[breaks, len(t_s) - 1]
    return [[float(t_s[a]), float(t_s[e] + dt_s)] for a, e in zip(starts, ends, strict=True)]


def seen(
    tables: list[Path], samples: list[Meas], window_s: tuple[float, float], cfg: Any, block_samples: int
) -> dict[str, Any]:
    """Per record: the window, and the seconds (from the record's first row) of the blocks the
    retraining trained on and of those it validated and calibrated the band on. The split is
    the one ``serve.handle_request`` makes (the same functions, the same seed)."""
    from . import serve

    req = ProcessData(from_seq=samples[0].seq, to_seq=samples[-1].seq, recording=None, samples=samples)
    td = serve.process_data(req, block_samples)
    exp = td.columns["experiment"]
    _, val_ids = serve.split_train_val(exp, cfg.finetune.val_fraction, cfg.seed)
    is_val = np.isin(exp, val_ids)
    rec_of = np.array([m.run_id for m in samples])
    t_s = np.array([m.t_s for m in samples])
    out = {}
    for table in tables:
        name = table.stem
        mine = rec_of == name
        out[name] = {
            "file": table.name,
            "window_s": list(window_s),
            "rows": int(mine.sum()),
            "train_s": _spans(t_s[mine & ~is_val], 1.0),
            "validation_and_calibration_s": _spans(t_s[mine & is_val], 1.0),
        }
    return out


def _with_provenance(blob: bytes, extra: dict[str, Any]) -> bytes:
    """The posterior with ``provenance.adapt`` added to its spec (tensors unchanged)."""
    from safetensors.numpy import load as st_load
    from safetensors.numpy import save as st_save

    n = int.from_bytes(blob[:8], "little")
    meta = json.loads(blob[8 : 8 + n]).get("__metadata__", {})
    spec = json.loads(meta["spec"])
    spec.setdefault("provenance", {})["adapt"] = extra
    out = st_save(st_load(blob), metadata={**meta, "spec": json.dumps(spec)})
    try:
        from . import _native

        _native.Posterior.from_bytes(out)
    except ImportError:
        pass
    return out


def adapt(
    model: Path,
    tables: list[Path],
    out: Path,
    window_s: tuple[float, float] = (0.0, 240.0),
    config: str = "online",
    block_samples: int = 60,
    wells: tuple[int, ...] = (1, 2, 3),
    hold_out: list[Path] | None = None,
) -> dict[str, Any]:
    """Retrain ``model``'s networks of ``wells`` on the records' windows; write the new posterior.

    ``hold_out``: records scored on the same window, never trained or calibrated on."""
    from . import export, serve

    if not tables:
        raise ValueError("adapt: give at least one table")
    hold_out = list(hold_out or [])
    overlap = {t.resolve() for t in tables} & {h.resolve() for h in hold_out}
    if overlap:
        raise ValueError(f"adapt: {sorted(map(str, overlap))} both trained on and held out")
    parent = model.read_bytes()
    version = int(export.read(parent).spec["version"])
    samples = samples_of(tables, window_s)
    if len(samples) < 2 * block_samples:
        raise ValueError(f"adapt: {len(samples)} usable rows in the windows, need at least {2 * block_samples}")
    cfg = serve.load_config(config)
    cfg.process.block_samples = block_samples
    req = RetrainRequest(
        request_id=f"adapt-{out.stem}",
        run_id="adapt",
        seq=samples[-1].seq,
        t_s=0.0,
        posterior_version=version,
        wells=list(wells),
        data=ProcessData(from_seq=samples[0].seq, to_seq=samples[-1].seq, recording=None, samples=samples),
    )
    result = serve.handle_request(req, parent, cfg)
    prov: dict[str, Any] = {
        "model": model.name,
        "window_s": list(window_s),
        "block_samples": block_samples,
        "records": seen(tables, samples, window_s, cfg, block_samples),
    }
    if hold_out:
        prov["held_out"] = held_out_coverage(result.blob, hold_out, window_s)
    blob = _with_provenance(result.blob, prov)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(blob)
    retrained = result.spec["provenance"]["retrained"]
    return {
        "posterior": str(out),
        "version": result.version,
        "records": [t.name for t in tables],
        "window_s": list(window_s),
        "rows": len(samples),
        # On the validation blocks, the rows the noise term was calibrated on: not a test.
        "val_coverage": {n: r["val_coverage"] for n, r in retrained.items()},
        "held_out": prov.get("held_out"),
        "val_mse": {n: (r["val_mse_before"], r["val_mse_after"]) for n, r in retrained.items()},
        "wall_s": result.wall_s.get("total_before_push"),
    }


def annotate(
    model: Path,
    parent: Path,
    tables: list[Path],
    out: Path,
    window_s: tuple[float, float] = (0.0, 240.0),
    config: str = "online",
    block_samples: int = 60,
    hold_out: list[Path] | None = None,
) -> dict[str, Any]:
    """Write ``provenance.adapt`` into a posterior that ``adapt`` made before it recorded one.

    The records' split is recomputed by the same functions with the same seed as the training
    made it (``seen``); it is written only if it matches what the posterior says it trained on
    (its sample and block counts), so a wrong list of records is an error, not a record. The
    tensors are not touched; ``recorded`` says the entry was added afterwards."""
    from . import export, serve

    hold_out = list(hold_out or [])
    if {t.resolve() for t in tables} & {h.resolve() for h in hold_out}:
        raise ValueError("annotate: a record both trained on and held out")
    blob = model.read_bytes()
    post = export.read(blob)
    detail = (post.spec.get("provenance") or {}).get("data_detail") or {}
    if detail.get("mode") != "process_data":
        raise ValueError(f"annotate: {model} was not retrained on process data (provenance.data_detail.mode)")
    parent_version = int(export.read(parent.read_bytes()).spec["version"])
    if (post.spec.get("provenance") or {}).get("parent_version") != parent_version:
        raise ValueError(f"annotate: {model}'s provenance.parent_version is not {parent}'s version {parent_version}")
    samples = samples_of(tables, window_s)
    cfg = serve.load_config(config)
    cfg.process.block_samples = block_samples
    got = {"samples": len(samples), "blocks": len(samples) // block_samples, "block_samples": block_samples}
    want = {k: detail.get(k) for k in got}
    if got != want:
        raise ValueError(f"annotate: these records give {got}, {model} says it trained on {want}")
    prov: dict[str, Any] = {
        "model": parent.name,
        "window_s": list(window_s),
        "block_samples": block_samples,
        "records": seen(tables, samples, window_s, cfg, block_samples),
        "recorded": "after the training, by offline_train.adapt --annotate (the split recomputed)",
    }
    if hold_out:
        prov["held_out"] = held_out_coverage(blob, hold_out, window_s)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(_with_provenance(blob, prov))
    return prov


def main(argv: list[str] | None = None) -> int:
    """``python -m offline_train.adapt``: ``adapt`` with held-out records, or ``--score``."""
    ap = argparse.ArgumentParser(prog="python -m offline_train.adapt", description=__doc__.split("\n\n")[0])
    ap.add_argument("tables", type=Path, nargs="*", help="records whose windows to train on (tag maps beside)")
    ap.add_argument("--model", type=Path, default=Path("models/default.safetensors"), help="the posterior to adapt")
    ap.add_argument("--out", type=Path, help="the adapted posterior (.safetensors)")
    ap.add_argument("--window-s", default="0:240", help="window START:END [s] of each record")
    ap.add_argument("--config", default="online", help="the online service's config (file or packaged name)")
    ap.add_argument("--hold-out", type=Path, action="append", default=[], help="a record scored, never trained on")
    ap.add_argument("--score", action="store_true", help="only score --model on the --hold-out records")
    ap.add_argument(
        "--annotate",
        action="store_true",
        help="write provenance.adapt into --model (adapted on TABLES before it was recorded) as --out",
    )
    ap.add_argument("--parent", type=Path, default=Path("models/default.safetensors"), help="--annotate: the parent")
    args = ap.parse_args(argv)
    try:
        window_s = calibrate.window_arg(args.window_s)
        if args.score:
            if not args.hold_out:
                raise ValueError("--score needs at least one --hold-out record")
            res = held_out_coverage(args.model.read_bytes(), args.hold_out, window_s)
        elif args.annotate:
            if args.out is None:
                raise ValueError("--annotate needs --out (it may be --model itself)")
            res = annotate(
                args.model, args.parent, args.tables, args.out, window_s, args.config, hold_out=args.hold_out
            )
        else:
            if args.out is None:
                raise ValueError("--out is required (or --score)")
            res = adapt(args.model, args.tables, args.out, window_s, args.config, hold_out=args.hold_out)
    except (OSError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
