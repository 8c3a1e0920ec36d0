"""LHS stratification, regressor layout, band calibration, reduction and the export format."""

import json

import numpy as np
import pytest
import torch
from offline_train import band as bandmod
from offline_train import config, doe, export, narx


def test_lhs_is_stratified_in_every_input() -> None:
    n = 200
    d = doe.lhs_design(n, [1.0, 5.0], [1.3, 4.0], seed=4)
    lo = np.array([1.0, 1.0, 1.0, 1.3])
    hi = np.array([5.0, 5.0, 5.0, 4.0])
    strata = np.floor((d - lo) / (hi - lo) * n).astype(int)
    # Latin hypercube: each of the n equal strata of every input holds exactly one point.
    for j in range(4):
        assert sorted(strata[:, j]) == list(range(n))
    _, max_off = doe.correlation(d)
    assert max_off < 0.2


def test_bad_bounds_are_rejected() -> None:
    with pytest.raises(ValueError, match="bounds"):
        doe.lhs_design(10, [5.0, 1.0], [1.3, 4.0], seed=0)


def test_regressor_columns_follow_the_contract_and_stay_in_experiment() -> None:
    exp = np.repeat([0, 1], 10)
    data = {
        "well1.q_g_slpm": np.arange(20.0),
        "p_pump_bar": 100 + np.arange(20.0),
        "well1.q_l_lpm": 200 + np.arange(20.0),
        "well1.p_rh_bar": 300 + np.arange(20.0),
    }
    regs = narx.gaslift_regressors(1, 3, 2)
    x, y, idx = narx.build_xy(data, exp, regs, "well1.p_rh_bar")
    assert x.shape == (2 * 7, 3 + 3 + 2 + 2)
    assert idx[0] == 3 and 10 not in idx and 12 not in idx and idx[7] == 13
    # Row for k = 3: q_g at lags 1..3, p_pump 1..3, measured q_l 1..2, p_rh 1..2.
    assert list(x[0]) == [2, 1, 0, 102, 101, 100, 202, 201, 302, 301]
    assert y[0] == 303


def test_target_kinds() -> None:
    # The default twin predicts what the rig measures; the paper's holdups are a named option.
    assert [t for _, t, w in narx.gaslift_targets() if w == 2] == ["well2.q_l_lpm", "well2.p_rh_bar"]
    assert [n for n, _, _ in narx.gaslift_targets("holdups")][:2] == ["well1.m_g", "well1.m_l"]
    assert [r.var for r in narx.gaslift_regressors(3, 2, 1, "holdups")][2:] == ["well3.m_g_kg", "well3.m_l_kg"]
    with pytest.raises(ValueError, match=r"model\.targets must be one of measured, holdups"):
        narx.gaslift_targets("flows")


def test_batched_mlp_matches_torch_module() -> None:
    torch.manual_seed(0)
    m = narx.MisoMLP(14, [20, 10], "tanh")
    x = torch.randn(50, 14)
    theta = m.flat()
    assert theta.shape[1] == narx.n_params(m.sizes)
    y = narx.mlp_forward(theta, x, m.sizes, "tanh")[0]
    torch.testing.assert_close(y, m(x).detach(), rtol=1e-5, atol=1e-6)


