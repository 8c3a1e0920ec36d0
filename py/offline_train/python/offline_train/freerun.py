"""Free-run (simulation-error) refinement of a well's networks after the one-step fine-tune.

One-step training fixes what a network says one sample ahead from measured lags. Its steady
state -- where the network settles when its own predictions are fed back with the inputs
held, which is all the optimiser reads (``twin_core::steady_state``) -- is the ratio of two
small quantities near a unit root, and one-step training leaves it loose: a retrained
network can predict every next sample within the noise and still settle 0.3 L/min off, with
the wrong slope dQ_l/dQ_g. This stage rolls the well's networks together over each
experiment from its first measured lags, feeding their own predictions back, and descends
the mean squared simulation error (scaled per target), with early stopping on the validation
experiments' simulation error. It keeps the refined weights only when that error fell.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch

from . import narx
from .progress import tick


@dataclass
class FreeRunConfig:
    enabled: bool = True
    method: str = "lbfgs"
    """``lbfgs`` (full batch, strong Wolfe line search) or ``adam``."""
    iters: int = 40
    """Optimiser steps at most (L-BFGS: its function evaluations)."""
    iters_settled: int = 200
    """``iters`` of a retraining at a settled state (a request with an ``init_version``): nothing
    waits on it (the serving posterior follows the plant), and the optimiser's slopes rest on the
    steady state this stage sets."""
    lr: float = 3e-4
    patience: int = 8
    """Validation checks (every ``check_every`` steps) without improvement before stopping."""
    check_every: int = 5
    max_experiments: int = 256
    """Training experiments per step at most (a random subset each step above it)."""
    clip: float = 1.0
    """Gradient norm clip: a free run's gradient can grow along the feedback."""
    focus_only: bool = True
    """Roll only the experiments of a focused DoE (``DoeRequest.focus``: the pump pressure the
    plant runs at), for training and for the keep-or-not check: the networks' steady state
    there is what the optimiser reads, and a small network's fit over the whole pump range
    leaves it a few hundredths of a L/min off, enough to bend a flat optimum's slopes."""
    min_focus_experiments: int = 20
    """Fewer focused training experiments than this (or no validation one): all of them."""
    holds: bool = False
    """With a focused DoE at one opening: add hold experiments to the free run, each the plant
    model started at its steady state with the inputs held, noise-free (serve.hold_data). The
    DoE's 100-s steps show the steady state only as far as a step settles, through the noise,
    and the few that land near the ends of the gas range leave the ends loose; a network that
    starts on the steady state and has to stay there for a horizon is meant to pin the level
    and slope the optimiser reads. Off by default: on a development rig variant's settled
    well-3 retraining (replayed with trainer seeds 0, 1, 2) it did not beat the plain free run
    (mean gain of that state 68-80 % against 75 %), and the ends of the gas range stayed 0.05
    to 0.1 L/min off (docs/OPTIMIZER.md)."""
    select_members: bool = True
    """With hold experiments: the sampler keeps ``pool_factor`` times more draws, and the K
    members are those whose free run holds the steady state best (``member_picker``). The
    sampler's likelihood is the one-step one, whose chains drift back toward the one-step
    optimum's looser steady state. It narrows the members' spread at the ends of the gas
    range (0.12 to 0.02 L/min) more than it removes their bias there."""
    pool_factor: int = 4
    hold_share: float = 0.25
    """Share of the free run's loss (training and validation alike) the hold experiments carry
    together, each part relative to its error before the free run: a focused DoE has over a
    hundred noisy experiments, and the noise-free holds start far below their error floor."""
    hold_step_slpm: float = 0.5
    """Gas grid of the hold experiments: training ones every ``hold_step_slpm`` over the DoE's
    Q_g range (its ends included), validation ones halfway between."""


@dataclass
class FreeRunResult:
    thetas: dict[str, np.ndarray]
    """Refined flat weights per network name, ``[1, P]`` (the input's when not kept)."""
    kept: bool
    info: dict[str, object] = field(default_factory=dict)


