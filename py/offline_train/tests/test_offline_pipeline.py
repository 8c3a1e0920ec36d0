"""The quick pipeline end to end (in CI), and torch vs twin_core on the exported posterior."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import require
from offline_train import config, export
from offline_train.band import ensemble_predict
from offline_train.pipeline import STAGES, run_pipeline, run_stage

native = require("offline_train._native")

# The quick pipeline takes about 2.5 minutes on 2 cores and runs in CI, every test below with
# it (the convergence bar too: it only reads the run's diagnostics).


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("quick")
    run_pipeline(config.load("quick"), run)
    return run


def test_every_stage_wrote_outputs_and_a_figure(quick_run: Path) -> None:
    for s in STAGES:
        out = json.loads((quick_run / f"{s}.json").read_text())
        assert out["wall_s"] > 0
    for png in [
        "doe",
        "rank",
        "lipschitz",
        "hyperband",
        "train_parity",
        "train_timeseries",
        "mcmc_trace",
        "band",
        "reduce",
        "export",
    ]:
        assert (quick_run / f"{png}.png").stat().st_size > 10_000, png
    assert (quick_run / "dataset.parquet").exists()


def test_dataset_has_unit_named_columns(quick_run: Path) -> None:
    import pyarrow.parquet as pq

    cols = set(pq.read_schema(quick_run / "dataset.parquet").names)
    for c in [
        "t_s",
        "p_pump_bar",
        "well1_q_g_slpm",
        "well2_q_l_lpm",
        "well3_p_rh_bar",
        "well1_m_g_kg",
        "well3_m_l_kg",
        "well2_v_o",
    ]:
        assert c in cols


def test_ranking_puts_each_wells_own_inputs_first(quick_run: Path) -> None:
    # On noisy measured data: the pump pressure drives every output most; the riser-head
    # pressure feels its own well's gas injection next. (Q_l's response to Q_g is about 1 %
    # of its value, at the sensor noise's level, so its second place is not asserted.)
    rank = json.loads((quick_run / "rank.json").read_text())["per_output"]
    for i in (1, 2, 3):
        assert next(iter(rank[f"well{i}.q_l"]["by_variable"])) == "p_pump_bar", rank[f"well{i}.q_l"]
        top2 = set(list(rank[f"well{i}.p_rh"]["by_variable"])[:2])
        assert top2 == {f"well{i}.q_g_slpm", "p_pump_bar"}, rank[f"well{i}.p_rh"]["by_variable"]


def test_posterior_moves_and_band_covers_test_data(quick_run: Path) -> None:
    diag = json.loads((quick_run / "mcmc.json").read_text())["diagnostics"]
    assert len(diag) == 6
    for net, d in diag.items():
        for key in ("rhat_max", "ess_bulk_median", "f_rhat_median", "f_ess_bulk_median"):
            assert np.isfinite(d[key]), (net, key, d)
    band = json.loads((quick_run / "band.json").read_text())
    for n, row in band["per_network"].items():
        assert row["val"]["coverage"] >= band["target_coverage"] - 1e-9, n
        assert row["test"]["coverage"] > 0.95, (n, row)
    draws = np.load(quick_run / "mcmc_well1.q_l.npz")["draws"]
    assert draws.reshape(-1, draws.shape[-1]).std(axis=0).max() > 0


def test_predictions_have_converged(quick_run: Path) -> None:
    # The predictions on validation rows have converged (the band is what the twin uses; the
    # weights are not identified and are only reported). Once opt-in as "known to fail" (the
    # holdup twin's m_l networks, issue 5); on the sensor-only quick config it passes.
    diag = json.loads((quick_run / "mcmc.json").read_text())["diagnostics"]
    for net, d in diag.items():
        assert d["f_rhat_median"] < 1.1 and d["f_ess_bulk_median"] > 10, (net, d)


def test_torch_and_twin_core_agree_on_the_exported_posterior(quick_run: Path) -> None:
    red = json.loads((quick_run / "reduce.json").read_text())
    path = quick_run / "posterior.safetensors"
    back = export.read(path)
    rust = native.Posterior.from_file(path)
    assert rust.k == back.k == red["k_chosen"]
    assert rust.net_names == [f"well{i}.{t}" for i in (1, 2, 3) for t in ("q_l", "p_rh")]
    rng = np.random.default_rng(0)
    for spec, theta in zip(back.nets, back.thetas, strict=True):
        # Raw regressors around the training data's scale.
        x = spec.x_mean + spec.x_std * rng.normal(size=(300, spec.n_inputs))
        p_torch = ensemble_predict(spec, theta, x)  # [K, n], torch float32
        p_rust = rust.predict_batch(spec.name, np.ascontiguousarray(x)).T
        scale = np.abs(p_torch).max()
        assert np.max(np.abs(p_rust - p_torch)) / scale < 1e-5, spec.name
    with pytest.raises(native.NativeError, match="no network named"):
        rust.predict_batch("well9.q_l", np.zeros((1, 14)))
    with pytest.raises(native.NativeError, match="regressors"):
        rust.predict_batch("well1.q_l", np.zeros((1, 3)))


def test_free_run_and_one_step_errors_are_reported(quick_run: Path) -> None:
    m = json.loads((quick_run / "train.json").read_text())["metrics"]
    for net, row in m.items():
        assert row["test_one_step"]["mae_phys"] > 0
        assert row["test_free_run"]["mae_phys"] >= 0
        # Scaled one-step error well below the target's spread: the network learnt something.
        assert row["test_one_step"]["mse_scaled"] < 0.1, net


def test_mcmc_draws_do_not_depend_on_the_number_of_workers(quick_run: Path, tmp_path: Path) -> None:
    # Short chains on copies of the quick run: the stage in this process, then in two
    # worker processes; one seed per network makes the draws the same bit for bit.
    import shutil

    draws = {}
    for workers in (1, 2):
        run = tmp_path / f"workers{workers}"
        shutil.copytree(quick_run, run)
        cfg = config.load("quick")
        cfg.workers = workers
        cfg.mcmc.n_samples, cfg.mcmc.burn_in, cfg.mcmc.keep, cfg.mcmc.trace_points = 300, 100, 50, 50
        cfg.mcmc.validate()
        assert run_stage("mcmc", cfg, run)["workers"] == workers
        draws[workers] = {p.name: np.load(p)["draws"] for p in sorted(run.glob("mcmc_*.npz"))}
    assert len(draws[1]) == 6 and draws[1].keys() == draws[2].keys()
    for name, d in draws[1].items():
        assert d.shape[1] == 50, name
        np.testing.assert_array_equal(d, draws[2][name], err_msg=name)
