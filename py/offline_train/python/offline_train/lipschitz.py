"""Embedding dimensions by the Lipschitz index (He and Asada, 1993).

For a candidate regressor vector x (n entries) and output y, the Lipschitz quotients
``q_ij = |y_i - y_j| / |x_i - x_j|`` over pairs of samples are bounded when x holds every
variable y depends on, and blow up when one is missing (nearby x, different y).  The index

    q(n) = ( prod_{k=1..p} sqrt(n) * q(k) )^(1/p)

over the p largest quotients falls steeply while the order is too small and flattens once it
is sufficient; the order is chosen where it stops falling.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def lipschitz_index(x: np.ndarray, y: np.ndarray, p_frac: float = 0.02, max_rows: int = 1500, seed: int = 0) -> float:
    """The He-Asada index of ``y`` on regressors ``x [N, n]`` (columns standardised here)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] < 10:
        raise ValueError(f"need x [N>=10, n] and y [N]; got {x.shape}, {y.shape}")
    rng = np.random.default_rng(seed)
    if x.shape[0] > max_rows:
        sel = rng.choice(x.shape[0], max_rows, replace=False)
        x, y = x[sel], y[sel]
    sd = x.std(axis=0)
    sd[sd == 0] = 1.0
    xs = (x - x.mean(axis=0)) / sd
    ys = (y - y.mean()) / (y.std() or 1.0)
    n = x.shape[1]
    iu = np.triu_indices(x.shape[0], k=1)
    sq = np.sum(xs * xs, axis=1)
    d2 = sq[:, None] + sq[None, :] - 2.0 * xs @ xs.T
    dx = np.sqrt(np.maximum(d2[iu], 0.0))
    dy = np.abs(ys[:, None] - ys[None, :])[iu]
    ok = dx > 1e-9
    q = dy[ok] / dx[ok]
    # He and Asada take p = 0.01-0.02 N largest quotients, N the number of samples (not pairs).
    p = max(1, min(len(q), int(p_frac * x.shape[0])))
    top = np.partition(q, len(q) - p)[len(q) - p :]
    top = np.maximum(top, 1e-300)
    return float(np.exp(np.mean(np.log(np.sqrt(n) * top))))


@dataclass
class OrderSearch:
    n_a_values: list[int]
    n_b_values: list[int]
    index: np.ndarray
    """``index[a, b]`` for ``n_a_values[a]``, ``n_b_values[b]``."""
    n_a: int
    n_b: int
    tol: float


def choose_orders(
    build: Callable[[int, int], tuple[np.ndarray, np.ndarray]],
    n_a_max: int,
    n_b_max: int,
    tol: float = 0.1,
    **kw: float,
) -> OrderSearch:
    """Index over the grid of (N_a, N_b) and the smallest orders past which it stops falling.

    ``build(n_a, n_b)`` returns (x, y) for those orders.  (N_a, N_b) is chosen as the
    smallest N_a + N_b (ties: the smaller N_b) such that raising either order by one lowers
    the index by less than ``tol`` (relative); among settled pairs of the same total order,
    the one with the smaller index (the better embedding: a lagged input can stand in for a
    lagged output, so two pairs of one size can both look settled).
    """
    a_vals = list(range(1, n_a_max + 1))
    b_vals = list(range(1, n_b_max + 1))
    idx = np.empty((len(a_vals), len(b_vals)))
    for i, a in enumerate(a_vals):
        for j, b in enumerate(b_vals):
            x, y = build(a, b)
            idx[i, j] = lipschitz_index(x, y, **kw)  # type: ignore[arg-type]

    def settled(i: int, j: int) -> bool:
        ok = True
        if i + 1 < len(a_vals):
            ok &= idx[i + 1, j] > (1 - tol) * idx[i, j]
        if j + 1 < len(b_vals):
            ok &= idx[i, j + 1] > (1 - tol) * idx[i, j]
        return bool(ok)

    cands = sorted(((a + b, idx[i, j], i, j) for i, a in enumerate(a_vals) for j, b in enumerate(b_vals)))
    for _, _, i, j in cands:
        # Settled here and at every larger order along both axes: a later fall means the
        # flat spot was a plateau, not the end of the descent.
        if all(settled(ii, j) for ii in range(i, len(a_vals))) and all(settled(i, jj) for jj in range(j, len(b_vals))):
            return OrderSearch(a_vals, b_vals, idx, a_vals[i], b_vals[j], tol)
    i, j = len(a_vals) - 1, len(b_vals) - 1
    return OrderSearch(a_vals, b_vals, idx, a_vals[i], b_vals[j], tol)