def _forward(theta: torch.Tensor, x: torch.Tensor, sizes: list[int], activation: str) -> torch.Tensor:
    """``theta [P]``, ``x [E, I]`` (scaled) -> ``[E]``."""
    return narx.mlp_forward(theta.unsqueeze(0), x, sizes, activation)[0]


def _segments(exp: np.ndarray, ids: np.ndarray) -> tuple[list[np.ndarray], int]:
    """Row indices of the experiments in ``ids`` that have the most common length."""
    pos = narx.experiment_positions(exp)
    starts = np.flatnonzero(pos == 0)
    lengths = np.diff(np.r_[starts, len(exp)])
    keep = np.isin(exp[starts], ids)
    if not keep.any():
        return [], 0
    n = Counter(lengths[keep].tolist()).most_common(1)[0][0]
    return [np.arange(s, s + n) for s, ln, k in zip(starts, lengths, keep, strict=True) if k and ln == n], int(n)


def focus_experiments(data: dict[str, np.ndarray], p_pump_bar: tuple[float, float]) -> np.ndarray:
    """The experiments whose mean pump pressure lies in ``p_pump_bar`` (the focused DoE's band)."""
    exp = np.asarray(data["experiment"])
    ids, inv = np.unique(exp, return_inverse=True)
    p = np.bincount(inv, weights=np.asarray(data["p_pump_bar"], dtype=np.float64)) / np.bincount(inv)
    lo, hi = p_pump_bar
    # The design draws within [lo, hi]; a hair of slack for the mean of a noisy pressure.
    tol = 1e-3 * (hi - lo)
    return ids[(p >= lo - tol) & (p <= hi + tol)]


class _Rollout:
    """The free run of a group of networks over a set of equal-length experiments."""

    def __init__(
        self,
        specs: list[narx.NetSpec],
        data: dict[str, np.ndarray],
        rows: list[np.ndarray],
        weights: np.ndarray | None = None,
    ) -> None:
        self.specs = specs
        # Per experiment, summing to 1; ``None``: equal (the plain mean).
        self.weights: torch.Tensor | None = None
        if weights is not None:
            w = np.asarray(weights, dtype=np.float64)
            self.weights = torch.as_tensor(w / w.sum(), dtype=torch.float32)
        self.targets = [s.target for s in specs]
        self.vars = sorted({r.var for s in specs for r in s.regressors} | set(self.targets))
        idx = np.stack(rows)  # [E, n]
        self.cols = {
            v: torch.as_tensor(np.asarray(data[v], dtype=np.float64)[idx], dtype=torch.float32) for v in self.vars
        }
        self.lag = max(max(r.lags) for s in specs for r in s.regressors)
        self.n = idx.shape[1]
        self.scale = [
            (
                torch.as_tensor(s.x_mean, dtype=torch.float32),
                torch.as_tensor(s.x_std, dtype=torch.float32),
                float(s.y_mean),
                float(s.y_std),
            )
            for s in specs
        ]

    def loss(self, thetas: list[torch.Tensor], sel: torch.Tensor | None = None) -> torch.Tensor:
        """Weighted mean over experiments (mean over steps and targets) of the scaled squared
        simulation error."""
        err = self._errors(thetas, sel)
        if self.weights is None:
            return err.mean()
        w = self.weights if sel is None else self.weights[sel] / self.weights[sel].sum()
        return (err.mean(dim=0) * w).sum()

    def per_experiment(self, thetas: list[torch.Tensor], sel: torch.Tensor | None = None) -> torch.Tensor:
        """``[E]``: each experiment's mean over steps and targets of the scaled squared
        simulation error."""
        return self._errors(thetas, sel).mean(dim=0)

    def _errors(self, thetas: list[torch.Tensor], sel: torch.Tensor | None) -> torch.Tensor:
        """``[steps x targets, E]`` scaled squared simulation errors."""
        cols = self.cols if sel is None else {v: c[sel] for v, c in self.cols.items()}
        # Column t of every variable: measured for the exogenous ones and for the targets'
        # first `lag` samples, the networks' own predictions after.
        hist: dict[str, list[torch.Tensor]] = {v: [cols[v][:, t] for t in range(self.n)] for v in self.vars}
        err = []
        for t in range(self.lag, self.n):
            outs = []
            for s, th, (xm, xs, ym, ys) in zip(self.specs, thetas, self.scale, strict=True):
                x = torch.stack([hist[r.var][t - lag] for r in s.regressors for lag in r.lags], dim=1)
                outs.append(_forward(th, (x - xm) / xs, s.layer_sizes, s.activation) * ys + ym)
            for s, y, (_, _, _, ys) in zip(self.specs, outs, self.scale, strict=True):
                hist[s.target][t] = y
                err.append(((y - cols[s.target][:, t]) / ys) ** 2)
        return torch.stack(err)


