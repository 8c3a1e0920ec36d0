"""The free-run refinement of a well's networks (freerun.py) on real plant data and torch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from offline_train import doe, export, freerun, narx

pytest.importorskip("offline_train._native")

ROOT = Path(__file__).resolve().parents[3]
MODEL = ROOT / "models" / "default.safetensors"


@pytest.fixture(scope="module")
def parent() -> export.PosteriorFile:
    return export.read(MODEL.read_bytes())


@pytest.fixture(scope="module")
def drifted() -> dict[str, np.ndarray]:
    """40 experiments of 100 s at a closed reservoir valve of well 1 (0.8 -> 0.45)."""
    torch.set_num_threads(1)
    design = doe.lhs_design(40, [1.0, 5.0], [1.3, 2.0], seed=3)
    return doe.simulate(design, [0.45, 0.4, 0.6], 100.0, 1.0, True, 3)


def _well(parent: export.PosteriorFile, well: str) -> tuple[list[narx.NetSpec], dict[str, np.ndarray]]:
    specs = [n for n in parent.nets if n.target.startswith(f"{well}.")]
    thetas = {n.name: parent.thetas[parent.nets.index(n)].mean(axis=0, keepdims=True) for n in specs}
    return specs, thetas


def test_the_free_run_error_of_the_parent_falls_on_data_at_a_new_opening(parent, drifted) -> None:
    specs, thetas = _well(parent, "well1")
    ids = np.unique(drifted["experiment"])
    cfg = freerun.FreeRunConfig(iters=15)
    r = freerun.refine(specs, thetas, drifted, ids[:30], ids[30:], cfg, seed=0)
    inf = r.info
    assert "skipped" not in inf, inf
    assert inf["experiments_train"] == 30 and inf["experiments_val"] == 10
    # The parent settles at the old opening's levels: a free run from the new state drifts
    # away from the data, and refining must bring the held-out experiments' error down.
    assert r.kept, inf
    assert inf["val_sim_mse_after"] < 0.5 * inf["val_sim_mse_before"], inf
    for s in specs:
        assert r.thetas[s.name].shape == thetas[s.name].shape
        assert np.isfinite(r.thetas[s.name]).all()
        assert not np.array_equal(r.thetas[s.name], thetas[s.name])


def test_refined_weights_are_kept_only_when_the_validation_error_falls(parent, drifted) -> None:
    specs, thetas = _well(parent, "well2")
    ids = np.unique(drifted["experiment"])
    # Well 2 did not move: its networks already fit; a huge Adam step can only make the free
    # run worse, and the input weights must come back unchanged.
    cfg = freerun.FreeRunConfig(method="adam", iters=10, lr=0.5, patience=1, check_every=1)
    r = freerun.refine(specs, thetas, drifted, ids[:30], ids[30:], cfg, seed=0)
    assert not r.kept, r.info
    for s in specs:
        assert np.array_equal(r.thetas[s.name], thetas[s.name])


def test_a_group_reading_a_variable_it_does_not_have_is_skipped(parent, drifted) -> None:
    specs, thetas = _well(parent, "well1")
    data = {k: v for k, v in drifted.items() if k != "p_pump_bar"}
    r = freerun.refine(specs, thetas, data, np.arange(30), np.arange(30, 40), freerun.FreeRunConfig(), seed=0)
    assert not r.kept
    assert "p_pump_bar" in str(r.info["skipped"])


def test_focus_experiments_are_those_drawn_in_the_focused_pump_band(drifted) -> None:
    # The fixture's design spans P_pump 1.3-2.0 bar; its experiments below 1.5 bar are the
    # "focus", told from the recorded pressure alone.
    exp = np.asarray(drifted["experiment"])
    ids = np.unique(exp)
    p = np.array([np.asarray(drifted["p_pump_bar"])[exp == e].mean() for e in ids])
    near = freerun.focus_experiments(drifted, (1.3, 1.5))
    assert 0 < len(near) < len(ids)
    np.testing.assert_array_equal(near, ids[p <= 1.5 + 2e-4])
    assert len(freerun.focus_experiments(drifted, (2.5, 3.0))) == 0
