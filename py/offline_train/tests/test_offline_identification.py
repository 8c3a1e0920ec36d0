"""Gram-Schmidt ranking and the Lipschitz orders on synthetic systems with known answers."""

import numpy as np
from offline_train.lipschitz import choose_orders, lipschitz_index
from offline_train.ranking import aggregate_by_variable, gram_schmidt_rank


def test_gram_schmidt_ranks_the_relevant_inputs_first() -> None:
    rng = np.random.default_rng(0)
    n = 5000
    x = rng.normal(size=(n, 6))
    # x4 is a near copy of x0: once x0 is in, it adds almost nothing, and must rank last-ish.
    x[:, 4] = x[:, 0] + 0.01 * rng.normal(size=n)
    y = 3.0 * x[:, 0] + 1.5 * x[:, 2] - 0.7 * x[:, 5] + 0.1 * rng.normal(size=n)
    names = [f"x{i}" for i in range(6)]
    r = gram_schmidt_rank(x, y, names)
    assert r.names[:3] == ["x0", "x2", "x5"]
    assert r.err[:3].sum() > 0.99
    assert r.err[3:].max() < 1e-3
    assert abs(r.err.sum() - (1 - 0.01 / y.var())) < 0.01


def test_gram_schmidt_aggregates_lags_by_variable() -> None:
    rng = np.random.default_rng(1)
    n = 3000
    u = rng.normal(size=(n, 3))
    cols = {}
    for v in range(3):
        for lag in (1, 2):
            cols[f"u{v}@{lag}"] = np.roll(u[:, v], lag)
    y = 2 * np.roll(u[:, 1], 1) + np.roll(u[:, 1], 2) + 0.5 * np.roll(u[:, 2], 1)
    r = gram_schmidt_rank(np.column_stack(list(cols.values())), y, list(cols))
    agg = aggregate_by_variable(r)
    assert list(agg)[:2] == ["u1", "u2"]
    assert agg["u0"] < 1e-3


def _narx(n: int = 6000, seed: int = 0):
    """y(k) = f(u1(k-1..2), u2(k-1..2), y(k-1..2)): true orders N_a = 2, N_b = 2."""
    rng = np.random.default_rng(seed)
    u1 = rng.uniform(-1, 1, n)
    u2 = rng.uniform(-1, 1, n)
    y = np.zeros(n)
    for k in range(3, n):
        y[k] = (
            0.6 * y[k - 1]
            - 0.3 * y[k - 2]
            + np.tanh(2 * u1[k - 1])
            - 0.8 * u1[k - 2]
            + 0.5 * u2[k - 1]
            + 0.7 * u2[k - 2] * u1[k - 1]
        )
    return u1, u2, y


def _build(u1, u2, y, n_a, n_b):
    m = 8
    rows = np.arange(m, len(y))
    cols = [u[rows - lag] for u in (u1, u2) for lag in range(1, n_a + 1)]
    cols += [y[rows - lag] for lag in range(1, n_b + 1)]
    return np.column_stack(cols), y[rows]


def test_lipschitz_index_falls_until_the_true_order() -> None:
    u1, u2, y = _narx()
    q_low = lipschitz_index(*_build(u1, u2, y, 1, 2), p_frac=0.02)
    q_true = lipschitz_index(*_build(u1, u2, y, 2, 2), p_frac=0.02)
    q_more = lipschitz_index(*_build(u1, u2, y, 4, 3), p_frac=0.02)
    assert q_low > 2 * q_true
    assert q_more > 0.9 * q_true


def test_lipschitz_picks_the_true_orders() -> None:
    u1, u2, y = _narx()
    res = choose_orders(lambda a, b: _build(u1, u2, y, a, b), n_a_max=6, n_b_max=4, tol=0.1, p_frac=0.02)
    assert (res.n_a, res.n_b) == (2, 2), res.index