def refine(
    specs: list[narx.NetSpec],
    thetas: dict[str, np.ndarray],
    data: dict[str, np.ndarray],
    train_ids: np.ndarray,
    val_ids: np.ndarray,
    cfg: FreeRunConfig,
    seed: int,
    hold_ids: np.ndarray | None = None,
) -> FreeRunResult:
    """Refine the networks ``specs`` (one well's: every regressor is one of their targets or
    an input column of ``data``) from ``thetas`` (flat ``[1, P]`` or ``[P]`` per name).

    ``hold_ids``: the experiments among ``train_ids`` and ``val_ids`` that are hold
    experiments; they carry ``cfg.hold_share`` of each loss together."""
    t0 = time.perf_counter()
    targets = {s.target for s in specs}
    for s in specs:
        for r in s.regressors:
            if r.var not in targets and r.var not in data:
                return FreeRunResult(thetas, False, {"skipped": f"{s.name} reads {r.var}, not in the group or data"})
    exp = np.asarray(data["experiment"])
    tr_rows, n = _segments(exp, train_ids)
    va_rows, n_va = _segments(exp, val_ids)
    lag = max(max(r.lags) for s in specs for r in s.regressors)
    if not tr_rows or not va_rows or min(n, n_va) < lag + 10:
        return FreeRunResult(thetas, False, {"skipped": "too few or too short experiments for a free run"})
    holds = np.asarray([] if hold_ids is None else hold_ids)

    tr, va = _Rollout(specs, data, tr_rows), _Rollout(specs, data, va_rows)
    for ro, rows in ((tr, tr_rows), (va, va_rows)):
        # Each part relative to its own starting error: the noise-free holds start orders of
        # magnitude below the noisy DoE's floor, and as plain experiments their gradient would
        # not count.
        is_hold = np.isin(exp[[r[0] for r in rows]], holds)
        if 0 < is_hold.sum() < len(rows):
            with torch.no_grad():
                e0 = ro.per_experiment(
                    [torch.as_tensor(np.asarray(thetas[s.name]).reshape(-1), dtype=torch.float32) for s in specs]
                ).numpy()
            hold0 = max(float(e0[is_hold].mean()), 1e-12) if np.isfinite(e0[is_hold]).all() else 1.0
            doe0 = max(float(e0[~is_hold].mean()), 1e-12) if np.isfinite(e0[~is_hold]).all() else 1.0
            w = np.where(
                is_hold, cfg.hold_share / hold0 / is_hold.sum(), (1 - cfg.hold_share) / doe0 / (~is_hold).sum()
            )
            ro.weights = torch.as_tensor(w / w.sum(), dtype=torch.float32)
    params = [
        torch.nn.Parameter(torch.as_tensor(np.asarray(thetas[s.name]).reshape(-1), dtype=torch.float32)) for s in specs
    ]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        best = before = float(va.loss(params))
        train_before = float(tr.loss(params))
    best_state = [p.detach().clone() for p in params]
    since, steps = 0, 0
    e_tr = len(tr_rows)
    if cfg.method == "lbfgs":
        lb = torch.optim.LBFGS(params, lr=1.0, max_iter=cfg.iters, history_size=10, line_search_fn="strong_wolfe")
        u0 = max(train_before, 1e-12)

        def closure() -> torch.Tensor:
            nonlocal steps
            steps += 1
            tick()
            lb.zero_grad(set_to_none=True)
            # Scaled to O(1) so that L-BFGS's tolerances mean something.
            loss = tr.loss(params) / u0
            if torch.isfinite(loss):
                loss.backward()
            return loss

        lb.step(closure)
        with torch.no_grad():
            v = float(va.loss(params))
        if math.isfinite(v) and v < best and all(bool(torch.isfinite(p).all()) for p in params):
            best = v
            best_state = [p.detach().clone() for p in params]
    for it in range(cfg.iters if cfg.method == "adam" else 0):
        tick()
        sel = None
        if e_tr > cfg.max_experiments:
            sel = torch.randperm(e_tr, generator=gen)[: cfg.max_experiments]
        opt.zero_grad(set_to_none=True)
        loss = tr.loss(params, sel)
        if not torch.isfinite(loss):
            break
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.clip)
        opt.step()
        steps = it + 1
        if steps % cfg.check_every == 0:
            with torch.no_grad():
                v = float(va.loss(params))
            if math.isfinite(v) and v < best:
                best, since = v, 0
                best_state = [p.detach().clone() for p in params]
            else:
                since += 1
                if since >= cfg.patience:
                    break
    kept = best < before
    out = dict(thetas)
    if kept:
        for s, p in zip(specs, best_state, strict=True):
            out[s.name] = p.numpy().astype(np.float64).reshape(1, -1)
    info = {
        "networks": [s.name for s in specs],
        "experiments_train": len(tr_rows),
        "experiments_val": len(va_rows),
        "hold_experiments": int(np.isin(exp[[r[0] for r in tr_rows + va_rows]], holds).sum()),
        "steps": steps,
        "val_sim_mse_before": before,
        "val_sim_mse_after": best if kept else before,
        "train_sim_mse_before": train_before,
        "kept": kept,
        "wall_s": time.perf_counter() - t0,
    }
    return FreeRunResult(out, kept, info)


