"""``offline_train replay``: one recorded retrain request of a run trained again, from the run's
own recording and files, with another seed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import ROOT, require
from mcap.writer import Writer
from offline_train import export, replay

require("offline_train._native")
MODEL = ROOT / "models" / "default.safetensors"


def _run_dir(tmp_path: Path) -> Path:
    """A run folder as `scenario` leaves it: the signed start model, and a recording with one
    twin/retrain request (node request 3)."""
    run = tmp_path / "run"
    (run / "keys").mkdir(parents=True)
    shutil.copyfile(MODEL, run / "keys" / "model.safetensors")
    req = {
        "schema_version": 1,
        "request_id": "twin-9-9/3",
        "run_id": "run-test",
        "seq": 1900,
        "t_s": 1900.0,
        "posterior_version": 1,
        "wells": [1],
        "data": {
            "mode": "offline_doe",
            "doe": {
                "schema_version": 1,
                "request_id": "twin-9-9/3/doe",
                "n_experiments": 12,
                "experiment_s": 100.0,
                "q_g_slpm": [1.0, 5.0],
                "p_pump_bar": [1.3, 4.0],
                "v_o": [0.45, 0.4, 0.6],
                "v_o_end": None,
                "seed": 7,
                "noise": True,
                "chunk_samples": None,
            },
        },
    }
    with (run / "run.mcap").open("wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel(
            "twin/retrain", "json", w.register_schema("gaslift.RetrainRequest", "jsonschema", b"{}")
        )
        w.add_message(ch, log_time=1, publish_time=1, data=json.dumps(req).encode())
        w.finish()
    return run


def test_a_recorded_request_is_trained_again_with_the_seed_asked_for(tmp_path: Path) -> None:
    run = _run_dir(tmp_path)
    out = replay.replay(run, "3", 5, "quick", tmp_path / "v.safetensors")
    spec = export.read(out.read_bytes()).spec
    assert spec["version"] == 2
    prov = spec["provenance"]
    assert (prov["seed"], prov["retrain_request_id"], prov["parent_version"]) == (5, "twin-9-9/3", 1)
    assert prov["unchanged"] and all(not n.startswith("well1.") for n in prov["unchanged"])
    with pytest.raises(ValueError, match=r"no retrain request '4'.*twin-9-9/3"):
        replay.read_request(run, "4")
    with pytest.raises(ValueError, match="posterior v2"):
        replay.posterior_of(run, 2)