def test_ensemble_predict_is_the_same_in_any_chunking() -> None:
    # The default chunk follows K x width (64 rows at the floor here); rows are independent,
    # so any chunking gives the same predictions (to float32 rounding: the batched matmuls
    # may sum in another order for another shape).
    rng = np.random.default_rng(3)
    spec = narx.NetSpec(
        name="n",
        target="t",
        regressors=narx.gaslift_regressors(1, 5, 2),
        hidden=[30, 20],
        activation="tanh",
        x_mean=rng.normal(size=14),
        x_std=rng.uniform(0.5, 2.0, size=14),
        y_mean=0.3,
        y_std=2.0,
    )
    theta = rng.normal(size=(40, narx.n_params(spec.layer_sizes))) * 0.3
    x = rng.normal(size=(1000, 14))
    whole = bandmod.ensemble_predict(spec, theta, x, chunk=1000)
    y = (
        spec.y_mean
        + spec.y_std
        * narx.mlp_forward(
            torch.as_tensor(theta, dtype=torch.float32),
            torch.as_tensor((x - spec.x_mean) / spec.x_std, dtype=torch.float32),
            spec.layer_sizes,
            "tanh",
        ).numpy()
    )
    np.testing.assert_allclose(whole, y, rtol=1e-6, atol=1e-6)
    for chunk in (None, 1, 7, 333):
        np.testing.assert_allclose(bandmod.ensemble_predict(spec, theta, x, chunk=chunk), whole, rtol=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        bandmod.ensemble_predict(spec, theta, x, chunk=0)


def test_noise_k_calibration_hits_the_target_on_data() -> None:
    rng = np.random.default_rng(0)
    n = 5000
    y = rng.normal(size=n)
    preds = np.tile(np.zeros(n), (20, 1)) + 0.01 * rng.normal(size=(20, n))
    k = bandmod.calibrate_noise_k([preds], [y], [1.0], target=0.95)
    _, lo, hi = bandmod.band(preds, 1.0, bandmod.BandSpec(noise_k=k))
    assert bandmod.coverage(y, lo, hi) >= 0.95
    assert 1.85 < k < 2.05  # ~1.96 for a unit Gaussian
    _, lo, hi = bandmod.band(preds, 1.0, bandmod.BandSpec(noise_k=k - 0.05))
    assert bandmod.coverage(y, lo, hi) < 0.95


def test_reduction_finds_the_smallest_k_and_adds_25_percent() -> None:
    rng = np.random.default_rng(1)
    n = 2000
    preds = rng.normal(size=(400, n))
    y = 0.5 * rng.normal(size=n)
    rc = bandmod.reduction_curve(
        [preds], [y], [0.0], bandmod.BandSpec(noise_k=0.0), 0.9, [5, 10, 20, 50, 100, 200, 400], width_keep=0.85
    )
    assert rc.width[-1] == pytest.approx(1.0)
    assert np.all(np.diff(rc.width) >= -0.02)  # wider band with more members
    assert rc.k_min in rc.ks and rc.k_min < 400
    i = list(rc.ks).index(rc.k_min)
    assert rc.width[i] >= 0.85 and rc.coverage[i] >= 0.9 and rc.width[i - 1] < 0.85
    assert rc.k_chosen == int(np.ceil(1.25 * rc.k_min))


def _spec(name: str = "well1.q_l") -> narx.NetSpec:
    regs = narx.gaslift_regressors(1, 5, 2)
    return narx.NetSpec(name, "well1.q_l_lpm", regs, [60], "relu", np.zeros(14), np.ones(14), 7.5, 1.0, 0.2)


def test_export_writes_the_contract_layout() -> None:
    specs = [_spec("well1.q_l"), _spec("well1.p_rh")]
    p = narx.n_params(specs[0].layer_sizes)
    assert p == 961
    thetas = [np.random.default_rng(i).normal(size=(7, p)) for i in range(2)]
    blob = export.to_bytes(specs, thetas, 3, bandmod.BandSpec(), {"seed": 0}, "float32")
    header = json.loads(blob[8 : 8 + int.from_bytes(blob[:8], "little")])
    assert header["well1.q_l.w1"]["shape"] == [7, 60, 14]
    assert header["well1.q_l.b1"]["shape"] == [7, 60]
    assert header["well1.q_l.w2"]["shape"] == [7, 60]
    assert header["well1.q_l.b2"]["shape"] == [7]
    assert header["well1.p_rh.w1"]["dtype"] == "F32"
    meta = header["__metadata__"]
    assert meta["format"] == "gaslift-twin-posterior" and meta["schema_version"] == "1"
    spec = json.loads(meta["spec"])
    assert spec["version"] == 3 and spec["schema_version"] == 1
    assert spec["networks"][0]["regressors"][0] == {"var": "well1.q_g_slpm", "lags": [1, 2, 3, 4, 5]}
    back = export.read(blob)
    np.testing.assert_allclose(back.thetas[1], thetas[1].astype(np.float32), rtol=0, atol=0)


def test_export_rejects_mismatched_k_and_nan() -> None:
    specs = [_spec("a"), _spec("b")]
    with pytest.raises(ValueError, match="same number of members"):
        export.to_bytes(specs, [np.zeros((3, 961)), np.zeros((4, 961))], 1, bandmod.BandSpec(), {})
    bad = np.zeros((3, 961))
    bad[0, 5] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        export.to_bytes(specs, [bad, np.zeros((3, 961))], 1, bandmod.BandSpec(), {})


def test_packaged_configs_parse_and_unknown_fields_fail(tmp_path) -> None:
    assert config.load("quick").doe.n_experiments < config.load("paper").doe.n_experiments
    assert config.load("paper").mcmc.n_samples == 50_000
    # paper_net: the paper's sizes, with the paper's network instead of a search.
    pn, paper = config.load("paper_net"), config.load("paper")
    assert (pn.doe.n_experiments, pn.mcmc.n_samples, pn.mcmc.burn_in) == (
        paper.doe.n_experiments,
        paper.mcmc.n_samples,
        paper.mcmc.burn_in,
    )
    assert not pn.hyperband.enabled and pn.hyperband.hidden == [60] and pn.hyperband.activation == "relu"
    assert (pn.lipschitz.n_a, pn.lipschitz.n_b) == (5, 2)
    f = tmp_path / "workers.toml"
    f.write_text("workers = 0\n")
    with pytest.raises(ValueError, match="workers must be >= 1"):
        config.load(f)
    f = tmp_path / "bad.toml"
    f.write_text("[mcmc]\nstepsize = 0.1\n")
    with pytest.raises(ValueError, match=r"bad.toml.mcmc: unknown field 'stepsize'"):
        config.load(f)
