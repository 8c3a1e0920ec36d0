"""The online-learning service: the request handler on real plant data and torch, the message
decoding, and the service over real zenoh on loopback against a Python stand-in for the twin."""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import require
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from offline_train import band as bandmod
from offline_train import doe, export, msgs, narx, serve, signing
from safetensors.numpy import load as st_load

native = require("offline_train._native")

ROOT = Path(__file__).resolve().parents[3]
MODEL = ROOT / "models" / "default.safetensors"
# Well 1 runs at v_o = 0.8 in the default model's data; the drifted state closes it to 0.45.
V_DRIFT = [0.45, 0.4, 0.6]
SLOW = pytest.mark.skipif(os.environ.get("GASLIFT_SLOW") != "1", reason="slow: set GASLIFT_SLOW=1 to run")


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def parent() -> bytes:
    return MODEL.read_bytes()


@pytest.fixture(scope="module")
def quick() -> serve.OnlineConfig:
    return serve.load_config("quick")


def doe_request(n: int = 40, v_o=V_DRIFT, wells=(1,), rid: str = "twin-1-2/1", version: int = 1, **doe_kw) -> dict:
    return {
        "schema_version": 1,
        "request_id": rid,
        "run_id": "run-test",
        "seq": 1900,
        "t_s": 1900.0,
        "posterior_version": version,
        "wells": list(wells),
        "data": {
            "mode": "offline_doe",
            "doe": {
                "schema_version": 1,
                "request_id": f"{rid}/doe",
                "n_experiments": n,
                "experiment_s": 100.0,
                "q_g_slpm": [1.0, 5.0],
                "p_pump_bar": [1.3, 4.0],
                "v_o": list(v_o),
                "v_o_end": None,
                "seed": 7,
                "noise": True,
                "chunk_samples": None,
                **doe_kw,
            },
        },
    }


