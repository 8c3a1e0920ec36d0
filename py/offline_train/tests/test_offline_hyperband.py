"""Hyperband beats random search at an equal budget of training epochs on a toy."""

from collections.abc import Iterator

import numpy as np
import optuna
from offline_train.hyperband import paper_space, search


def toy_space(trial: optuna.Trial) -> dict[str, float]:
    return {"a": trial.suggest_float("a", 0.0, 1.0), "b": trial.suggest_float("b", 0.0, 1.0)}


def final_loss(p: dict[str, float]) -> float:
    return (p["a"] - 0.73) ** 2 + 0.5 * (p["b"] - 0.21) ** 2


def toy_curve(p: dict[str, float]) -> Iterator[float]:
    # A learning curve whose early values rank configurations like the final ones do, up to
    # a decaying transient: the setting in which early stopping pays.
    rng = np.random.default_rng(int(1e6 * p["a"]) ^ int(1e6 * p["b"]))
    for e in range(1, 10_000):
        yield final_loss(p) + 0.3 / e + 0.002 * rng.normal()


def test_hyperband_beats_random_search_at_equal_budget() -> None:
    # A budget of 30 full trials: one Hyperband iteration at R = 27, eta = 3 needs ~10 R, and
    # at 8 R (this test's first form) TPE's 10 random start-up trials and an almost unpruned
    # bracket made Hyperband's best the random search's own in half of the seeds (ties).
    max_epochs, budget = 27, 27 * 30
    hb, rs = [], []
    for seed in range(8):
        h = search(toy_space, toy_curve, max_epochs, budget, seed=seed, method="hyperband")
        r = search(toy_space, toy_curve, max_epochs, budget, seed=seed, method="random")
        assert h.epochs_used <= budget + max_epochs and r.epochs_used <= budget + max_epochs
        hb.append(final_loss(h.best_params))
        rs.append(final_loss(r.best_params))
        assert h.n_trials > r.n_trials
    assert np.median(hb) < np.median(rs), (hb, rs)
    assert np.mean(np.array(hb) < np.array(rs)) >= 0.75, (hb, rs)


def test_paper_space_has_the_papers_choices() -> None:
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen = {"lr": set(), "act": set(), "layers": set(), "units": set()}
    for _ in range(200):
        t = study.ask()
        p = paper_space(t)
        seen["lr"].add(p["lr"])
        seen["act"].add(p["activation"])
        seen["layers"].add(len(p["hidden"]))
        seen["units"].update(p["hidden"])
        study.tell(t, 0.0)
    assert seen["lr"] == {1e-3, 1e-2, 1e-1}
    assert seen["act"] == {"relu", "tanh"}
    assert seen["layers"] == {1, 2, 3, 4}
    assert seen["units"] == set(range(20, 101, 10))
