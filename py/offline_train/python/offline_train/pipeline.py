"""The offline pipeline: one function per stage, each reading and writing a run folder.

Stages communicate only through files in the run folder, so any stage can be re-run alone
(``python -m offline_train <stage> --run DIR``) after the ones before it.  Every stage writes
a JSON summary (``<stage>.json``, with its wall time) and a PNG figure.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from . import band as bandmod
from . import doe, export, figures, hyperband, lipschitz, mcmc, narx, ranking
from .config import Config
from .train import Trainer

STAGES = ["doe", "rank", "lipschitz", "hyperband", "train", "mcmc", "band", "reduce", "export"]


def _write_json(run: Path, name: str, obj: dict[str, Any]) -> None:
    (run / f"{name}.json").write_text(json.dumps(obj, indent=2, default=_jsonable))


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _read_json(run: Path, name: str) -> dict[str, Any]:
    p = run / f"{name}.json"
    if not p.exists():
        raise FileNotFoundError(f"{p} missing: run the '{name}' stage first")
    return json.loads(p.read_text())


def _dataset(run: Path) -> dict[str, np.ndarray]:
    p = run / "dataset.parquet"
    if not p.exists():
        raise FileNotFoundError(f"{p} missing: run the 'doe' stage first")
    return doe.read_parquet(p)


# ---------------------------------------------------------------------------------------
def stage_doe(cfg: Config, run: Path) -> dict[str, Any]:
    c = cfg.doe
    design = doe.lhs_design(c.n_experiments, c.q_g_bounds_slpm, c.p_pump_bounds_bar, cfg.seed)
    corr, max_off = doe.correlation(design)
    t0 = time.perf_counter()
    with tqdm(total=c.n_experiments, desc="doe: simulate", unit="exp") as bar:
        data = doe.simulate(design, c.v_o, c.duration_s, c.dt_s, c.sensor_noise, cfg.seed, progress=bar.update)
    sim_s = time.perf_counter() - t0
    # The plant can leave its physical envelope after a large P_pump drop at low gas lift
    # (reported to plant_sim); such experiments are dropped and listed, never trained on.
    bad = doe.unphysical_experiments(data)
    if len(bad):
        tqdm.write(f"doe: dropping {len(bad)} experiment(s) with non-physical states: {bad.tolist()[:20]}")
        data = doe.drop_experiments(data, bad)
    doe.write_parquet(data, run / "dataset.parquet")
    np.save(run / "design.npy", design)
    figures.doe_figure(design, corr, doe.DESIGN_COLUMNS, run / "doe.png")
    n_rows = len(data["t_s"])
    return {
        "n_experiments": c.n_experiments,
        "rows": n_rows,
        "columns": [k.replace(".", "_") for k in data],
        "input_correlation_max_abs_offdiag": max_off,
        "dropped_unphysical_experiments": bad.tolist(),
        "dropped_design_points": {
            int(j): {"from": design[j - 1].tolist() if j else None, "to": design[j].tolist()} for j in bad[:50]
        },
        "simulate_s": sim_s,
        "simulated_s_per_wall_s": n_rows * c.dt_s / sim_s,
    }


def _candidates(data: dict[str, np.ndarray], max_lag: int) -> tuple[list[narx.Regressor], list[str]]:
    regs = [narx.Regressor(v, tuple(range(1, max_lag + 1))) for v in doe.DESIGN_COLUMNS]
    names = [f"{r.var}@{lag}" for r in regs for lag in r.lags]
    return regs, names


def stage_rank(cfg: Config, run: Path) -> dict[str, Any]:
    data = _dataset(run)
    regs, names = _candidates(data, cfg.rank.max_lag)
    out: dict[str, Any] = {"candidates": names, "per_output": {}}
    rng = np.random.default_rng(cfg.seed)
    for net, target, _ in tqdm(narx.gaslift_targets(cfg.model.targets), desc="rank"):
        x, y, _ = narx.build_xy(data, data["experiment"], regs, target)
        if len(y) > cfg.rank.rows:
            sel = rng.choice(len(y), cfg.rank.rows, replace=False)
            x, y = x[sel], y[sel]
        r = ranking.gram_schmidt_rank(x, y, names)
        out["per_output"][net] = {"order": r.names, "err": r.err, "by_variable": ranking.aggregate_by_variable(r)}
    figures.ranking_figure(out["per_output"], run / "rank.png")
    return out


def _well_builder(data: dict[str, np.ndarray], target: str, well: int, kind: str) -> Callable[[int, int], tuple]:
    def build(n_a: int, n_b: int) -> tuple[np.ndarray, np.ndarray]:
        x, y, _ = narx.build_xy(data, data["experiment"], narx.gaslift_regressors(well, n_a, n_b, kind), target)
        return x, y

    return build


def stage_lipschitz(cfg: Config, run: Path) -> dict[str, Any]:
    data = _dataset(run)
    c = cfg.lipschitz
    per: dict[str, Any] = {}
    for net, target, well in tqdm(narx.gaslift_targets(cfg.model.targets), desc="lipschitz"):
        res = lipschitz.choose_orders(
            _well_builder(data, target, well, cfg.model.targets),
            c.n_a_max,
            c.n_b_max,
            tol=c.tol,
            p_frac=c.p_frac,
            max_rows=c.rows,
            seed=cfg.seed,
        )
        per[net] = {
            "n_a": res.n_a,
            "n_b": res.n_b,
            "index": res.index,
            "n_a_values": res.n_a_values,
            "n_b_values": res.n_b_values,
        }
    n_a = max(v["n_a"] for v in per.values())
    n_b = max(v["n_b"] for v in per.values())
    figures.lipschitz_figure(per, run / "lipschitz.png")
    used_a = c.n_a or n_a
    used_b = c.n_b or n_b
    return {"per_output": per, "chosen_n_a": n_a, "chosen_n_b": n_b, "n_a": used_a, "n_b": used_b}


class _Splits:
    """Regressors and targets of one network for the train/validation/test experiments."""

    def __init__(self, cfg: Config, data: dict[str, np.ndarray], net: str, target: str, well: int, n_a: int, n_b: int):
        exp = data["experiment"]
        tr, va, te = narx.split_experiments(exp, cfg.train.split, cfg.seed)
        self.ids = {"train": tr, "val": va, "test": te}
        self.regs = narx.gaslift_regressors(well, n_a, n_b, cfg.model.targets)
        self.net, self.target, self.well = net, target, well
        self.xy = {}
        for k, ids in self.ids.items():
            rows = np.flatnonzero(np.isin(exp, ids))
            x, y, idx = narx.build_xy(data, exp, self.regs, target, rows)
            self.xy[k] = (x, y, idx)
        x_tr, y_tr, _ = self.xy["train"]
        self.x_mean, self.x_std = narx.fit_scaler(x_tr)
        self.y_mean, y_std = narx.fit_scaler(y_tr[:, None])
        self.y_mean, self.y_std = float(self.y_mean[0]), float(y_std[0])

    def scaled(self, split: str) -> tuple[np.ndarray, np.ndarray]:
        x, y, _ = self.xy[split]
        return (x - self.x_mean) / self.x_std, (y - self.y_mean) / self.y_std


def _orders(cfg: Config, run: Path, net: str) -> tuple[int, int]:
    """(N_a, N_b) of network ``net``: the overrides, else its own Lipschitz choice
    (``per_network``) or the largest over all networks."""
    lip = _read_json(run, "lipschitz")
    if cfg.lipschitz.per_network:
        own = lip["per_output"][net]
        return cfg.lipschitz.n_a or int(own["n_a"]), cfg.lipschitz.n_b or int(own["n_b"])
    return int(lip["n_a"]), int(lip["n_b"])


def stage_hyperband(cfg: Config, run: Path) -> dict[str, Any]:
    c = cfg.hyperband
    data = _dataset(run)
    winners: dict[str, Any] = {}
    orders: dict[str, tuple[int, int]] = {}
    rng = np.random.default_rng(cfg.seed)
    for net, target, well in tqdm(narx.gaslift_targets(cfg.model.targets), desc="hyperband"):
        n_a, n_b = orders[net] = _orders(cfg, run, net)
        if not c.enabled:
            winners[net] = {"hidden": c.hidden, "activation": c.activation, "lr": c.lr, "source": "config"}
            continue
        sp = _Splits(cfg, data, net, target, well, n_a, n_b)
        x_tr, y_tr = sp.scaled("train")
        x_va, y_va = sp.scaled("val")
        sel = rng.choice(len(y_tr), min(c.rows, len(y_tr)), replace=False)
        sel_v = rng.choice(len(y_va), min(c.rows // 4 or 1, len(y_va)), replace=False)

        def curve(p: dict[str, Any], _x=x_tr[sel], _y=y_tr[sel], _xv=x_va[sel_v], _yv=y_va[sel_v]):
            return Trainer(_x, _y, _xv, _yv, p["hidden"], p["activation"], p["lr"], c.batch_size, cfg.seed).curve(
                c.max_epochs
            )

        def space(trial, _c=c):
            return hyperband.paper_space(trial, _c.max_layers, _c.max_units, tuple(_c.activations))

        res = hyperband.search(space, curve, c.max_epochs, c.budget_epochs, seed=cfg.seed)
        winners[net] = {
            **res.best_params,
            "val_mse_scaled": res.best_value,
            "n_trials": res.n_trials,
            "n_complete": res.n_complete,
            "epochs_used": res.epochs_used,
            "source": "hyperband",
            "trials": res.trials,
        }
    figures.hyperband_figure(winners, run / "hyperband.png")
    n_a = max(a for a, _ in orders.values())
    n_b = max(b for _, b in orders.values())
    return {"winners": winners, "n_a": n_a, "n_b": n_b, "orders": {k: list(v) for k, v in orders.items()}}


def _free_run(
    models: dict[str, Any], data: dict[str, np.ndarray], well: int, test_ids: np.ndarray
) -> dict[str, np.ndarray]:
    """Both networks of one well rolled forward over each test experiment, inputs measured.

    Each network's lagged outputs come from the free run itself (its own and its sibling's
    predictions), never from the data: a multi-step prediction from the inputs alone.
    """
    exp = data["experiment"]
    names = [n for n in models if n.startswith(f"well{well}.")]
    specs = {n: models[n]["spec"] for n in names}
    thetas = {n: torch.as_tensor(models[n]["theta"], dtype=torch.float32) for n in names}
    rows = [np.flatnonzero(exp == e) for e in test_ids]
    t = min(len(r) for r in rows)
    idx = np.stack([r[:t] for r in rows])  # [E, T]
    series = {v: np.asarray(data[v], dtype=np.float64)[idx] for v in data if v.startswith(("well", "p_pump"))}
    sim = {specs[n].target: series[specs[n].target].copy() for n in specs}
    max_lag = max(max(r.lags) for s in specs.values() for r in s.regressors)
    for k in range(max_lag, t):
        preds = {}
        for n, s in specs.items():
            cols = []
            for r in s.regressors:
                src = sim[r.var] if r.var in sim else series[r.var]
                cols += [src[:, k - lag] for lag in r.lags]
            x = (np.stack(cols, axis=1) - s.x_mean) / s.x_std
            with torch.no_grad():
                y = narx.mlp_forward(thetas[n], torch.as_tensor(x, dtype=torch.float32), s.layer_sizes, s.activation)
            preds[s.target] = s.y_mean + s.y_std * y.numpy()[0]
        for v, p in preds.items():
            sim[v][:, k] = p
    return {"pred": sim, "meas": {v: series[v] for v in sim}, "start": max_lag}


def stage_train(cfg: Config, run: Path) -> dict[str, Any]:
    c = cfg.train
    data = _dataset(run)
    hb = _read_json(run, "hyperband")
    n_a, n_b = int(hb["n_a"]), int(hb["n_b"])
    orders = {k: tuple(v) for k, v in hb.get("orders", {}).items()}
    models: dict[str, Any] = {}
    metrics: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    parity: dict[str, Any] = {}
    for net, target, well in tqdm(narx.gaslift_targets(cfg.model.targets), desc="train"):
        w = hb["winners"][net]
        sp = _Splits(cfg, data, net, target, well, *orders.get(net, (n_a, n_b)))
        x_tr, y_tr = sp.scaled("train")
        if c.max_train_rows and len(y_tr) > c.max_train_rows:
            sel = np.random.default_rng(cfg.seed).choice(len(y_tr), c.max_train_rows, replace=False)
            x_tr, y_tr = x_tr[sel], y_tr[sel]
        x_va, y_va = sp.scaled("val")
        tr = Trainer(x_tr, y_tr, x_va, y_va, w["hidden"], w["activation"], w["lr"], c.batch_size, cfg.seed)
        res = tr.fit(c.epochs, c.patience)
        theta = tr.model.flat().numpy()
        # Noise level of the Gaussian likelihood: the residual std on the training rows.
        with torch.no_grad():
            r_tr = tr.model(torch.as_tensor(x_tr, dtype=torch.float32)).numpy() - y_tr
        sigma_s = float(np.sqrt(np.mean(r_tr**2)))
        spec = narx.NetSpec(
            net,
            target,
            sp.regs,
            list(w["hidden"]),
            w["activation"],
            sp.x_mean,
            sp.x_std,
            sp.y_mean,
            sp.y_std,
            sigma_s * sp.y_std,
        )
        models[net] = {"spec": spec, "theta": theta, "sigma_scaled": sigma_s}
        x_te, y_te = sp.scaled("test")
        with torch.no_grad():
            p_te = tr.model(torch.as_tensor(x_te, dtype=torch.float32)).numpy()
        e_s = p_te - y_te
        metrics[net] = {
            "epochs": len(res.val_loss),
            "best_epoch": res.best_epoch,
            "sigma_scaled": sigma_s,
            "noise_std": sigma_s * sp.y_std,
            "test_one_step": {
                "mse_scaled": float(np.mean(e_s**2)),
                "mae_scaled": float(np.mean(np.abs(e_s))),
                "mse_phys": float(np.mean((e_s * sp.y_std) ** 2)),
                "mae_phys": float(np.mean(np.abs(e_s * sp.y_std))),
            },
            "hidden": w["hidden"],
            "activation": w["activation"],
            "lr": w["lr"],
        }
        curves[net] = {"train": res.train_loss, "val": res.val_loss}
        parity[net] = (y_te * sp.y_std + sp.y_mean, p_te * sp.y_std + sp.y_mean)
    # Free run per well on the test experiments.
    _, _, te = narx.split_experiments(data["experiment"], cfg.train.split, cfg.seed)
    fr_plot = {}
    for well in range(1, narx.N_WELLS + 1):
        fr = _free_run(models, data, well, te)
        s0 = fr["start"]
        for net in (n for n in models if n.startswith(f"well{well}.")):
            tgt = models[net]["spec"].target
            e = fr["pred"][tgt][:, s0:] - fr["meas"][tgt][:, s0:]
            ys = models[net]["spec"].y_std
            metrics[net]["test_free_run"] = {
                "mse_phys": float(np.mean(e**2)),
                "mae_phys": float(np.mean(np.abs(e))),
                "mse_scaled": float(np.mean((e / ys) ** 2)),
                "mae_scaled": float(np.mean(np.abs(e / ys))),
            }
        fr_plot[well] = fr
    torch.save(
        {
            n: {"spec": m["spec"].to_json(), "theta": m["theta"], "sigma_scaled": m["sigma_scaled"]}
            for n, m in models.items()
        },
        run / "models.pt",
    )
    figures.train_figures(curves, parity, fr_plot, run / "train_parity.png", run / "train_timeseries.png")
    tr_ids, va_ids, _ = narx.split_experiments(data["experiment"], cfg.train.split, cfg.seed)
    return {
        "metrics": metrics,
        "n_a": n_a,
        "n_b": n_b,
        "split_experiments": {"train": len(tr_ids), "val": len(va_ids), "test": len(te)},
    }


def _load_models(run: Path) -> dict[str, Any]:
    p = run / "models.pt"
    if not p.exists():
        raise FileNotFoundError(f"{p} missing: run the 'train' stage first")
    raw = torch.load(p, weights_only=False)
    return {
        n: {"spec": narx.NetSpec.from_json(m["spec"]), "theta": m["theta"], "sigma_scaled": m["sigma_scaled"]}
        for n, m in raw.items()
    }


def _split_xy(
    cfg: Config, data: dict[str, np.ndarray], spec: narx.NetSpec, split: str, max_rows: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    ids = dict(
        zip(
            ["train", "val", "test"], narx.split_experiments(data["experiment"], cfg.train.split, cfg.seed), strict=True
        )
    )[split]
    rows = np.flatnonzero(np.isin(data["experiment"], ids))
    x, y, _ = narx.build_xy(data, data["experiment"], spec.regressors, spec.target, rows)
    if max_rows and len(y) > max_rows:
        # Same seed for every network: all six see the same sample times.
        sel = np.sort(np.random.default_rng(cfg.seed + 17).choice(len(y), max_rows, replace=False))
        x, y = x[sel], y[sel]
    return x, y


def _mcmc_network(
    cfg: Config, run: Path, j: int, net: str, progress: Callable[[int], None]
) -> tuple[dict[str, Any], mcmc.MCMCResult]:
    """Sample the posterior of network ``net`` (the j-th): its diagnostics and draws."""
    data = _dataset(run)
    m = _load_models(run)[net]
    spec = m["spec"]
    x, y = _split_xy(cfg, data, spec, "train")
    xs = torch.as_tensor((x - spec.x_mean) / spec.x_std, dtype=torch.float32)
    ys = torch.as_tensor((y - spec.y_mean) / spec.y_std, dtype=torch.float32)
    sizes, act = spec.layer_sizes, spec.activation

    def fwd(theta: torch.Tensor, xb: torch.Tensor, _s=sizes, _a=act) -> torch.Tensor:
        return narx.mlp_forward(theta, xb, _s, _a)

    post = mcmc.GaussianPosterior(fwd, xs, ys, sigma=m["sigma_scaled"], prior_std=cfg.mcmc.prior_std)
    mc = mcmc.MCMCConfig(**{**cfg.mcmc.__dict__, "seed": cfg.seed + j})
    # Prediction diagnostics on 200 validation rows (the same rows for every network).
    xv, _ = _split_xy(cfg, data, spec, "val", 200)
    x_check = torch.as_tensor((xv - spec.x_mean) / spec.x_std, dtype=torch.float32)
    res = mcmc.sample(post, torch.as_tensor(m["theta"][0]), mc, progress=lambda _s: progress(1), x_check=x_check)
    np.savez_compressed(run / f"mcmc_{net}.npz", draws=res.draws, mean=res.mean, cov=res.cov)
    diag = {
        **res.diagnostics,
        "n_params": int(res.draws.shape[-1]),
        "rows": len(y),
        "sampler": mc.sampler,
        "n_samples": mc.n_samples,
        "burn_in": mc.burn_in,
        "chains": mc.n_chains,
    }
    return diag, res


_PROGRESS: Any = None


def _init_mcmc_worker(queue: Any, threads: int) -> None:
    global _PROGRESS
    _PROGRESS = queue
    torch.set_num_threads(threads)


def _mcmc_in_worker(cfg: Config, run: Path, j: int, net: str) -> tuple[dict[str, Any], mcmc.MCMCResult]:
    pending = 0

    def progress(n: int) -> None:
        # Batched: a queue message per step would cost more than a small network's step.
        nonlocal pending
        pending += n
        if pending >= 50:
            _PROGRESS.put(pending)
            pending = 0

    out = _mcmc_network(cfg, run, j, net, progress)
    _PROGRESS.put(pending)
    return out


def stage_mcmc(cfg: Config, run: Path) -> dict[str, Any]:
    nets = list(_load_models(run))
    workers = min(cfg.workers, len(nets))
    results: dict[str, tuple[dict[str, Any], mcmc.MCMCResult]] = {}
    total = cfg.mcmc.n_samples * len(nets)
    with tqdm(total=total, desc=f"mcmc ({len(nets)} networks, {workers} workers)", unit="step", mininterval=1.0) as bar:
        if workers == 1:
            for j, net in enumerate(nets):
                results[net] = _mcmc_network(cfg, run, j, net, bar.update)
        else:
            # spawn, not fork: a forked child inherits torch's thread pools mid-state.
            ctx = mp.get_context("spawn")
            queue = ctx.Queue()
            with ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_init_mcmc_worker, initargs=(queue, cfg.torch_threads)
            ) as pool:
                futures = {pool.submit(_mcmc_in_worker, cfg, run, j, net): net for j, net in enumerate(nets)}
                pending = set(futures)
                while pending:
                    done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    while not queue.empty():
                        bar.update(queue.get())
                    for f in done:
                        results[futures[f]] = f.result()
                while not queue.empty():
                    bar.update(queue.get())
    diag = {net: results[net][0] for net in nets}
    figures.trace_figure({net: results[net][1] for net in nets}, run / "mcmc_trace.png")
    return {"diagnostics": diag, "workers": workers}


# A draw whose validation MSE exceeds this many times the median draw's has left the data:
# a chain that ran away between two divergence checks (finite, but predictions of 1e30 and
# more on some rows). It is screened out of the ensemble and counted.
DRAW_SCREEN_FACTOR = 10.0


def _screen(cfg: Config, data: dict[str, np.ndarray], spec: narx.NetSpec, draws: np.ndarray) -> np.ndarray:
    """Mask of the draws to keep: validation MSE (the 200 check rows of the mcmc stage)
    within ``DRAW_SCREEN_FACTOR`` of the median draw's."""
    x, y = _split_xy(cfg, data, spec, "val", 200)
    with np.errstate(over="ignore", invalid="ignore"):
        mse = np.mean((bandmod.ensemble_predict(spec, draws, x) - y) ** 2, axis=1)
    ok = np.isfinite(mse)
    return ok & (mse <= DRAW_SCREEN_FACTOR * np.median(mse[ok]))