def meas_series(n: int, v_o=V_DRIFT, seed: int = 3, s0: int = 2800) -> list[dict]:
    """A simulated plant record of ``n`` samples (steps every 100 s) as Meas JSON objects."""
    data = doe.simulate(doe.lhs_design(n // 100, [1.0, 5.0], [1.3, 4.0], seed), v_o, 100.0, 1.0, True, seed)
    out = []
    for k in range(len(data["t_s"])):
        wells = [{"well": i, **{v: float(data[f"well{i}.{v}"][k]) for v in msgs.WELL_FIELDS}} for i in (1, 2, 3)]
        out.append(
            {
                "schema_version": msgs.MEAS_SCHEMA_VERSION,
                "run_id": "run-test",
                "seq": s0 + k,
                "t_s": float(s0 + k),
                "p_pump_bar": float(data["p_pump_bar"][k]),
                "wells": wells,
            }
        )
    return out


def process_request(samples: list[dict], rid: str = "twin-1-2/2") -> dict:
    return {
        "schema_version": 1,
        "request_id": rid,
        "run_id": "run-test",
        "seq": samples[-1]["seq"] + 1,
        "t_s": samples[-1]["t_s"] + 1,
        "posterior_version": 1,
        "wells": [1],
        "data": {
            "mode": "process_data",
            "from_seq": samples[0]["seq"],
            "to_seq": samples[-1]["seq"],
            "recording": None,
            "samples": samples,
        },
    }


def fresh_mae(blob: bytes, net: str, v_o=V_DRIFT) -> float:
    """One-step MAE of the ensemble mean (twin_core) on new DoE data at ``v_o``."""
    data = doe.simulate(doe.lhs_design(20, [1.0, 5.0], [1.3, 4.0], 99), v_o, 100.0, 1.0, True, 99)
    post = native.Posterior.from_bytes(blob)
    spec = next(n for n in export.read(blob).nets if n.name == net)
    x, y, _ = narx.build_xy(data, data["experiment"], spec.regressors, spec.target)
    return float(np.mean(np.abs(post.predict_batch(net, np.ascontiguousarray(x)).mean(axis=1) - y)))


def check_result(res: serve.RetrainResult, parent: bytes, rid: str) -> None:
    new, old = native.Posterior.from_bytes(res.blob), native.Posterior.from_bytes(parent)
    old_spec = json.loads(old.spec_json)
    spec = json.loads(new.spec_json)
    assert res.version == spec["version"] == old_spec["version"] + 1
    prov = spec["provenance"]
    assert prov["retrain_request_id"] == rid and prov["parent_version"] == old_spec["version"]
    assert set(prov["retrained"]) == {"well1.q_l", "well1.p_rh"}
    for info in prov["retrained"].values():
        assert info["val_mse_after"] < info["val_mse_before"]
        assert info["val_coverage"] >= 0.98
        # How much of the band is the ensemble's and whether its chains agree (issue #25 item 5):
        # the band without its noise term is inside the band, so it covers no more.
        assert 0.0 <= info["epistemic_share"] < 1.0
        assert info["coverage_epistemic_only"] <= info["val_coverage_calibrated_on"]
        f_rhat = info["mcmc"]["f_rhat_median"]
        assert f_rhat is None or 0.9 < f_rhat < 10.0, f_rhat
    assert {"data", "finetune", "mcmc", "calibrate"} <= set(prov["wall_s"])
    assert new.k == old.k
    t_new, t_old = st_load(res.blob), st_load(parent)
    assert set(t_new) == set(t_old)
    for key, a in t_old.items():
        b = t_new[key]
        assert a.dtype == b.dtype and a.shape == b.shape, key
        if key.startswith(("well2.", "well3.")):
            assert a.tobytes() == b.tobytes(), key
        else:
            assert a.tobytes() != b.tobytes(), key
    by_name = {n["name"]: n for n in spec["networks"]}
    for n in old_spec["networks"]:
        if n["name"].startswith(("well2.", "well3.")):
            assert by_name[n["name"]] == n
        else:
            for f in ("x_mean", "x_std", "y_mean", "y_std", "regressors", "hidden"):
                assert by_name[n["name"]][f] == n[f], (n["name"], f)
    assert spec["band"] == old_spec["band"]


def test_offline_doe_request_retrains_well1_only(parent: bytes, quick: serve.OnlineConfig) -> None:
    req = msgs.RetrainRequest.from_json(doe_request(40))
    lines: list[str] = []
    res = serve.handle_request(req, parent, quick, lines.append)
    check_result(res, parent, req.request_id)
    assert any("fine-tune" in s for s in lines) and any("data:" in s for s in lines)
    before, after = fresh_mae(parent, "well1.q_l"), fresh_mae(res.blob, "well1.q_l")
    assert after < 0.3 * before, (before, after)


def _blurred(parent: bytes, version: int) -> bytes:
    """``parent`` as version ``version`` with well 1's weights halved (a bad starting point)."""
    p = export.read(parent)
    thetas = [t * 0.5 if n.name.startswith("well1.") else t for n, t in zip(p.nets, p.thetas, strict=True)]
    band = bandmod.BandSpec(**{k: p.spec["band"][k] for k in ("kind", "lower_q", "upper_q", "noise_k")})
    return export.to_bytes(p.nets, thetas, version, band, p.spec.get("provenance") or {}, dt_s=p.spec["dt_s"])


def test_init_version_starts_the_fine_tune_from_that_posterior(parent: bytes, quick: serve.OnlineConfig) -> None:
    """A settled retraining starts the wells' networks from the version before the blend."""
    serving = _blurred(parent, 2)
    plain = msgs.RetrainRequest.from_json(doe_request(30, version=2))
    from_blur = serve.handle_request(plain, serving, quick, lambda _: None)
    req = msgs.RetrainRequest.from_json({**doe_request(30, version=2), "init_version": 1})
    assert msgs.RetrainRequest.from_json(req.to_json()) == req
    lines: list[str] = []
    res = serve.handle_request(req, serving, quick, lines.append, parent)
    assert any("init: well1.q_l, well1.p_rh from posterior v1" in s for s in lines), lines
    prov = export.read(res.blob).spec["provenance"]
    assert prov["init_version"] == 1 and prov["parent_version"] == 2
    # The fine-tune's starting error is the init posterior's, not the serving one's.
    reference = serve.handle_request(msgs.RetrainRequest.from_json(doe_request(30)), parent, quick, lambda _: None)
    start = {n: i["val_mse_before"] for n, i in prov["retrained"].items()}
    ref = {n: i["val_mse_before"] for n, i in export.read(reference.blob).spec["provenance"]["retrained"].items()}
    blur = {n: i["val_mse_before"] for n, i in export.read(from_blur.blob).spec["provenance"]["retrained"].items()}
    for n in start:
        assert start[n] == pytest.approx(ref[n], rel=1e-6) and blur[n] != pytest.approx(ref[n], rel=0.1), (
            n,
            start,
            ref,
            blur,
        )
    # Not at hand (a restarted trainer): the serving networks, and it says so.
    lines.clear()
    res = serve.handle_request(req, serving, quick, lines.append, None)
    assert (
        any("is not at hand" in s for s in lines) and export.read(res.blob).spec["provenance"]["init_version"] is None
    )


def test_the_free_run_rolls_a_focused_does_focused_experiments(parent: bytes, quick: serve.OnlineConfig) -> None:
    focus = {"p_pump_bar": [1.3, 1.5], "share": 0.5, "p_pump_now_bar": 1.38}
    req = msgs.RetrainRequest.from_json(doe_request(60, focus=focus))
    held = dataclasses.replace(quick, freerun=dataclasses.replace(quick.freerun, holds=True))
    spec = export.read(serve.handle_request(req, parent, held, lambda _: None).blob).spec
    prov = spec["provenance"]
    info = prov["free_run"]["well1"]
    assert info["on"].startswith("the ") and "focused experiments" in info["on"], info
    # And the hold experiments: 9 training ones (1, 1.5, .., 5 sL/min) and 8 validation ones
    # between them, at the measured pump pressure, not the band's middle.
    assert info["hold_experiments"] == 17 and "9/8 hold experiments" in info["on"], info
    assert info["holds"]["p_pump_bar"] == 1.38 and info["holds"]["train_q_g_slpm"][::8] == [1.0, 5.0], info
    n_doe = info["experiments_train"] + info["experiments_val"] - info["hold_experiments"]
    # Only the focused ones: the 30 drawn in the band, and the few of the other 30 that fell in it.
    assert info["experiments_train"] >= 20 and 30 <= n_doe <= 40, info
    # The members are the pooled draws that hold the steady state best.
    for name in ("well1.q_l", "well1.p_rh"):
        sel = prov["retrained"][name]["member_selection"]
        assert sel["pool"] > 13 and sel["hold_mse_kept_max"] <= sel["hold_mse_pool_median"], sel
    # The posterior carries the plant model's steady states of the retrained well at the
    # request's opening, over the gas range and the focus band (and the measured pressure).
    (ref,) = spec["steady_reference"]
    assert ref["target"] == "well1.q_l_lpm" and ref["q_g_slpm"][0] == 1.0 and ref["q_g_slpm"][-1] == 5.0, ref
    assert 1.38 in ref["p_pump_bar"] and ref["p_pump_bar"][0] == 1.3 and ref["p_pump_bar"][-1] == 1.5, ref
    v = np.asarray(ref["values"])
    assert v.shape == (len(ref["p_pump_bar"]), 17)
    # A gas-lift well's liquid rises with the gas at a falling rate, and with the pump pressure.
    assert np.all(np.diff(v, axis=1) > 0) and np.all(np.diff(v, 2, axis=1) < 0) and np.all(np.diff(v, axis=0) > 0)
    # Too few focused ones: all of them, and it says so (holds off, the default: none).
    few = dataclasses.replace(quick, freerun=dataclasses.replace(quick.freerun, min_focus_experiments=40))
    fr = export.read(serve.handle_request(req, parent, few, lambda _: None).blob).spec["provenance"]["free_run"]
    assert fr["well1"]["on"].startswith("all experiments (only") and fr["well1"]["experiments_train"] > 30, fr
    assert fr["well1"]["hold_experiments"] == 0 and "holds" not in fr["well1"], fr


def test_the_steady_reference_is_the_plant_models_and_only_at_one_opening(
    parent: bytes, quick: serve.OnlineConfig
) -> None:
    focus = {"p_pump_bar": [1.3, 1.5], "share": 0.5, "p_pump_now_bar": 1.4}
    d = msgs.DoeRequest.from_json(doe_request(40, focus=focus)["data"]["doe"])
    (ref,) = serve.steady_reference(d, [1])
    # The same numbers as a step held until it settled, from elsewhere, in the same model.
    step = doe.simulate(np.array([[2.5, 2.5, 2.5, 1.4], [3.0, 3.0, 3.0, 1.4]]), list(d.v_o), 400.0, 1.0, False, 0)
    settled = step["well1.q_l_lpm"][step["experiment"] == 1][-1]
    i, j = ref["p_pump_bar"].index(1.4), ref["q_g_slpm"].index(3.0)
    assert abs(ref["values"][i][j] - settled) < 1e-6, (ref["values"][i][j], settled)
    # Along a degradation (no one opening) there is none, and none when switched off; a
    # well retrained later keeps the other wells' references.
    along = msgs.RetrainRequest.from_json(doe_request(40, v_o_end=[0.3, 0.4, 0.6], focus=focus))
    assert "steady_reference" not in export.read(serve.handle_request(along, parent, quick, lambda _: None).blob).spec
    off = dataclasses.replace(quick, steady_reference=False)
    req = msgs.RetrainRequest.from_json(doe_request(40, focus=focus))
    assert "steady_reference" not in export.read(serve.handle_request(req, parent, off, lambda _: None).blob).spec
    with_ref = serve.handle_request(req, parent, quick, lambda _: None).blob
    req3 = msgs.RetrainRequest.from_json(doe_request(40, wells=(3,), version=2, focus=focus))
    spec = export.read(serve.handle_request(req3, with_ref, quick, lambda _: None).blob).spec
    assert [r["target"] for r in spec["steady_reference"]] == ["well1.q_l_lpm", "well3.q_l_lpm"]
    assert spec["steady_reference"][0] == export.read(with_ref).spec["steady_reference"][0]


def test_offline_doe_along_a_degradation_slope(parent: bytes, quick: serve.OnlineConfig) -> None:
    td = serve.doe_data(msgs.DoeRequest.from_json(doe_request(30, v_o_end=[0.3, 0.4, 0.6])["data"]["doe"]), 1.0)
    v1 = np.array([td.columns["well1.v_o"][td.columns["experiment"] == e][0] for e in range(30)])
    assert 0.3 <= v1.min() < 0.33 and 0.42 < v1.max() <= 0.45, (v1.min(), v1.max())
    assert np.all(td.columns["well2.v_o"] == 0.4)
    assert td.detail["v_o_end"] == [0.3, 0.4, 0.6]


def test_offline_doe_with_a_focus_on_the_operating_pump_pressure() -> None:
    focus = {"p_pump_bar": [1.3, 1.5], "share": 0.5}
    d = msgs.DoeRequest.from_json(doe_request(40, v_o_end=[0.3, 0.4, 0.6], focus=focus)["data"]["doe"])
    assert d.focus == msgs.DoeFocus((1.3, 1.5), 0.5)
    assert msgs.DoeRequest.from_json(d.to_json()) == d
    td = serve.doe_data(d, 1.0)
    exp = td.columns["experiment"]
    p = np.array([td.columns["p_pump_bar"][exp == e][50] for e in np.unique(exp)])
    # Half of the experiments in the focus, the rest over the whole range (and some of them
    # well above it); the degradation dimension still spans both halves.
    assert np.sum((p >= 1.29) & (p <= 1.51)) >= 20, p
    assert np.sum(p > 2.0) >= 10, p
    v1 = np.array([td.columns["well1.v_o"][exp == e][0] for e in np.unique(exp)])
    assert v1[:20].min() < 0.33 and v1[:20].max() > 0.42
    assert td.detail["focus"] == focus and "20 of them in [1.3, 1.5] bar" in td.description
    for bad, what in (({"p_pump_bar": [1.5, 1.3], "share": 0.5}, "p_pump_bar"), ({**focus, "share": 2}, "share")):
        with pytest.raises(msgs.MessageError, match=rf"focus\.{what}"):
            msgs.DoeRequest.from_json(doe_request(40, focus=bad)["data"]["doe"])
    with pytest.raises(msgs.MessageError, match=r"focus\.extra"):
        msgs.DoeRequest.from_json(doe_request(40, focus={**focus, "extra": 1})["data"]["doe"])
    # The measured pump pressure is optional (an older twin leaves it out: the band's middle).
    assert d.focus.p_pump_now_bar is None and d.focus.p_pump_at_bar == 1.4
    now = msgs.DoeRequest.from_json(doe_request(40, focus={**focus, "p_pump_now_bar": 1.35})["data"]["doe"])
    assert now.focus.p_pump_at_bar == 1.35 and msgs.DoeRequest.from_json(now.to_json()) == now
    for bad in (-1.0, "x"):
        with pytest.raises(msgs.MessageError, match=r"focus\.p_pump_now_bar"):
            msgs.DoeRequest.from_json(doe_request(40, focus={**focus, "p_pump_now_bar": bad})["data"]["doe"])


def test_process_data_request_retrains_well1_only(parent: bytes, quick: serve.OnlineConfig) -> None:
    raw = json.dumps(process_request(meas_series(2000))).encode()
    req = msgs.RetrainRequest.from_bytes(raw)
    res = serve.handle_request(req, parent, quick, lambda _s: None)
    check_result(res, parent, req.request_id)
    assert res.spec["provenance"]["data_detail"]["samples"] == 2000
    before, after = fresh_mae(parent, "well1.q_l"), fresh_mae(res.blob, "well1.q_l")
    assert after < 0.3 * before, (before, after)


def test_process_data_gaps_split_experiments() -> None:
    s = meas_series(600)
    del s[300:310]  # a gap in seq: two segments
    td = serve.process_data(msgs.RetrainRequest.from_json(process_request(s)).data, 100)
    assert td.detail["segments"] == 2 and td.detail["samples"] == 590
    exp = td.columns["experiment"]
    # Blocks never straddle the gap: 3 blocks of 100 before it, 290 after it in 3 blocks.
    assert exp[299] != exp[300] and len(np.unique(exp)) == 6
    # The inputs' range in the data, recomputed from the samples sent (the optimiser keeps a
    # retrained well's gas near it).
    rng = td.detail["input_range"]
    for w in (1, 2, 3):
        q = [m["wells"][w - 1]["q_g_slpm"] for m in s]
        assert rng[f"well{w}.q_g_slpm"] == [min(q), max(q)] and min(q) < max(q)
    assert rng["p_pump_bar"] == [min(m["p_pump_bar"] for m in s), max(m["p_pump_bar"] for m in s)]


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda r: r.update(extra=1), r"extra: unknown field"),
        (lambda r: r.pop("wells"), r"wells: missing field"),
        (lambda r: r.update(schema_version=2), r"schema_version: 2 is not supported"),
        (lambda r: r.update(wells="1"), r"wells: expected a list"),
        (lambda r: r["data"].update(mode="rsync"), r"data.mode: expected 'offline_doe' or 'process_data'"),
        (lambda r: r["data"]["doe"].update(q_g_slpm=[1.0]), r"data.doe.q_g_slpm: expected 2 numbers"),
        (lambda r: r["data"]["doe"].update(q_g_slpm=[1.0, float("nan")]), r"data.doe.q_g_slpm\[1\]: not finite"),
        (lambda r: r["data"]["doe"].update(seed=-1), r"data.doe.seed: must be >= 0"),
        (lambda r: r["data"]["doe"].update(noise="yes"), r"data.doe.noise: expected true/false"),
        (lambda r: r.update(posterior_version=1.5), r"posterior_version: expected an integer"),
    ],
)
def test_malformed_requests_name_the_field(mutate, match: str) -> None:
    r = doe_request(10)
    mutate(r)
    with pytest.raises(msgs.MessageError, match=match):
        msgs.RetrainRequest.from_bytes(json.dumps(r))


