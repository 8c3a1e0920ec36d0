"""Transfer learning of a posterior to a real plant before its records stream.

``python -m offline_train adapt --model models/default.safetensors TABLE... --window-s 0:240
--out FILE.safetensors`` takes the calibration windows of the given records (the data source's
table format, docs/DATA_SOURCE.md: sensors only, never the tag map's ``[truth]``) and retrains
the posterior's networks on them exactly as the online service retrains on process data
(``serve.handle_request`` with a process-data request: fine-tuning from the serving networks,
then MCMC from the fine-tuned mean, the band's noise term refitted): the twin adapts to the
plant it is going to watch, on data it is allowed to see (the first minutes, other records).
"""

from __future__ import annotations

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


def adapt(
    model: Path,
    tables: list[Path],
    out: Path,
    window_s: tuple[float, float] = (0.0, 240.0),
    config: str = "online",
    block_samples: int = 60,
    wells: tuple[int, ...] = (1, 2, 3),
) -> dict[str, Any]:
    """Retrain ``model``'s networks of ``wells`` on the records' windows; write the new posterior."""
    from . import export, serve

    if not tables:
        raise ValueError("adapt: give at least one table")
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
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(result.blob)
    retrained = result.spec["provenance"]["retrained"]
    return {
        "posterior": str(out),
        "version": result.version,
        "records": [t.name for t in tables],
        "window_s": list(window_s),
        "rows": len(samples),
        "val_coverage": {n: r["val_coverage"] for n, r in retrained.items()},
        "val_mse": {n: (r["val_mse_before"], r["val_mse_after"]) for n, r in retrained.items()},
        "wall_s": result.wall_s.get("total_before_push"),
    }
