"""The free-run refinement of a well's networks (freerun.py) on real plant data and torch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import require
from offline_train import doe, export, freerun, msgs, narx, serve

require("offline_train._native")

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


def _holds(v_o=(0.45, 0.4, 0.6), p_now=1.4) -> tuple[dict[str, np.ndarray], dict]:
    focus = msgs.DoeFocus((1.3, 1.55), 0.5, p_now)
    d = msgs.DoeRequest("h", 40, 100.0, (1.0, 5.0), (1.3, 2.0), list(v_o), 3, focus=focus)
    return serve.hold_data(d, 1.0, 0.5, 1000)


def test_hold_experiments_start_on_the_steady_state_and_stay_there() -> None:
    cols, info = _holds()
    assert info["train_q_g_slpm"] == [1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0], info
    assert info["val_q_g_slpm"] == [1.25, 1.75, 2.25, 2.75, 3.25, 3.75, 4.25, 4.75], info
    np.testing.assert_array_equal(info["train"], np.arange(1000, 1009))
    np.testing.assert_array_equal(info["val"], np.arange(1009, 1017))
    exp = cols["experiment"]
    assert np.all(cols["p_pump_bar"] == 1.4)
    last = []
    for j, q in enumerate(info["train_q_g_slpm"] + info["val_q_g_slpm"]):
        m = exp == 1000 + j
        assert m.sum() == 100 and np.all(cols["well2.q_g_slpm"][m] == q)
        for w in (1, 2, 3):
            y = cols[f"well{w}.q_l_lpm"][m]
            assert np.ptp(y) < 1e-9, (q, w, np.ptp(y))  # noise-free, and already settled
        last.append(cols["well1.q_l_lpm"][m][0])
    # The same steady state as a step held long enough to settle, from elsewhere.
    step = doe.simulate(np.array([[2.5, 2.5, 2.5, 1.4], [5.0, 5.0, 5.0, 1.4]]), [0.45, 0.4, 0.6], 400.0, 1.0, False, 0)
    assert abs(step["well1.q_l_lpm"][step["experiment"] == 1][-1] - last[8]) < 1e-6
    # Liquid rises with the gas at a falling rate over the rig's range.
    train = np.array(last[:9])
    assert np.all(np.diff(train) > 0) and np.all(np.diff(train, 2) < 0), train


def test_holds_pin_the_steady_state_of_the_free_run(parent, drifted) -> None:
    specs, thetas = _well(parent, "well1")
    cols, info = _holds()
    data = {k: np.concatenate([v, cols[k]]) for k, v in drifted.items() if k in cols}
    ids = np.unique(drifted["experiment"])
    holds = np.r_[info["train"], info["val"]]
    # Enough evaluations for the steady state to count: in the first 30 the noisy steps'
    # error, 0.13 -> 0.001, takes them all (both strayed 8e-4 from the holds).
    cfg = freerun.FreeRunConfig(iters=100)
    plain = freerun.refine(specs, thetas, data, ids[:30], ids[30:], cfg, seed=0)
    held = freerun.refine(
        specs, thetas, data, np.r_[ids[:30], info["train"]], np.r_[ids[30:], info["val"]], cfg, 0, holds
    )
    assert plain.kept and held.kept and held.info["hold_experiments"] == 17, held.info

    def hold_mse(r: freerun.FreeRunResult) -> float:
        pick = freerun.member_picker(specs, r.thetas, specs[0].name, data, info, 1)
        return float(pick.errors(np.asarray(r.thetas[specs[0].name]))[0])

    # A network rolled from the steady state must stay there: with the holds in the loss it
    # strays much less than one refined on the noisy steps alone (1.3e-5 against 3.8e-5).
    assert hold_mse(held) < 0.5 * hold_mse(plain), (hold_mse(held), hold_mse(plain))


def test_the_member_picker_keeps_the_draws_that_hold_the_steady_state(parent) -> None:
    specs, thetas = _well(parent, "well1")
    cols, info = _holds(v_o=(0.8, 0.4, 0.6))
    name = specs[0].name
    gen = np.random.default_rng(0)
    base = np.asarray(thetas[name]).reshape(-1)
    scales = np.repeat([0.0, 0.003, 0.03, 0.1], 4)
    draws = base + scales[:, None] * gen.standard_normal((len(scales), base.size)) * np.abs(base).mean()
    pick = freerun.member_picker(specs, thetas, name, cols, info, 6)
    rows = pick(draws)
    err = pick.errors(draws)
    assert len(rows) == 6 and set(rows) >= set(range(4)), rows  # the unperturbed ones first
    assert np.all(err[rows] <= np.sort(err)[5] + 1e-12)
    assert pick.info["pool"] == 16 and pick.info["hold_mse_kept_max"] <= pick.info["hold_mse_pool_median"]
    assert pick.info["hold_mse_refined"] == pytest.approx(err[0])