def test_malformed_samples_and_payloads() -> None:
    s = meas_series(200)
    s[5]["wells"][1].pop("q_l_lpm")
    with pytest.raises(msgs.MessageError, match=r"data.samples\[5\].wells\[1\].q_l_lpm: missing field"):
        msgs.RetrainRequest.from_json(process_request(s))
    # A sample from an old plant, holdups among the sensors, is refused with the field named.
    s = meas_series(200)
    s[3]["wells"][0]["m_l_kg"] = 0.9
    with pytest.raises(msgs.MessageError, match=r"data.samples\[3\].wells\[0\].m_l_kg: unknown field"):
        msgs.RetrainRequest.from_json(process_request(s))
    with pytest.raises(msgs.MessageError, match="retrain request: not JSON"):
        msgs.RetrainRequest.from_bytes(b"{nope")
    assert msgs.request_id_of(b'{"request_id": "abc", "wells": 3}') == "abc"
    assert msgs.request_id_of(b"[1, 2]") is None


def test_requests_the_handler_refuses(parent: bytes, quick: serve.OnlineConfig) -> None:
    def run(r: dict) -> None:
        serve.handle_request(msgs.RetrainRequest.from_json(r), parent, quick, lambda _s: None)

    with pytest.raises(ValueError, match=r"wells: well 9 has no network .*well1, well2, well3"):
        run(doe_request(10, wells=[9]))
    r = doe_request(10)
    r["data"]["doe"]["v_o"] = None
    with pytest.raises(ValueError, match=r"data.doe.v_o is null"):
        run(r)
    with pytest.raises(ValueError, match=r"data.doe.v_o: openings must be in \(0, 1\]"):
        run(doe_request(10, v_o=[1.4, 0.4, 0.6]))
    r = process_request(meas_series(200))
    r["data"]["samples"] = None
    r["data"]["recording"] = "run.mcap"
    with pytest.raises(ValueError, match=r"data.samples is null.*'run.mcap'"):
        run(r)
    with pytest.raises(ValueError, match=r"need at least 200"):
        run(process_request(meas_series(200)[:150]))
    with pytest.raises(ValueError, match=r"serving posterior"):
        serve.handle_request(msgs.RetrainRequest.from_json(doe_request(10)), b"\x08" + bytes(7) + b"{}", quick)


