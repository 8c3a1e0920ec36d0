"""river's detectors on streams laid out as `sensitivity batch --streams` writes them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from offline_train import detector_compare as dc


def write_streams(run: Path, runs: list[tuple[str, str, float | None, np.ndarray, list[float]]]) -> None:
    (run / "streams").mkdir(parents=True)
    entries = []
    for i, (label, kind, fault_t, z, cusum) in enumerate(runs):
        f = f"run{i:03}.f32"
        z.astype("<f4").tofile(run / "streams" / f)
        entries.append(
            {
                "label": label,
                "kind": kind,
                "fault_t_s": fault_t,
                "simulated_s": float(len(z)),
                "samples": len(z),
                "file": f,
                "cusum_alarms_t_s": cusum,
            }
        )
    idx = {
        "schema_version": 1,
        "what": "test",
        "gain": 0.03,
        "kappa": 1.0,
        "h": 16.0,
        "dt_s": 1.0,
        "targets": ["well1.q_l_lpm", "well1.p_rh_bar"],
        "runs": entries,
    }
    (run / "streams" / "index.json").write_text(json.dumps(idx))


def test_a_shift_is_found_and_quiet_noise_scored_by_the_rule(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    quiet = rng.normal(size=(40_000, 2))
    quiet[1000:1300] = np.nan  # a hold: the detectors start afresh after it
    stress = 1.2 * rng.normal(size=(10_000, 2))
    fault = rng.normal(size=(3000, 2))
    fault[2000:, 0] += 2.0  # a 2-sigma shift of one target at t = 2000 s
    write_streams(
        tmp_path,
        [
            ("nofault/seed1", "nofault", None, quiet, [5000.0]),
            ("stress/seed1", "stress", None, stress, []),
            ("shift/seed1", "fault", 2000.0, fault, [1500.0, 2012.0]),
        ],
    )
    rep = dc.compare(tmp_path, workers=1, min_arl_days=0.0)
    rows = {r["detector"]: r for r in rep["rows"]}
    cusum = next(r for name, r in rows.items() if name.startswith("CUSUM"))
    # The CUSUM's row is recomputed from its alarm times: one no-fault alarm and one before
    # the fault are false; the one after it is a 12-s delay.
    assert cusum["false_alarms"] == 2 and cusum["delays_s"] == {"shift": [12.0]}
    assert cusum["arl_days_lower95"] == pytest.approx(cusum["nofault_days"] / dc.poisson_upper95(2))
    # Page-Hinkley at the CUSUM's own scale finds a 2-sigma shift within a minute.
    ph = rows["PageHinkley(delta=1, threshold=16)"]
    (d,) = ph["delays_s"]["shift"]
    assert d is not None and 0 <= d <= 60, ph
    assert all(r["fault_runs"] == 1 for r in rep["rows"])
    assert rep["river_best"] in rows
    text = dc.table(rep)
    assert "PageHinkley(delta=1, threshold=16)" in text and "per fault" in text


def test_poisson_bound_is_the_exact_one() -> None:
    # 0 events: -ln(0.05) = 2.996; the Rust batch's bisection gives the same.
    assert dc.poisson_upper95(0) == pytest.approx(2.9957, abs=1e-4)
    assert dc.poisson_upper95(3) == pytest.approx(7.7537, abs=1e-4)


def test_a_stream_of_the_wrong_length_names_its_file(tmp_path: Path) -> None:
    write_streams(tmp_path, [("nofault/seed1", "nofault", None, np.zeros((100, 2)), [])])
    idx = json.loads((tmp_path / "streams" / "index.json").read_text())
    idx["runs"][0]["samples"] = 101
    (tmp_path / "streams" / "index.json").write_text(json.dumps(idx))
    with pytest.raises(SystemExit, match=r"run000\.f32: 200 values, the index says 101 samples"):
        dc.compare(tmp_path, workers=1)
    del idx["runs"][0]["kind"]
    (tmp_path / "streams" / "index.json").write_text(json.dumps(idx))
    with pytest.raises(SystemExit, match=r"runs\[0\]\.kind: missing"):
        dc.compare(tmp_path, workers=1)
