"""Calibration: it recovers known parameters from a record of a plant whose parameters are not
the published ones, its intervals cover them, it scores held-out records, and bad input names
the file and field. The record is simulated with sensor noise by the same physics (plant_sim)
and written in the data source's table format with a tag map, as a user's historian export.
The shipped rig fit is checked against the rig's records themselves: its scores and its
parameters are recomputed, not read back."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import ROOT, rig_record
from offline_train import _native, calibrate, rig

TAGS = """schema_version = 1
[table]
time_column = "time_s"
dt_s = 1.0
p_atm_bar = 1.01325
[signals]
p_pump_bar = { column = "PI-104", unit = "bar_g" }
"well1.q_g_slpm" = { column = "FIC-104", unit = "sl_min" }
"well2.q_g_slpm" = { column = "FIC-105", unit = "sl_min" }
"well3.q_g_slpm" = { column = "FIC-106", unit = "sl_min" }
"well1.q_l_lpm" = { column = "FI-101", unit = "l_min" }
"well2.q_l_lpm" = { column = "FI-102", unit = "l_min" }
"well3.q_l_lpm" = { column = "FI-103", unit = "l_min" }
"well1.p_rh_bar" = { column = "PI-101", unit = "mbar_g" }
"well2.p_rh_bar" = { column = "PI-102", unit = "mbar_g" }
"well3.p_rh_bar" = { column = "PI-103", unit = "mbar_g" }
"""

TRUE_V = np.array([0.72, 0.45, 0.55])
TOP_FACTOR = np.array([1.15, 0.9, 1.05])


def _true_physics() -> str:
    theta = calibrate.nominal_theta_top() * TOP_FACTOR
    return calibrate.physics_text(list(TRUE_V), list(theta), [0.2, 0.21, 0.19], [2.1, 1.9, 1.7], "truth of the test")


def _record(path: Path, seed: int, n: int = 300) -> Path:
    rng = np.random.default_rng(seed)
    # Gas-lift moves every 60 s inside the rig's range, pump pressure about the rig's.
    steps = rng.uniform(1.5, 4.0, size=(n // 60 + 1, 3))
    q_g = np.repeat(steps, 60, axis=0)[:n]
    p_pump = 1.299 + 0.01 * np.sin(np.arange(n) / 40.0)
    out = _native.simulate_inputs(q_g, p_pump, np.tile(TRUE_V, (n, 1)), 1.0, _true_physics())
    cols = {"time_s": np.arange(n, dtype=np.float64), "PI-104": p_pump - 1.01325}
    for i in range(3):
        cols[f"FIC-10{4 + i}"] = q_g[:, i]
        cols[f"FI-10{1 + i}"] = out[f"well{i + 1}.q_l_lpm"] + rng.normal(0, 0.2, n)
        cols[f"PI-10{1 + i}"] = (out[f"well{i + 1}.p_rh_bar"] - 1.01325) * 1e3 + rng.normal(0, 2.0, n)
    pq.write_table(pa.table(cols), path)
    path.with_suffix(".tags.toml").write_text(TAGS)
    return path


def test_calibration_recovers_a_plant_that_is_not_the_published_one(tmp_path: Path) -> None:
    fit = [_record(tmp_path / f"r{k}.parquet", k) for k in range(3)]
    held = _record(tmp_path / "held.parquet", 99)
    out = tmp_path / "physics.toml"
    report = calibrate.run(fit, [held], out, (0.0, 300.0), tmp_path / "report")
    v, ci = np.array(report["reference_v_o"]), np.array(report["reference_v_o_ci95"])
    theta, theta_ci = np.array(report["theta_top_m2"]), np.array(report["theta_top_m2_ci95"])
    true_theta = calibrate.nominal_theta_top() * TOP_FACTOR
    assert (np.abs(v - TRUE_V) <= np.maximum(ci, 1e-3) * 1.5).all(), (v, ci)
    assert (np.abs(theta - true_theta) <= np.maximum(theta_ci, 1e-7) * 1.5).all(), (theta, theta_ci)
    # The intervals are informative: far narrower than the move from the published values.
    assert (ci < 0.02).all() and (theta_ci < 0.03 * true_theta).all()
    # Held out: the fitted model explains the record to the noise; the published one does not.
    h = report["records"]["held"]
    assert h["role"] == "held_out"
    for i in range(3):
        assert h["q_l_rmse_lpm_calibrated"][i] < 1.2 * 0.2
        assert h["q_l_rmse_lpm_nominal"][i] > 2 * h["q_l_rmse_lpm_calibrated"][i] or i == 1
    # The file is a physics file plant_sim accepts, with its fit and residual.
    text = out.read_text()
    parsed = tomllib.loads(_native.normalize_physics(text))
    assert parsed["reference_v_o"] == pytest.approx(v.tolist())
    assert parsed["fit"]["held_out"] == ["held.parquet"]
    assert len(parsed["model_residual"]["q_l_lpm"]) == 3
    assert (tmp_path / "report" / "calibration.png").stat().st_size > 10_000


def test_bad_input_names_the_file_and_field(tmp_path: Path) -> None:
    rec = _record(tmp_path / "a.parquet", 1, n=120)
    with pytest.raises(ValueError, match="both fitted on and held out"):
        calibrate.run([rec], [rec], tmp_path / "x.toml")
    rec.with_suffix(".tags.toml").write_text(TAGS.replace('"well3.p_rh_bar"', '"wellX.p_rh_bar"'))
    with pytest.raises(ValueError, match=r"a\.tags\.toml.*well3\.p_rh_bar"):
        calibrate.read_record(rec)
    rec.with_suffix(".tags.toml").write_text(TAGS.replace('"PI-103"', '"PI-199"'))
    with pytest.raises(ValueError, match=r"no column 'PI-199'"):
        calibrate.read_record(rec)
    rec.with_suffix(".tags.toml").write_text(TAGS)
    with pytest.raises(ValueError, match="window"):
        calibrate.run([rec], [], tmp_path / "x.toml", (500.0, 600.0))
    with pytest.raises(_native.NativeError, match=r"reference_v_o\[1\]"):
        _native.normalize_physics("schema_version = 1\nreference_v_o = [0.8, 1.5, 0.6]\n")


SHIPPED = ROOT / "models" / "physics" / "rig_calibrated.toml"


@pytest.fixture(scope="module")
def shipped() -> tuple[str, dict]:
    text = SHIPPED.read_text()
    return text, tomllib.loads(_native.normalize_physics(text))


@pytest.fixture(scope="module")
def rig_records(shipped: tuple[str, dict], tmp_path_factory: pytest.TempPathFactory) -> dict[str, calibrate.Record]:
    """The records the shipped file names, converted as `import-rig` does (about 1 s)."""
    fit = shipped[1]["fit"]
    out = tmp_path_factory.mktemp("rig")
    recs = {}
    for table in fit["fitted_on"] + fit["held_out"]:
        name = Path(table).stem
        parquet, _ = rig.import_rig(rig_record(name), out / table)
        recs[name] = calibrate.read_record(parquet)
    return recs


def test_shipped_calibrated_file_is_valid_and_held_out_is_stated(shipped: tuple[str, dict]) -> None:
    fit = shipped[1]["fit"]
    assert fit["held_out"] and fit["fitted_on"]
    assert set(fit["held_out"]).isdisjoint(fit["fitted_on"])
    # Its provenance names every record it read and the seconds of each.
    for table in fit["fitted_on"] + fit["held_out"]:
        s = fit["seen"][Path(table).stem]
        assert s["file"] == table
        assert s["role"] == ("held_out" if table in fit["held_out"] else "fitted")
        assert fit["window_s"][0] <= s["window_s"][0] < s["window_s"][1] <= fit["window_s"][1] + 1.0


def test_shipped_calibrated_scores_recompute_from_the_records(
    shipped: tuple[str, dict], rig_records: dict[str, calibrate.Record]
) -> None:
    """The held-out target recomputed from the records with the shipped parameters, and the
    scores the file stores equal to the recomputed ones (a stale file fails). The window is the
    file's own (240 s per record): six records, two model runs each, well under a second."""
    text, parsed = shipped
    fit = parsed["fit"]
    window_s = tuple(fit["window_s"])
    v_ref = np.array(parsed["reference_v_o"])
    noise = parsed["sensor_noise"]
    nominal = calibrate.nominal_physics(noise["q_l_lpm"], noise["p_rh_mbar"])
    held = {Path(t).stem for t in fit["held_out"]}
    scores = {
        name: calibrate.score(
            rec, window_s, v_ref, text, nominal, "held_out" if name in held else "fitted", whole_record=False
        )
        for name, rec in rig_records.items()
    }
    for name in held:
        s = scores[name]
        for i in range(3):
            # The target of issue 13: held-out Q_l RMSE at most 2x the sensor noise.
            assert s["q_l_rmse_lpm_calibrated"][i] <= 2 * s["q_l_noise_lpm"][i], (name, i, s)
    for name, s in scores.items():
        stored = fit["scores"][name]
        assert stored["role"] == s["role"]
        assert stored["window_s"] == pytest.approx(s["window_s"])
        for key, value in s.items():
            if key not in ("role", "window_s"):
                assert stored[key] == pytest.approx(value, rel=1e-6), (name, key)
    # The file's noise and residual are the fitted records' (calibrate.fit, calibrate.run).
    fitted = [scores[Path(t).stem] for t in fit["fitted_on"]]
    for i in range(3):
        assert noise["q_l_lpm"][i] == pytest.approx(np.median([s["q_l_noise_lpm"][i] for s in fitted]), rel=1e-6)
        assert noise["p_rh_mbar"][i] == pytest.approx(np.median([s["p_rh_noise_mbar"][i] for s in fitted]), rel=1e-6)
        res = parsed["model_residual"]
        assert res["q_l_lpm"][i] == pytest.approx(calibrate._rms([s["q_l_rmse_lpm_calibrated"][i] for s in fitted]))
        assert res["p_rh_mbar"][i] == pytest.approx(calibrate._rms([s["p_rh_rmse_mbar_calibrated"][i] for s in fitted]))


def test_shipped_calibrated_parameters_refit_from_the_records(
    shipped: tuple[str, dict], rig_records: dict[str, calibrate.Record]
) -> None:
    """The fit itself rerun on the fitted records' windows (about 30 model runs, seconds) lands
    on the shipped parameters, well inside their intervals."""
    parsed = shipped[1]
    fit = parsed["fit"]
    segs = [
        calibrate.segment(r, calibrate.window(r, *fit["window_s"]))
        for r in (rig_records[Path(t).stem] for t in fit["fitted_on"])
    ]
    f = calibrate.fit(segs)
    theta = np.array([w["theta_top_m2"] for w in parsed["plant"]["wells"]])
    assert (np.abs(f.v_ref - parsed["reference_v_o"]) <= 0.1 * np.array(fit["reference_v_o_ci95"])).all()
    assert (np.abs(f.theta_top - theta) <= 0.1 * np.array(fit["theta_top_m2_ci95"])).all()
    assert f.reduced_chi2 == pytest.approx(fit["reduced_chi2"], rel=1e-3)