class member_picker:  # noqa: N801 -- used as the function sample_net calls
    """Picks the K members, of one network's pooled draws, whose free run over the hold
    experiments strays least (the well's other networks at their refined weights), and
    records what it saw in ``info``."""

    def __init__(
        self,
        specs: list[narx.NetSpec],
        refined: dict[str, np.ndarray],
        name: str,
        data: dict[str, np.ndarray],
        holds: dict[str, np.ndarray],
        k: int,
    ) -> None:
        exp = np.asarray(data["experiment"])
        rows, _ = _segments(exp, np.r_[holds["train"], holds["val"]])
        self.ro = _Rollout(specs, data, rows)
        self.specs, self.name, self.k = specs, name, k
        self.fixed = {n: torch.as_tensor(np.asarray(t).reshape(-1), dtype=torch.float32) for n, t in refined.items()}
        self.info: dict[str, object] = {}

    def errors(self, draws: np.ndarray) -> np.ndarray:
        """Scaled hold simulation MSE of each draw ``[N, P]`` (inf where it runs away)."""
        out = np.empty(len(draws))
        with torch.no_grad():
            for j, d in enumerate(draws):
                th = [
                    torch.as_tensor(d, dtype=torch.float32) if s.name == self.name else self.fixed[s.name]
                    for s in self.specs
                ]
                e = float(self.ro.loss(th))
                out[j] = e if math.isfinite(e) else math.inf
        return out

    def __call__(self, pooled: np.ndarray) -> np.ndarray:
        err = self.errors(pooled)
        rows = np.argsort(err, kind="stable")[: self.k]
        if len(rows) < self.k:  # fewer draws than members: some serve twice
            rows = rows[np.round(np.linspace(0, len(rows) - 1, self.k)).astype(int)]
        refined = float(self.errors(self.fixed[self.name].numpy()[None])[0])
        fin = err[np.isfinite(err)]
        self.info = {
            "pool": len(pooled),
            "hold_mse_refined": refined,
            "hold_mse_pool_median": float(np.median(fin)) if len(fin) else math.inf,
            "hold_mse_kept_max": float(err[rows].max()),
        }
        return rows