def test_config_errors_name_the_field(tmp_path: Path) -> None:
    assert serve.load_config("online").mcmc.n_chains >= 2
    assert serve.load_config("online.toml").name == "online"
    assert serve.load_config("quick").name == "online_quick"
    p = tmp_path / "bad.toml"
    p.write_text("[finetune]\nepoch = 3\n")
    with pytest.raises(ValueError, match=r"bad.toml.finetune: unknown field 'epoch'"):
        serve.load_config(p)
    p.write_text("[mcmc]\nkeep = 10\n")
    with pytest.raises(ValueError, match=r"mcmc.keep: not a setting here"):
        serve.load_config(p)
    p.write_text("[finetune]\nlr = 'fast'\n")
    with pytest.raises(ValueError, match=r"finetune.lr: expected a number"):
        serve.load_config(p)
    p.write_text("[mcmc]\nn_chains = 1\n")
    with pytest.raises(ValueError, match=r"mcmc.n_chains must be >= 2"):
        serve.load_config(p)
    for bad, match in (
        ("hold_share = 1.0", r"freerun.hold_share must be in \(0, 1\), got 1.0"),
        ("hold_step_slpm = 0", r"freerun.hold_step_slpm must be a finite number > 0"),
        ("pool_factor = 0", r"freerun.pool_factor must be >= 1"),
    ):
        p.write_text(f"[freerun]\n{bad}\n")
        with pytest.raises(ValueError, match=match):
            serve.load_config(p)
    for bad in ("0.5", "inf"):
        p.write_text(f"[band]\nmax_noise_over_typical = {bad}\n")
        with pytest.raises(ValueError, match=r"band.max_noise_over_typical must be 0 \(off\) or a finite number >= 1"):
            serve.load_config(p)
    p.write_text("[band]\ncalibration_confidence = 1.0\n")
    with pytest.raises(ValueError, match=r"band.calibration_confidence must be in \[0, 1\), got 1.0"):
        serve.load_config(p)
    with pytest.raises(FileNotFoundError, match=r"online_nope\.toml"):
        serve.load_config("nope")