def _ensemble(
    run: Path, models: dict[str, Any], cfg: Config | None = None, data: dict[str, np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """The pooled draws per network; with ``cfg`` and ``data``, runaway draws screened out
    (every network then keeps the same number, the smallest: member j of every network is one
    ensemble member)."""
    out = {}
    for net in models:
        p = run / f"mcmc_{net}.npz"
        if not p.exists():
            raise FileNotFoundError(f"{p} missing: run the 'mcmc' stage first")
        out[net] = np.load(p)["draws"].reshape(-1, models[net]["theta"].shape[1])
    if cfg is None or data is None:
        return out
    kept = {net: out[net][_screen(cfg, data, models[net]["spec"], out[net])] for net in out}
    k = min(len(v) for v in kept.values())
    return {net: v[:k] for net, v in kept.items()}


def screened_counts(run: Path, models: dict[str, Any], cfg: Config, data: dict[str, np.ndarray]) -> dict[str, int]:
    """Draws screened out per network (for the band stage's summary)."""
    raw = _ensemble(run, models)
    return {net: int((~_screen(cfg, data, models[net]["spec"], raw[net])).sum()) for net in raw}


def stage_band(cfg: Config, run: Path) -> dict[str, Any]:
    data = _dataset(run)
    models = _load_models(run)
    ens = _ensemble(run, models, cfg, data)
    screened = screened_counts(run, models, cfg, data)
    preds = {s: {} for s in ("val", "test")}
    with tqdm(total=2 * len(models), desc="band: ensemble predictions", unit="net") as bar:
        for net, m in models.items():
            for s in preds:
                x, y = _split_xy(cfg, data, m["spec"], s, cfg.band.max_rows)
                preds[s][net] = (bandmod.ensemble_predict(m["spec"], ens[net], x), y)
                bar.update()
    nets = list(models)
    noise = [models[n]["spec"].noise_std for n in nets]
    k = bandmod.calibrate_noise_k(
        [preds["val"][n][0] for n in nets],
        [preds["val"][n][1] for n in nets],
        noise,
        cfg.band.target_coverage,
        cfg.band.kind,
    )
    bs = bandmod.BandSpec(cfg.band.kind, cfg.band.lower_q, cfg.band.upper_q, k)
    # noise_k at other coverage levels too: the false-alarm analysis (`sensitivity batch`)
    # compares band levels by these, read from the posterior's provenance.
    levels = {}
    for level in cfg.band.levels:
        try:
            levels[f"{level:g}"] = bandmod.calibrate_noise_k(
                [preds["val"][n][0] for n in nets], [preds["val"][n][1] for n in nets], noise, level, cfg.band.kind
            )
        except RuntimeError:
            levels[f"{level:g}"] = None
    per = {}
    for n, s in zip(nets, noise, strict=True):
        row = {}
        for split in ("val", "test"):
            p, y = preds[split][n]
            mean, lo, hi = bandmod.band(p, s, bs)
            _, lo0, hi0 = bandmod.band(p, s, bandmod.BandSpec(cfg.band.kind, cfg.band.lower_q, cfg.band.upper_q, 0.0))
            width = float(np.mean(hi - lo))
            row[split] = {
                "coverage": bandmod.coverage(y, lo, hi),
                "coverage_epistemic_only": bandmod.coverage(y, lo0, hi0),
                "mean_width": width,
                # Where the width comes from: the ensemble's spread (epistemic) and the
                # noise term 2 noise_k noise_std (aleatoric, the same at every sample).
                "mean_width_epistemic": float(np.mean(hi0 - lo0)),
                "width_noise_term": 2.0 * k * s,
                "epistemic_share": float(np.mean(hi0 - lo0)) / width if width > 0 else 0.0,
                "mae_mean": float(np.mean(np.abs(mean - y))),
                "rmse_mean": float(np.sqrt(np.mean((mean - y) ** 2))),
            }
        per[n] = row
    figures.band_figure(preds["test"], noise, bs, nets, run / "band.png")
    return {
        "noise_k": k,
        "target_coverage": cfg.band.target_coverage,
        "kind": cfg.band.kind,
        "levels": levels,
        "per_network": per,
        "k_members": int(next(iter(ens.values())).shape[0]),
        "draws_screened_out": screened,
    }


def stage_reduce(cfg: Config, run: Path) -> dict[str, Any]:
    data = _dataset(run)
    models = _load_models(run)
    ens = _ensemble(run, models, cfg, data)
    b = _read_json(run, "band")
    bs = bandmod.BandSpec(cfg.band.kind, cfg.band.lower_q, cfg.band.upper_q, float(b["noise_k"]))
    nets = list(models)
    preds, ys = [], []
    for n in tqdm(nets, desc="reduce: ensemble predictions", unit="net"):
        x, y = _split_xy(cfg, data, models[n]["spec"], "val", cfg.band.max_rows)
        preds.append(bandmod.ensemble_predict(models[n]["spec"], ens[n], x))
        ys.append(y)
    rc = bandmod.reduction_curve(
        preds,
        ys,
        [models[n]["spec"].noise_std for n in nets],
        bs,
        cfg.band.target_coverage - cfg.reduce.coverage_tol,
        cfg.reduce.ks,
        cfg.reduce.width_keep,
        cfg.reduce.safety,
        cfg.reduce.repeats,
        cfg.seed,
    )
    figures.reduction_figure(rc, cfg.band.target_coverage, cfg.reduce.width_keep, run / "reduce.png")
    return {
        "ks": rc.ks,
        "relative_width": rc.width,
        "worst_coverage": rc.coverage,
        "k_min": rc.k_min,
        "k_chosen": rc.k_chosen,
        "safety": cfg.reduce.safety,
    }


def stage_export(cfg: Config, run: Path) -> dict[str, Any]:
    data = _dataset(run)
    models = _load_models(run)
    ens = _ensemble(run, models, cfg, data)
    b = _read_json(run, "band")
    red = _read_json(run, "reduce")
    k = int(red["k_chosen"])
    k_full = next(iter(ens.values())).shape[0]
    # One seeded subset for all networks: member j of every network stays one ensemble member.
    sel = np.sort(np.random.default_rng(cfg.seed + 101).choice(k_full, size=k, replace=False))
    nets = list(models)
    bs = bandmod.BandSpec(cfg.band.kind, cfg.band.lower_q, cfg.band.upper_q, float(b["noise_k"]))
    diag = _read_json(run, "mcmc")["diagnostics"]
    prov = {
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "parent_version": None,
        "data": f"plant_sim LHS {cfg.doe.n_experiments} x {cfg.doe.duration_s} s, seed {cfg.seed}, config {cfg.name}",
        "sampler": (
            f"{cfg.mcmc.sampler}: {cfg.mcmc.n_samples} steps, {cfg.mcmc.burn_in} burn-in, {cfg.mcmc.n_chains} chains"
        ),
        "seed": cfg.seed,
        "diagnostics": {
            n: {
                kk: diag[n][kk]
                for kk in ("rhat_max", "ess_bulk_min", "ess_bulk_median", "f_rhat_median", "f_ess_bulk_median")
            }
            for n in nets
        },
        "targets": cfg.model.targets,
        "band": {
            "noise_k": b["noise_k"],
            "target_coverage": b["target_coverage"],
            "levels": b.get("levels", {}),
            "test_coverage": {n: b["per_network"][n]["test"]["coverage"] for n in nets},
            "test_epistemic_share": {n: b["per_network"][n]["test"].get("epistemic_share") for n in nets},
        },
        "reduction": {"k_min": red["k_min"], "k": k, "safety": red["safety"], "from": k_full},
        "draws_screened_out": b.get("draws_screened_out", {}),
    }
    blob = export.to_bytes(
        [models[n]["spec"] for n in nets],
        [ens[n][sel] for n in nets],
        cfg.export.version,
        bs,
        prov,
        cfg.export.dtype,
        cfg.doe.dt_s,
    )
    out = run / cfg.export.file
    export.write(out, blob)
    # Read back: through the Python reader and through twin_core (the extension), both
    # compared with torch on test rows.
    back = export.read(out)
    parity = {}
    rust = None
    try:
        from . import _native

        rust = _native.Posterior.from_bytes(blob)
    except ImportError:
        rust = None
    for n, spec, th in zip(nets, back.nets, back.thetas, strict=True):
        x, _ = _split_xy(cfg, data, spec, "test")
        x = x[:2000]
        p_torch = bandmod.ensemble_predict(spec, th, x)
        row = {
            "max_abs_torch_vs_written": float(
                np.max(np.abs(p_torch - bandmod.ensemble_predict(models[n]["spec"], ens[n][sel], x)))
            )
        }
        if rust is not None:
            p_rust = rust.predict_batch(n, np.ascontiguousarray(x)).T
            row["max_rel_rust_vs_torch"] = float(np.max(np.abs(p_rust - p_torch)) / np.max(np.abs(p_torch)))
        parity[n] = row
    figures.export_figure(back, run / "export.png")
    return {
        "file": str(out),
        "bytes": len(blob),
        "k": k,
        "dtype": cfg.export.dtype,
        "version": cfg.export.version,
        "parity": parity,
        "rust_loader": rust is not None,
    }


STAGE_FUNCS: dict[str, Callable[[Config, Path], dict[str, Any]]] = {
    "doe": stage_doe,
    "rank": stage_rank,
    "lipschitz": stage_lipschitz,
    "hyperband": stage_hyperband,
    "train": stage_train,
    "mcmc": stage_mcmc,
    "band": stage_band,
    "reduce": stage_reduce,
    "export": stage_export,
}


def run_stage(name: str, cfg: Config, run: Path) -> dict[str, Any]:
    torch.set_num_threads(cfg.torch_threads)
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(cfg, default=lambda o: o.__dict__, indent=2))
    t0 = time.perf_counter()
    out = STAGE_FUNCS[name](cfg, run)
    out["wall_s"] = time.perf_counter() - t0
    _write_json(run, name, out)
    return out


def run_pipeline(cfg: Config, run: Path, stages: list[str] | None = None) -> dict[str, float]:
    times = {}
    for s in stages or STAGES:
        times[s] = run_stage(s, cfg, run)["wall_s"]
        tqdm.write(f"[{s}] {times[s]:.1f} s")
    times["total"] = sum(times.values())
    _write_json(run, "timings", times)
    return times
