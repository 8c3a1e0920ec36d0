"""Variable ranking by Gram-Schmidt orthogonalisation (forward orthogonal least squares).

Chen, Billings and Luo (1989): candidates are orthogonalised one after another against those
already chosen; at each step the candidate with the largest error reduction ratio
``ERR = (w^T y)^2 / (w^T w * y^T y)`` (the fraction of the output's energy it explains beyond
the chosen ones) is taken next.  Inputs and output are centred first so that a constant offset
does not count as explained variance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass
class Ranking:
    names: list[str]
    """Candidates in the order chosen."""
    err: np.ndarray
    """Error reduction ratio of each chosen candidate (sums to at most 1)."""

    def as_dict(self) -> dict[str, float]:
        return {n: float(e) for n, e in zip(self.names, self.err, strict=True)}


def gram_schmidt_rank(x: np.ndarray, y: np.ndarray, names: Sequence[str]) -> Ranking:
    """Rank all columns of ``x [N, M]`` by their error reduction ratio for ``y [N]``."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 1 or x.shape[0] != y.shape[0]:
        raise ValueError(f"need x [N, M] and y [N]; got x {x.shape}, y {y.shape}")
    if len(names) != x.shape[1]:
        raise ValueError(f"{len(names)} names for {x.shape[1]} candidate columns")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("candidates and output must be finite")
    xc = x - x.mean(axis=0)
    yc = y - y.mean()
    yy = float(yc @ yc)
    if yy == 0.0:
        raise ValueError("output is constant: nothing to explain")
    # Scale columns so that the orthogonalisation is well conditioned; ERR is scale-free.
    scale = np.linalg.norm(xc, axis=0)
    scale[scale == 0] = 1.0
    w = xc / scale
    remaining = list(range(x.shape[1]))
    chosen: list[int] = []
    errs: list[float] = []
    while remaining:
        ww = np.einsum("ij,ij->j", w[:, remaining], w[:, remaining])
        wy = w[:, remaining].T @ yc
        err = np.where(ww > 1e-20, wy**2 / (np.maximum(ww, 1e-300) * yy), 0.0)
        j = int(np.argmax(err))
        best = remaining.pop(j)
        chosen.append(best)
        errs.append(float(err[j]))
        q = w[:, best]
        qq = float(q @ q)
        if qq > 1e-20 and remaining:
            # Modified Gram-Schmidt: remove the chosen direction from every remaining column.
            w[:, remaining] -= np.outer(q, (q @ w[:, remaining]) / qq)
    return Ranking([names[i] for i in chosen], np.array(errs))


def aggregate_by_variable(ranking: Ranking, sep: str = "@") -> dict[str, float]:
    """Sum ERR over the lags of each variable (candidate names ``var@lag``), largest first."""
    tot: dict[str, float] = {}
    for n, e in zip(ranking.names, ranking.err, strict=True):
        v = n.split(sep)[0]
        tot[v] = tot.get(v, 0.0) + float(e)
    return dict(sorted(tot.items(), key=lambda kv: -kv[1]))