def test_the_tolerance_level_covers_with_its_confidence_and_shrinks_with_the_rows() -> None:
    """A band calibrated on n rows at :func:`serve.tolerance_level` reaches its level on fresh
    data in about ``confidence`` of the draws; calibrated on the rows' own level, in about half.
    Recomputed here by drawing Gaussian residuals, calibrating a symmetric band on n of them
    and measuring its true coverage exactly (the normal CDF)."""
    from scipy.stats import norm

    rng = np.random.default_rng(5)
    level, conf, trials = 0.8, 0.9, 2000
    for n in (190, 760):
        lv = serve.tolerance_level(level, n, conf)
        assert level < lv < 1
        hits_tol = hits_plain = 0
        for _ in range(trials):
            r = np.sort(np.abs(rng.standard_normal(n)))
            # The smallest half-width that leaves at most floor(n (1 - lv)) rows outside.
            for lvl, counter in ((lv, "tol"), (level, "plain")):
                half = r[int(np.ceil(lvl * n)) - 1]
                covered = 2 * norm.cdf(half) - 1 >= level
                if counter == "tol":
                    hits_tol += covered
                else:
                    hits_plain += covered
        assert abs(hits_tol / trials - conf) < 0.04, (n, hits_tol / trials)
        assert hits_plain / trials < 0.65, (n, hits_plain / trials)
    # The allowance shrinks as the rows grow, and vanishes when asked for none.
    wide, narrow = serve.tolerance_level(level, 190, conf), serve.tolerance_level(level, 760, conf)
    assert wide > narrow > level
    assert serve.tolerance_level(level, 190, 0.0) == level
    # Too few rows for a 99 % level at 90 % confidence: every row inside, never a level of 1
    # (which the calibration cannot reach), and never below the level asked for.
    top = serve.tolerance_level(0.99, 190, conf)
    assert 1 - 1 / 190 < top < 1
    assert serve.tolerance_level(0.999, 20_000, conf) > 0.999
    for n in range(1, 3000, 7):
        assert serve.tolerance_level(0.99, n, conf) < 1, n


