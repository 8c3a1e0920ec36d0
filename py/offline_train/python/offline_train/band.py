"""Monte Carlo propagation: the ensemble band, its calibration and model-space reduction.

The band of one target at one sample is the paper's inf/sup over the K ensemble predictions
(or chosen quantiles), widened on both sides by ``noise_k * noise_std`` (CONTRACTS.md) so that
it is a predictive band, not only the epistemic spread.  ``noise_k`` is the calibration knob:
the smallest value that gives the stated coverage on validation data.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .narx import NetSpec, mlp_forward

# Hidden activations per chunk of rows (K x rows x widest layer), in float32 numbers: 256 MB.
# The batched forward pass is bound by memory traffic through this intermediate; at a fixed
# 20,000 rows, K = 2000 members of a 60-unit network made it 4.8 GB, and one ensemble
# prediction over 10,000 rows took 49 s instead of 9 s (and 4 x 100 units would not fit).
_CHUNK_FLOATS = 1 << 26


def ensemble_predict(spec: NetSpec, theta: np.ndarray, x_raw: np.ndarray, chunk: int | None = None) -> np.ndarray:
    """Predictions ``[K, N]`` in physical units of K members ``theta [K, P]`` on raw regressors.

    ``chunk``: rows per batched forward pass; by default as many as keep the hidden
    activations of all K members within 256 MB.
    """
    if chunk is None:
        chunk = max(64, _CHUNK_FLOATS // (max(1, theta.shape[0]) * max(spec.hidden, default=1)))
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 row, got {chunk}")
    xs = torch.as_tensor((x_raw - spec.x_mean) / spec.x_std, dtype=torch.float32)
    th = torch.as_tensor(theta, dtype=torch.float32)
    out = np.empty((theta.shape[0], x_raw.shape[0]))
    with torch.no_grad():
        for s in range(0, x_raw.shape[0], chunk):
            out[:, s : s + chunk] = mlp_forward(th, xs[s : s + chunk], spec.layer_sizes, spec.activation).numpy()
    return spec.y_mean + spec.y_std * out


@dataclass(frozen=True)
class BandSpec:
    kind: str = "minmax"
    lower_q: float = 0.025
    upper_q: float = 0.975
    noise_k: float = 2.0

    def to_json(self) -> dict[str, object]:
        return {"kind": self.kind, "lower_q": self.lower_q, "upper_q": self.upper_q, "noise_k": self.noise_k}


def band(preds: np.ndarray, noise_std: float, spec: BandSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, lower, upper) over the ensemble axis 0 of ``preds [K, N]``."""
    if spec.kind == "minmax":
        lo, hi = preds.min(axis=0), preds.max(axis=0)
    elif spec.kind == "quantile":
        lo, hi = np.quantile(preds, [spec.lower_q, spec.upper_q], axis=0)
    else:
        raise ValueError(f"band.kind must be 'minmax' or 'quantile', got {spec.kind!r}")
    w = spec.noise_k * noise_std
    return preds.mean(axis=0), lo - w, hi + w


def coverage(y: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(np.mean((y >= lo) & (y <= hi)))


def calibrate_noise_k(
    preds: Sequence[np.ndarray],
    ys: Sequence[np.ndarray],
    noise_stds: Sequence[float],
    target: float,
    kind: str = "minmax",
    k_max: float = 50.0,
) -> float:
    """Smallest ``noise_k`` (to 1e-3) for which every network's coverage reaches ``target``.

    One ``noise_k`` serves all networks (the file has one band section); coverage rises
    monotonically with it, so bisection finds the threshold.
    """
    if not 0 < target < 1:
        raise ValueError(f"band.target_coverage must be in (0, 1), got {target}")

    def worst(k: float) -> float:
        cov = []
        for p, y, s in zip(preds, ys, noise_stds, strict=True):
            _, lo, hi = band(p, s, BandSpec(kind=kind, noise_k=k))
            cov.append(coverage(y, lo, hi))
        return min(cov)

    if worst(0.0) >= target:
        return 0.0
    if worst(k_max) < target:
        raise RuntimeError(f"coverage {target} not reached even with noise_k = {k_max}")
    lo, hi = 0.0, k_max
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        if worst(mid) >= target:
            hi = mid
        else:
            lo = mid
    return hi


@dataclass
class ReductionCurve:
    ks: np.ndarray
    width: np.ndarray
    """Mean band width relative to the full ensemble's, per K' (mean over networks and repeats)."""
    coverage: np.ndarray
    """Worst network's coverage per K' (mean over repeats)."""
    k_min: int
    k_chosen: int


def reduction_curve(
    preds: Sequence[np.ndarray],
    ys: Sequence[np.ndarray],
    noise_stds: Sequence[float],
    band_spec: BandSpec,
    target: float,
    ks: Sequence[int],
    width_keep: float = 0.95,
    safety: float = 0.25,
    repeats: int = 5,
    seed: int = 0,
) -> ReductionCurve:
    """Band width and coverage as the kept members fall; smallest K' that keeps both.

    K' keeps them when its mean width is at least ``width_keep`` of the full ensemble's and
    the worst coverage still reaches ``target``; the chosen K is that K' times 1 + ``safety``
    (the paper's 25%), capped at the ensemble size.
    """
    k_full = preds[0].shape[0]
    rng = np.random.default_rng(seed)
    full_w = []
    for p, s in zip(preds, noise_stds, strict=True):
        _, lo, hi = band(p, s, band_spec)
        full_w.append(np.mean(hi - lo))
    ks_arr = np.array(sorted({int(k) for k in ks if 2 <= k <= k_full}), dtype=int)
    width = np.zeros(len(ks_arr))
    cov = np.zeros(len(ks_arr))
    for i, k in enumerate(ks_arr):
        for _ in range(repeats):
            sel = rng.choice(k_full, size=k, replace=False)
            ws, cs = [], []
            for p, y, s, fw in zip(preds, ys, noise_stds, full_w, strict=True):
                _, lo, hi = band(p[sel], s, band_spec)
                ws.append(np.mean(hi - lo) / fw)
                cs.append(coverage(y, lo, hi))
            width[i] += np.mean(ws) / repeats
            cov[i] += min(cs) / repeats
    ok = (width >= width_keep) & (cov >= target)
    # Smallest K' from which every larger one keeps both as well.
    k_min = int(ks_arr[-1])
    for i in range(len(ks_arr) - 1, -1, -1):
        if not ok[i]:
            break
        k_min = int(ks_arr[i])
    k_chosen = min(k_full, int(np.ceil(k_min * (1 + safety))))
    return ReductionCurve(ks_arr, width, cov, k_min, k_chosen)
