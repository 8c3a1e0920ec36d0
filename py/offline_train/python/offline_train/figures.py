"""One PNG per stage (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def doe_figure(design: np.ndarray, corr: np.ndarray, names: list[str], path: Path) -> None:
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    im = ax[0].imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    ax[0].set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax[0].set_yticks(range(len(names)), names)
    for i in range(len(names)):
        for j in range(len(names)):
            ax[0].text(j, i, f"{corr[i, j]:.3f}", ha="center", va="center", fontsize=8)
    fig.colorbar(im, ax=ax[0])
    ax[0].set_title("input correlation (LHS design)")
    ax[1].scatter(design[:, 0], design[:, 3], s=3)
    ax[1].set_xlabel("well1.q_g [sL/min]")
    ax[1].set_ylabel("p_pump [bar a]")
    ax[1].set_title(f"design, {design.shape[0]} experiments")
    _save(fig, path)


def ranking_figure(per: dict[str, Any], path: Path) -> None:
    nets = list(per)
    fig, axes = plt.subplots(2, 3, figsize=(13, 6), sharey=True)
    for ax, n in zip(axes.flat, nets, strict=False):
        agg = per[n]["by_variable"]
        ax.bar(range(len(agg)), list(agg.values()))
        ax.set_xticks(range(len(agg)), list(agg), rotation=30, ha="right", fontsize=8)
        ax.set_title(n)
        ax.set_ylabel("error reduction ratio")
    _save(fig, path)


def lipschitz_figure(per: dict[str, Any], path: Path) -> None:
    fig, axes = plt.subplots(2, 3, figsize=(13, 6))
    for ax, (n, r) in zip(axes.flat, per.items(), strict=False):
        idx = np.asarray(r["index"])
        for j, b in enumerate(r["n_b_values"]):
            ax.semilogy(r["n_a_values"], idx[:, j], "o-", label=f"N_b={b}")
        ax.axvline(r["n_a"], color="k", ls=":")
        ax.set_title(f"{n}: N_a={r['n_a']}, N_b={r['n_b']}")
        ax.set_xlabel("N_a (input delays)")
        ax.set_ylabel("Lipschitz index")
        ax.legend(fontsize=7)
    _save(fig, path)


def hyperband_figure(winners: dict[str, Any], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for i, (_n, w) in enumerate(winners.items()):
        tr = w.get("trials", [])
        ax.scatter(
            [i] * len(tr),
            [t["value"] for t in tr],
            s=8,
            alpha=0.5,
            c=["C0" if t["state"] == "complete" else "C7" for t in tr],
        )
        if "val_mse_scaled" in w:
            ax.scatter([i], [w["val_mse_scaled"]], marker="*", s=120, c="C3")
    if any(w.get("trials") for w in winners.values()):
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "Hyperband disabled: structure from the config", ha="center", transform=ax.transAxes)
    ax.set_xticks(
        range(len(winners)),
        [f"{n}\n{w['hidden']} {w['activation']} lr={w['lr']}" for n, w in winners.items()],
        fontsize=7,
    )
    ax.set_ylabel("validation MSE (scaled); grey: pruned")
    ax.set_title("Hyperband trials and winners")
    _save(fig, path)


def train_figures(
    curves: dict[str, Any], parity: dict[str, Any], fr: dict[int, Any], p_parity: Path, p_ts: Path
) -> None:
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (n, (y, p)) in zip(axes.flat, parity.items(), strict=False):
        ax.plot(y, p, ",", alpha=0.5)
        lo, hi = float(np.min(y)), float(np.max(y))
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_title(f"{n} test, one-step")
        ax.set_xlabel("measured")
        ax.set_ylabel("predicted")
    _save(fig, p_parity)
    fig, axes = plt.subplots(3, 2, figsize=(13, 9))
    for w, f in fr.items():
        for j, (tgt, pred) in enumerate(f["pred"].items()):
            ax = axes[w - 1, j]
            meas = f["meas"][tgt]
            m = min(5, meas.shape[0])
            ax.plot(meas[:m].reshape(-1), "k", lw=1, label="plant")
            ax.plot(pred[:m].reshape(-1), "C1", lw=1, label="free run")
            ax.set_title(f"{tgt}: first {m} test experiments, free run")
            ax.legend(fontsize=7)
    _save(fig, p_ts)


def trace_figure(traces: dict[str, Any], path: Path) -> None:
    fig, axes = plt.subplots(len(traces), 2, figsize=(12, 2.2 * len(traces)), squeeze=False)
    for i, (n, r) in enumerate(traces.items()):
        for c in range(r.trace.shape[0]):
            axes[i, 0].plot(r.trace_steps, r.trace[c, :, 0], lw=0.6, label=f"chain {c}")
            axes[i, 1].plot(r.trace_steps, r.trace_loglik[c], lw=0.6)
        for ax in axes[i]:
            ax.axvspan(0, r.burn_in, color="0.85", zorder=-1)
            ax.axvline(r.burn_in, color="k", ls="--", lw=0.8)
        axes[i, 0].set_title(f"{n}: weight w1[0,0] (grey: burn-in)", fontsize=9)
        axes[i, 1].set_title(f"{n}: log-likelihood (subsample)   R-hat max {r.diagnostics['rhat_max']:.3f}", fontsize=9)
        axes[i, 0].legend(fontsize=6)
    _save(fig, path)


def band_figure(preds: dict[str, Any], noise: list[float], bs: Any, nets: list[str], path: Path) -> None:
    from .band import band

    fig, axes = plt.subplots(len(nets), 1, figsize=(12, 2.0 * len(nets)), squeeze=False)
    for ax, n, s in zip(axes[:, 0], nets, noise, strict=True):
        p, y = preds[n]
        m = min(400, len(y))
        mean, lo, hi = band(p[:, :m], s, bs)
        ax.fill_between(np.arange(m), lo, hi, color="C0", alpha=0.3, label="band")
        ax.plot(y[:m], "k", lw=0.8, label="plant")
        ax.plot(mean, "C1", lw=0.8, label="ensemble mean")
        ax.set_title(f"{n}: test, one-step, noise_k={bs.noise_k:.2f}", fontsize=9)
        ax.legend(fontsize=6, loc="upper right")
    _save(fig, path)


def reduction_figure(rc: Any, target: float, width_keep: float, path: Path) -> None:
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].semilogx(rc.ks, rc.width, "o-")
    ax[0].axhline(width_keep, color="k", ls=":")
    ax[0].set_ylabel("band width / full ensemble's")
    ax[1].semilogx(rc.ks, rc.coverage, "o-")
    ax[1].axhline(target, color="k", ls=":")
    ax[1].set_ylabel("worst network coverage (validation)")
    for a in ax:
        a.axvline(rc.k_min, color="C3", ls="--", label=f"K_min={rc.k_min}")
        a.axvline(rc.k_chosen, color="C2", ls="--", label=f"K (+25%)={rc.k_chosen}")
        a.set_xlabel("kept members K'")
        a.legend(fontsize=7)
    _save(fig, path)


def export_figure(back: Any, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(9, 4))
    for spec, th in zip(back.nets, back.thetas, strict=True):
        ax.hist(th.std(axis=0), bins=50, histtype="step", label=spec.name, log=True)
    ax.set_xlabel("posterior std of each weight (scaled units)")
    ax.set_title(f"exported posterior: K={back.k}")
    ax.legend(fontsize=7)
    _save(fig, path)
