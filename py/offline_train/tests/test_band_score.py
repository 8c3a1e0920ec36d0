"""The scorecards' interval score (``twin_core::band::interval_score``, issue #31) is
scoringrules' ``interval_score``, the well-kept implementation, on the same numbers."""

from __future__ import annotations

import numpy as np
import pytest
import scoringrules as sr
from conftest import require

native = require("offline_train._native")


@pytest.mark.parametrize("alpha", [0.005, 0.05, 0.2])
def test_the_interval_score_is_scoringrules(alpha: float) -> None:
    rng = np.random.default_rng(31)
    y = rng.normal(0.0, 1.0, 5000)
    centre = rng.normal(0.0, 0.3, 5000)
    half = rng.uniform(0.05, 2.5, 5000)
    lower, upper = centre - half, centre + half
    ours = native.interval_score(y, lower, upper, alpha)
    theirs = np.asarray(sr.interval_score(y, lower, upper, alpha, backend="numpy"))
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12)
    # Both inside and outside were exercised.
    inside = (y >= lower) & (y <= upper)
    assert 0.1 < inside.mean() < 0.95


def test_bad_input_names_the_problem() -> None:
    a = np.zeros(3)
    with pytest.raises(native.NativeError, match="3, 2 and 3 values"):
        native.interval_score(a, np.zeros(2), a, 0.1)
    with pytest.raises(native.NativeError, match="alpha 0 is not in"):
        native.interval_score(a, a, a, 0.0)
