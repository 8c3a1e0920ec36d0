"""Transfer learning to the rig (adapt.py): the adapted posterior's provenance lists the records
and the seconds of each that it trained and calibrated on, and the band is scored on a record it
never saw (the coverage the retraining reports is on the rows its noise term was fitted to)."""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path

import pytest
from conftest import ROOT, require, rig_record
from offline_train import adapt, export, rig

require("offline_train._native")

MODEL = ROOT / "models" / "default.safetensors"
ADAPTED = ROOT / "models" / "rig_adapted.safetensors"
HELD_OUT = "SSRTO_results_trial_3"  # held out of the adaptation and of the calibration


def _table(tmp: Path, name: str) -> Path:
    return rig.import_rig(rig_record(name), tmp / f"{name}.parquet")[0]


def test_the_adapted_posterior_lists_the_records_and_seconds_it_saw(tmp_path: Path) -> None:
    train, held = [_table(tmp_path, "HRTO_results_trial_1")], [_table(tmp_path, HELD_OUT)]
    out = tmp_path / "adapted.safetensors"
    # The quick service config and one well: the provenance, not the fit, is under test.
    res = adapt.adapt(MODEL, train, out, (0.0, 240.0), config="quick", wells=(1,), hold_out=held)
    post = export.read(out)
    prov = post.spec["provenance"]["adapt"]
    assert prov["model"] == MODEL.name and prov["window_s"] == [0.0, 240.0]
    assert set(prov["records"]) == {"HRTO_results_trial_1"}
    r = prov["records"]["HRTO_results_trial_1"]
    assert r["file"] == "HRTO_results_trial_1.parquet" and r["rows"] == 240
    # The training and the validation (and band calibration) blocks tile the window.
    assert r["train_s"] and r["validation_and_calibration_s"]
    spans = sorted(r["train_s"] + r["validation_and_calibration_s"])
    assert spans[0][0] == pytest.approx(0.0, abs=0.01) and spans[-1][1] == pytest.approx(240.0, abs=0.01)
    for (_, end), (start, _) in pairwise(spans):
        assert start == pytest.approx(end, abs=0.01)
    # The held-out record is scored on its window, never trained on.
    h = prov["held_out"]
    assert h["records"] == [f"{HELD_OUT}.parquet"] and h["window_s"] == [0.0, 240.0]
    assert set(h["one_step_coverage"]) == {n.name for n in post.nets}
    assert res["held_out"] == h
    with pytest.raises(ValueError, match="both trained on and held out"):
        adapt.adapt(MODEL, train, out, hold_out=train)


def test_the_shipped_adapted_band_on_a_record_it_never_saw(tmp_path: Path) -> None:
    """models/README.md's held-out figure, recomputed (seconds): one step ahead on the first
    240 s of the held-out record. Below the 99.5 % the band was calibrated to on its own
    validation rows (97.0-100 %); the floor here is what a change must not fall under."""
    cov = adapt.held_out_coverage(ADAPTED.read_bytes(), [_table(tmp_path, HELD_OUT)], (0.0, 240.0))
    assert cov["target_coverage"] == 0.995
    for net, c in cov["one_step_coverage"].items():
        assert c["rows"] > 200, (net, c)
        assert c["coverage"] >= 0.95, (net, c)


TRAINED_ON = (
    "DRTO_results_trial_2",
    "HRTO_results_trial_1",
    "SSRTO_results_trial_1",
    "SSRTO_results_trial_2",
    "no_RTO",
)


def test_the_shipped_adapted_posterior_says_what_it_saw(tmp_path: Path) -> None:
    """Its ``provenance.adapt`` (written by ``--annotate``) is the split recomputed from the five
    records, and the held-out record is none of them; a wrong list of records is refused."""
    prov = export.read(ADAPTED.read_bytes()).spec["provenance"]["adapt"]
    assert set(prov["records"]) == set(TRAINED_ON) and HELD_OUT not in prov["records"]
    assert prov["held_out"]["records"] == [f"{HELD_OUT}.parquet"]
    tables = [_table(tmp_path, n) for n in TRAINED_ON]
    again = adapt.annotate(ADAPTED, MODEL, tables, tmp_path / "again.safetensors", (0.0, 240.0))
    assert again["records"] == prov["records"]
    val_blocks = sum(len(r["validation_and_calibration_s"]) for r in again["records"].values())
    assert val_blocks == 4, again["records"]
    with pytest.raises(ValueError, match="says it trained on"):
        adapt.annotate(ADAPTED, MODEL, tables[:4], tmp_path / "wrong.safetensors", (0.0, 240.0))