@pytest.fixture(scope="module")
def key_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A trainer key pair for this module (the twin's trusted key is ``.pub.pem`` beside it)."""
    d = tmp_path_factory.mktemp("keys")
    signing.generate(d / "trainer.key.pem", d / "trainer.pub.pem")
    return d / "trainer.key.pem"


@pytest.fixture(scope="module")
def signed_model(key_path: Path) -> Path:
    """The shipped model, copied and signed with the trainer's key (what `secure init` does)."""
    out = key_path.parent / "model.safetensors"
    shutil.copyfile(MODEL, out)
    signing.sign_file(out, signing.load_key(key_path))
    return out


def test_the_start_model_needs_a_trusted_signature_or_the_named_opt_out(
    quick: serve.OnlineConfig, key_path: Path, signed_model: Path, tmp_path: Path
) -> None:
    bare = tmp_path / "bare.safetensors"
    shutil.copyfile(MODEL, bare)
    with pytest.raises(ValueError, match=r"bare\.safetensors\.sig.*--unsigned-model"):
        serve.Service("tcp/127.0.0.1:1", "lab", bare, quick, signing_key=key_path)
    # Signed, but by a key the trainer does not trust.
    other = signing.generate(tmp_path / "o.key.pem", tmp_path / "o.pub.pem")
    signing.sign_file(bare, other)
    with pytest.raises(ValueError, match="untrusted key"):
        serve.Service("tcp/127.0.0.1:1", "lab", bare, quick, signing_key=key_path)
    # ... unless that key is named, or the opt-out is.
    svc = serve.Service(
        "tcp/127.0.0.1:1", "lab", bare, quick, signing_key=key_path, trusted_keys=[tmp_path / "o.pub.pem"]
    )
    assert svc._current == bare.read_bytes()
    bare.with_name(bare.name + ".sig").unlink()
    svc = serve.Service("tcp/127.0.0.1:1", "lab", bare, quick, signing_key=key_path, unsigned_model=True)
    assert "UNSIGNED" in svc._current_src
    assert (
        serve.Service("tcp/127.0.0.1:1", "lab", signed_model, quick, signing_key=key_path)._current
        == MODEL.read_bytes()
    )


def test_service_needs_its_signing_key(quick: serve.OnlineConfig, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"signing key .*nope\.pem.*secure -- init"):
        serve.Service("tcp/127.0.0.1:1", "lab", MODEL, quick, signing_key=tmp_path / "nope.pem")


def test_queue_supersedes_and_reports_malformed(quick: serve.OnlineConfig, key_path: Path, signed_model: Path) -> None:
    svc = serve.Service("tcp/127.0.0.1:1", "lab", signed_model, quick, progress=lambda _s: None, signing_key=key_path)

    def sample(obj) -> SimpleNamespace:
        b = obj if isinstance(obj, bytes) else json.dumps(obj).encode()
        return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: b))

    svc._on_retrain(sample(doe_request(10, rid="a")))
    svc._on_retrain(sample(doe_request(10, wells=[2], rid="b")))
    svc._on_retrain(sample(doe_request(10, rid="c")))
    svc._on_retrain(sample(b'{"request_id": "d", "schema_version": 1}'))
    jobs = {j.request_id: j for j in svc._queue}
    assert [j.request_id for j in svc._queue] == ["a", "b", "c", "d"]
    assert "superseded by request c" in jobs["a"].error
    assert jobs["b"].error is None and jobs["c"].error is None
    assert "malformed retrain request" in jobs["d"].error and jobs["d"].request is None


# ---------------------------------------------------------------------------------------
# Over the bus: a Python peer plays the hub and the twin.

zenoh = require("zenoh")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeTwin:
    """Hub (listening peer) with the twin's posterior queryable and a trainer/status listener."""

    def __init__(self, site: str, reject_first: bool = False) -> None:
        self.port = _free_port()
        self.site = site
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.statuses: queue.Queue[msgs.TrainerStatus] = queue.Queue()
        self.pushes: list[bytes] = []
        self.reject_first = reject_first
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        self.session = zenoh.open(conf)
        self._q = self.session.declare_queryable(f"gaslift/{site}/twin/posterior", self._on_push)
        self._s = self.session.declare_subscriber(
            f"gaslift/{site}/trainer/status",
            lambda s: self.statuses.put(msgs.TrainerStatus.from_bytes(s.payload.to_bytes())),
        )

    def _on_push(self, query) -> None:
        blob = query.payload.to_bytes()
        self.pushes.append(blob)
        try:
            # As the twin does: the attachment must be an ed25519 signature of the bytes.
            if query.attachment is None:
                raise ValueError("unsigned posterior")
            doc = json.loads(query.attachment.to_bytes())
            Ed25519PublicKey.from_public_bytes(bytes.fromhex(doc["public_key"])).verify(
                bytes.fromhex(doc["signature"]), blob
            )
            v = json.loads(native.Posterior.from_bytes(blob).spec_json)["version"]
            if self.reject_first and len(self.pushes) == 1:
                raise ValueError("smoke prediction failed (test)")
            out = {"status": "accepted", "version": v}
        except (ValueError, native.NativeError, InvalidSignature) as e:
            out = {"status": "rejected", "reason": str(e) or type(e).__name__}
        query.reply(query.key_expr, json.dumps({"schema_version": 1, "outcome": out}))

    def put(self, rel: str, payload: bytes, attachment: bytes | None = None) -> None:
        self.session.put(f"gaslift/{self.site}/{rel}", payload, attachment=attachment)

    def wait(self, state: str, timeout: float = 120.0, request_id: str | None = None) -> msgs.TrainerStatus:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                st = self.statuses.get(timeout=0.5)
            except queue.Empty:
                continue
            if st.state == state and (request_id is None or st.request_id == request_id):
                return st
        pytest.fail(f"no '{state}' trainer status for {request_id} within {timeout} s")

    def close(self) -> None:
        self._q.undeclare()
        self._s.undeclare()
        self.session.close()


