"""The field_alloc crate's allocation held to HiGHS on the same problems (issue #26 item 4).

Every figure is recomputed here from the problem: the objective from the curves, the gas per
plant and compressor from the allocation, the optimum from HiGHS's LP or MILP.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from offline_train import _native
from offline_train.field_reference import Segments, field, highs_lp, highs_milp, shut_in_field


def decide(p: dict) -> dict:
    return json.loads(_native.allocate_field(json.dumps(p)))


def recomputed(p: dict, d: dict) -> tuple[float, np.ndarray, np.ndarray]:
    """Objective, gas per plant and per compressor of the decision's wells."""
    j = 0.0
    plant = np.zeros(len(p["plants"]))
    comp = np.zeros(len(p["compressors"]))
    for w, a in zip(p["wells"], d["wells"], strict=True):
        assert a["well"] == w["name"]
        if not a["on"]:
            assert a["q_g_slpm"] == 0.0
            continue
        q = a["q_g_slpm"]
        pl = p["plants"][w["plant"]]
        j += w["weight"] * np.interp(q, w["curve"]["q_g_slpm"], w["curve"]["q_l_lpm"])
        j -= pl["gas_cost_per_slpm"] * q
        plant[w["plant"]] += q
        if pl.get("compressor") is not None:
            comp[pl["compressor"]] += q
        if w.get("status", "open") == "locked":
            assert q == w["current_q_g_slpm"]
        else:
            assert w["q_g_min_slpm"] - 1e-12 <= q <= w["q_g_max_slpm"] + 1e-12
    return j, plant, comp


@pytest.mark.parametrize("n", [3, 50, 120])
def test_equal_slope_reaches_the_highs_optimum_and_prices_its_limits(n: int) -> None:
    p = field(n, seed=5 + n, shut_in_share=0.0)
    if n == 120:
        # A gas cost on one plant: a well takes gas only while its liquid pays for it.
        p["plants"][1]["gas_cost_per_slpm"] = 6.0
    d = decide(p)
    assert d["method"] == "equal_slope"
    j, plant, comp = recomputed(p, d)
    assert j == pytest.approx(d["objective"], rel=1e-12)
    limits = np.asarray([pl["gas_limit_slpm"] for pl in p["plants"]])
    assert np.all(plant <= limits * (1 + 1e-9))
    for k, c in enumerate(p["compressors"]):
        assert comp[k] <= c["gas_limit_slpm"] * (1 + 1e-9)
    j_lp, duals, _ = highs_lp(Segments(p))
    assert d["objective"] == pytest.approx(j_lp, rel=1e-9)
    assert d["upper_bound"] == d["objective"]
    # HiGHS's dual of each binding limit lies between the decision's right and left prices
    # (they differ where the allocation sits on a breakpoint); a slack limit has none.
    priced = {
        ("plant " if a["kind"] == "plant_gas_limit" else "compressor ") + a["name"]: a
        for a in d["active"]
        if a["kind"].endswith("gas_limit")
    }
    assert priced, "a synthetic field's gas is short: some limit binds"
    for name, y in duals.items():
        a = priced.get(name)
        if a is None:
            assert abs(y) < 1e-7, (name, y)
        else:
            assert a["shadow_price_per_slpm"] - 1e-6 <= y <= a["shadow_price_down_per_slpm"] + 1e-6, (name, y, a)
    # The moves are ranked, and each reads as an operator's line with its units.
    values = [abs(m["expected_delta_value"]) for m in d["moves"]]
    assert values == sorted(values, reverse=True)
    for m in d["moves"]:
        assert m["text"].startswith(f"well {m['well']}: ")
        assert "L/min expected" in m["text"]


def test_the_shut_in_search_is_within_its_bound_of_the_milp() -> None:
    p = shut_in_field(40, seed=3)
    d = decide(p)
    assert d["method"] == "shut_in_search"
    j, plant, _ = recomputed(p, d)
    assert j == pytest.approx(d["objective"], rel=1e-12)
    assert np.all(plant <= np.asarray([pl["gas_limit_slpm"] for pl in p["plants"]]) * (1 + 1e-9))
    j_milp, _, _ = highs_milp(Segments(p), time_limit_s=60.0)
    # The search is a local optimum: no better than the MILP, close to it, and its bound
    # is a true bound.
    assert d["objective"] <= j_milp * (1 + 1e-6)
    assert d["objective"] >= j_milp * (1 - 5e-3)
    assert d["upper_bound"] >= j_milp * (1 - 1e-6)
    assert any(not a["on"] for a in d["wells"]), "the case is built so that some well shuts in"


def test_a_bad_problem_names_its_field() -> None:
    p = field(3, seed=1, shut_in_share=0.0)
    p["wells"][1]["q_g_max_slpm"] = 9.0
    with pytest.raises(_native.NativeError, match=r"wells\[1\] \(W0002\)\.q_g_max_slpm"):
        decide(p)
    p = field(3, seed=1, shut_in_share=0.0)
    p["plants"][0]["gas_limit_slpm"] = 0.1
    with pytest.raises(_native.NativeError, match="infeasible"):
        decide(p)
    p = field(3, seed=1, shut_in_share=0.0)
    p["schema_version"] = 2
    with pytest.raises(_native.NativeError, match="schema_version"):
        decide(p)
