"""Hyperband over the paper's search space with optuna's HyperbandPruner.

A trial is one configuration trained epoch by epoch; Hyperband's successive halving stops the
poor ones early, so at a fixed budget of training epochs it looks at many more configurations
than random search, which trains each one to the end.  The budget is counted in epochs
actually run, over every trial, so that both methods are compared at equal cost.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import optuna

Suggest = Callable[[optuna.Trial], dict[str, Any]]
Curve = Callable[[dict[str, Any]], Iterator[float]]


def paper_space(
    trial: optuna.Trial, max_layers: int = 4, max_units: int = 100, activations: tuple[str, ...] = ("relu", "tanh")
) -> dict[str, Any]:
    """The paper's space: initial learning rate, 1-4 dense layers, relu/tanh, 20-100 units.

    ``max_layers`` / ``max_units`` / ``activations`` cut it down (the quick and default
    configs), never widen it.
    """
    if not (1 <= max_layers <= 4 and 20 <= max_units <= 100):
        raise ValueError(f"hyperband space caps out of the paper's range: {max_layers} layers, {max_units} units")
    if not activations or not set(activations) <= {"relu", "tanh"}:
        raise ValueError(f"hyperband.activations must be a non-empty subset of relu, tanh, got {list(activations)}")
    n_layers = trial.suggest_int("n_layers", 1, max_layers)
    units = trial.suggest_int("units", 20, max_units, step=10)
    return {
        "lr": trial.suggest_categorical("lr", [1e-3, 1e-2, 1e-1]),
        "activation": trial.suggest_categorical("activation", list(activations)),
        "hidden": [units] * n_layers,
    }


@dataclass
class SearchResult:
    best_params: dict[str, Any]
    best_value: float
    n_trials: int
    n_complete: int
    epochs_used: int
    trials: list[dict[str, Any]]


def search(
    suggest: Suggest,
    curve: Curve,
    max_epochs: int,
    budget_epochs: int,
    seed: int = 0,
    method: str = "hyperband",
    reduction_factor: int = 3,
    min_epochs: int = 1,
) -> SearchResult:
    """Minimise the last value of ``curve(params)`` within ``budget_epochs`` epochs in all.

    ``method``: ``hyperband`` (TPE sampler + HyperbandPruner) or ``random`` (random sampler,
    no pruning: the baseline).
    """
    if method not in ("hyperband", "random"):
        raise ValueError(f"hyperband.method must be 'hyperband' or 'random', got {method!r}")
    if budget_epochs < max_epochs:
        raise ValueError(f"budget of {budget_epochs} epochs is less than one full trial ({max_epochs})")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if method == "hyperband":
        sampler: optuna.samplers.BaseSampler = optuna.samplers.TPESampler(seed=seed)
        pruner: optuna.pruners.BasePruner = optuna.pruners.HyperbandPruner(
            min_resource=min_epochs, max_resource=max_epochs, reduction_factor=reduction_factor
        )
    else:
        sampler = optuna.samplers.RandomSampler(seed=seed)
        pruner = optuna.pruners.NopPruner()
    study = optuna.create_study(direction="minimize", sampler=sampler, pruner=pruner)
    used = 0
    records: list[dict[str, Any]] = []

    def objective(trial: optuna.Trial) -> float:
        nonlocal used
        params = suggest(trial)
        value = float("inf")
        for epoch, value in enumerate(curve(params), start=1):
            used += 1
            trial.report(value, epoch)
            if trial.should_prune() or (used >= budget_epochs and epoch < max_epochs):
                records.append({**params, "epochs": epoch, "value": value, "state": "pruned"})
                raise optuna.TrialPruned
            if epoch >= max_epochs:
                break
        records.append({**params, "epochs": max_epochs, "value": value, "state": "complete"})
        return value

    def stop_when_spent(st: optuna.Study, _t: optuna.trial.FrozenTrial) -> None:
        if used >= budget_epochs:
            st.stop()

    study.optimize(objective, callbacks=[stop_when_spent], catch=())
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not complete:
        raise RuntimeError("Hyperband finished no trial: raise hyperband.budget_epochs")
    best = min(complete, key=lambda t: t.value if t.value is not None else float("inf"))
    best_params = _params_of(best, records)
    return SearchResult(
        best_params=best_params,
        best_value=float(best.value),  # type: ignore[arg-type]
        n_trials=len(study.trials),
        n_complete=len(complete),
        epochs_used=used,
        trials=records,
    )


def _params_of(trial: optuna.trial.FrozenTrial, records: list[dict[str, Any]]) -> dict[str, Any]:
    # Records are appended in trial order (optimize runs trials sequentially).
    rec = records[trial.number]
    return {k: v for k, v in rec.items() if k not in ("epochs", "value", "state")}