def test_service_over_zenoh_reports_rejection_and_pushes(
    quick: serve.OnlineConfig, parent: bytes, key_path: Path, signed_model: Path, tmp_path: Path
) -> None:
    site = f"svc{os.getpid()}"
    twin = FakeTwin(site, reject_first=True)
    lines: list[str] = []
    svc = serve.Service(twin.endpoint, site, signed_model, quick, progress=lines.append, signing_key=key_path)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    try:
        ready = twin.wait("ready", 60)
        assert ready.trainer_id == f"trainer-{os.getpid()}" and ready.request_id is None
        hdr = json.loads(parent[8 : 8 + int.from_bytes(parent[:8], "little")])
        tensors = st_load(parent)
        from safetensors.numpy import save

        def relabelled(v: int) -> bytes:
            spec = json.loads(hdr["__metadata__"]["spec"])
            spec["version"] = v
            return save(tensors, metadata={**hdr["__metadata__"], "spec": json.dumps(spec)})

        # Announcements that must never become a parent (issue #28): unsigned, signed by a key
        # the trainer does not trust, and a trusted signature over other bytes.
        key = signing.load_key(key_path)
        foreign = signing.generate(tmp_path / "f.key.pem", tmp_path / "f.pub.pem")
        twin.put("twin/posterior", relabelled(7))
        twin.put("twin/posterior", relabelled(8), signing.sign(relabelled(8), foreign))
        v3 = relabelled(3)  # one serialisation: safetensors' header order is not deterministic
        twin.put("twin/posterior", relabelled(9), signing.sign(v3, key))
        refused = [twin.wait("failed", 30) for _ in range(3)]
        assert all(r.request_id is None and "refused the posterior announced" in r.detail for r in refused)
        reasons = " | ".join(r.detail for r in refused)
        assert "unsigned" in reasons and "untrusted key" in reasons and "bad signature" in reasons, reasons
        assert svc._current == MODEL.read_bytes()
        # The twin announces what it serves, signed (here the same file, relabelled as version 3).
        twin.put("twin/posterior", v3, signing.sign(v3, key))
        twin.put("twin/retrain", b'{"request_id": "bad/1", "wells": [1]}')
        failed = twin.wait("failed", 30, "bad/1")
        assert "malformed retrain request" in failed.detail and "missing field" in failed.detail
        twin.put("twin/retrain", json.dumps(doe_request(20, rid="r/1", version=3)).encode())
        twin.wait("accepted", 30, "r/1")
        failed = twin.wait("failed", 120, "r/1")
        assert "smoke prediction failed (test)" in failed.detail
        twin.put("twin/retrain", json.dumps(doe_request(20, rid="r/2", version=3)).encode())
        pushed = twin.wait("pushed", 120, "r/2")
        assert pushed.version == 4 and pushed.wall_s is not None and pushed.wall_s > 0
        assert twin.wait("ready", 10).state == "ready"  # serving again
        spec = json.loads(native.Posterior.from_bytes(twin.pushes[-1]).spec_json)
        assert spec["version"] == 4 and spec["provenance"]["parent_version"] == 3
        assert any("v3 from the twin" in s for s in lines)
    finally:
        svc.stop()
        th.join(timeout=30)
        twin.close()
    assert not th.is_alive()


def _python_env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


def test_cli_serve_exits_cleanly_on_sigterm(tmp_path: Path, key_path: Path) -> None:
    site = f"sig{os.getpid()}"
    twin = FakeTwin(site)
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "offline_train", "serve"),
            *(
                "--connect",
                twin.endpoint,
                "--site",
                site,
                "--model",
                str(MODEL),
                "--unsigned-model",
                "--config",
                "quick",
            ),
            *("--signing-key", str(key_path)),
        ],
        cwd=tmp_path,
        env=_python_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        twin.wait("ready", 120)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        twin.close()
    assert proc.returncode == 0, out.decode()
    assert b"shutting down" in out


@SLOW
@pytest.mark.parametrize("mode", ["offline_doe", "process_data"])
def test_turnaround_under_60_s(mode: str, tmp_path: Path, key_path: Path) -> None:
    """The service's target: request to push under 60 s (300 x 100 s DoE, or 5000 samples)."""
    site = f"ta{os.getpid()}"
    twin = FakeTwin(site)
    cfg = serve.load_config("online")
    svc = serve.Service(
        twin.endpoint, site, MODEL, cfg, once=True, workdir=tmp_path, signing_key=key_path, unsigned_model=True
    )
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    try:
        twin.wait("ready", 60)
        req = doe_request(300, rid="ta/1") if mode == "offline_doe" else process_request(meas_series(5000), "ta/1")
        t0 = time.perf_counter()
        twin.put("twin/retrain", json.dumps(req).encode())
        pushed = twin.wait("pushed", 180, "ta/1")
        wall = time.perf_counter() - t0
    finally:
        svc.stop()
        th.join(timeout=30)
        twin.close()
    stages = json.loads((tmp_path / "posterior_v2.json").read_text())["wall_s"]
    print(f"\n{mode}: request to pushed status {wall:.1f} s (service: {pushed.wall_s:.1f} s); stages {stages}")
    assert wall < 60.0


def test_noise_std_is_recalibrated_at_a_level_the_validation_rows_can_estimate() -> None:
    levels = {"0.99": 1.9, "0.995": 2.1, "0.999": 2.6}
    # Enough rows: the target itself.
    assert serve.calibration_level(0.999, 2.6, levels, 60_000) == (0.999, 2.6)
    # 2000 rows leave two exceedances at 99.9 %: the highest level with MIN_EXCEEDANCES (20).
    assert serve.MIN_EXCEEDANCES == 20
    assert serve.calibration_level(0.999, 2.6, levels, 2000) == (0.99, 1.9)
    assert serve.calibration_level(0.999, 2.6, levels, 4000) == (0.995, 2.1)
    assert serve.calibration_level(0.999, 2.6, levels, 3999) == (0.99, 1.9)
    # No recorded level usable: the level the rows can estimate, noise_k scaled by the
    # Gaussian tail ratio (recomputed here from the normal quantiles).
    from scipy.stats import norm

    for lv_map, n in (({}, 1000), (levels, 100), ({}, 196)):
        level, k = serve.calibration_level(0.999, 2.6, lv_map, n)
        assert level == pytest.approx(1 - 20 / n)
        assert k == pytest.approx(2.6 * norm.ppf((1 + level) / 2) / norm.ppf(0.9995))
    # Fewer rows than two estimable exceedances' worth: the target (nothing to extrapolate from).
    assert serve.calibration_level(0.999, 2.6, {}, 30) == (0.999, 2.6)


def test_a_band_far_wider_than_its_data_is_refused_and_the_focus_calibrates_where_the_plant_runs(
    parent: bytes, quick: serve.OnlineConfig
) -> None:
    # Issue #31: a few experiments of a design whose one-step error is many times the rest's
    # set the band's one width for everywhere. One validation experiment's riser pressure is
    # given 20 times the sensor noise; calibrated on every validation experiment the band is
    # refused, on the others (as on a focused design's) it is the sensor noise's again.
    p = export.read(parent)
    i = [n.name for n in p.nets].index("well1.p_rh")
    spec, theta = p.nets[i], p.thetas[i].astype(np.float64)
    # 11 clean validation experiments of 200 s: enough rows for a 99 % level (20 outside).
    data = doe.simulate(doe.lhs_design(60, [1.0, 5.0], [1.3, 4.0], 11), [0.8, 0.4, 0.6], 200.0, 1.0, True, 11)
    exp = data["experiment"]
    train_ids, val_ids = serve.split_train_val(exp, 0.2, 0)
    bad = int(val_ids[0])
    rng = np.random.default_rng(5)
    data["well1.p_rh_bar"] = data["well1.p_rh_bar"] + np.where(exp == bad, rng.normal(0, 0.04, len(exp)), 0.0)
    ft = serve.finetune_net(spec, theta, data, train_ids, val_ids, quick, 1)
    band_spec = bandmod.BandSpec(**{k: p.spec["band"][k] for k in ("kind", "lower_q", "upper_q", "noise_k")})
    levels = (p.spec.get("provenance") or {}).get("band", {}).get("levels") or {}
    with pytest.raises(serve.BandRefused, match=r"well1\.p_rh: band refused, noise_std .* times the typical") as e:
        serve.sample_net(spec, ft, band_spec, 0.995, quick, 2, levels)
    assert f"{bad} (" in str(e.value), "the worst experiment is named"
    clean = np.setdiff1d(val_ids, [bad])
    r = serve.sample_net(spec, ft, band_spec, 0.995, quick, 2, levels, calibrate_on=clean)
    assert r.info["calibrated_on"] == f"the {len(clean)} focused validation experiments"
    assert r.info["noise_over_typical"] <= quick.band.max_noise_over_typical
    # The sensor's 2 mbar again, not the corrupted experiment's 40.
    assert r.noise_std < 0.006, r.noise_std
    assert r.info["val_coverage_calibrated_on"] >= 0.98
    # The check off: the wide band passes, as it did before the check.
    off = dataclasses.replace(quick, band=dataclasses.replace(quick.band, max_noise_over_typical=0.0))
    wide = serve.sample_net(spec, ft, band_spec, 0.995, off, 2, levels)
    assert wide.noise_std > 4 * r.noise_std, (wide.noise_std, r.noise_std)
    assert wide.info["noise_over_typical"] > quick.band.max_noise_over_typical
