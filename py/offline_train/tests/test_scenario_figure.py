"""scenario-figure on a small synthetic run folder, and its errors on bad input files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from offline_train.cli import main
from offline_train.scenario_figure import TARGET_COLUMNS, scenario_figure

TARGETS = [f"well{i}.{t}" for i in (1, 2, 3) for t in ("q_l_lpm", "p_rh_bar")]


def write_run(run: Path, n: int = 600, well: int | None = 2, fault_t: float | None = 200.0) -> Path:
    """A run the way the scenario runner writes it: a valve closes at the fault, the twin
    drifts, retrains and swaps; the first samples have no prediction yet (empty cells)."""
    run.mkdir(parents=True, exist_ok=True)
    t = np.arange(n, dtype=float)
    w = well or 1
    head = ["seq", "t_s", "posterior_version", "p_pump_bar"]
    head += [c for i in (1, 2, 3) for c in (f"well{i}_q_g_slpm", f"truth_well{i}_v_o")]
    head += [f"{tg.replace('.', '_')}_{c}" for tg in TARGETS for c in TARGET_COLUMNS]
    lines = [",".join(head)]
    rng = np.random.default_rng(0)
    for k in t.astype(int):
        fault = fault_t is not None and k >= fault_t
        row = [str(k), f"{k:.1f}", "" if k < 5 else ("2" if k > 450 else "1"), "1.5"]
        for i in (1, 2, 3):
            v = 0.4 if (i == w and fault) else 0.8
            row += ["2.5", f"{v}"]
        for tg in TARGETS:
            base = 7.5 if "q_l" in tg else 1.02
            meas = base * (1.2 if (fault and tg.startswith(f"well{w}.")) else 1.0) * (1 + 0.01 * rng.normal())
            mean = base * (1.2 if (k > 450 and tg.startswith(f"well{w}.")) else 1.0)
            if k < 5:
                row += [f"{meas:e}", "", "", "", "", "", ""]
            else:
                z = min(100, max(0, k - 220)) if fault and k < 450 else 0
                row += [f"{meas:e}", f"{mean:e}", f"{mean * 0.97:e}", f"{mean * 1.03:e}", f"{base:e}", str(z), "20"]
        lines.append(",".join(row))
    (run / "trace.csv").write_text("\n".join(lines) + "\n")
    events = [
        {"seq": 240, "t_s": 240.0, "kind": "drift", "text": "drift: well2.q_l_lpm"},
        {"seq": 250, "t_s": 250.0, "kind": "source_identified", "text": "well2.v_o = 0.41", "well": 2},
        {"seq": 251, "t_s": 251.0, "kind": "retrain_requested", "text": "retrain r/1", "request_id": "r/1"},
        {"seq": 451, "t_s": 451.0, "kind": "swapped", "text": "posterior v2", "value": 2.0, "wall_s": 20.0},
        {"seq": 452, "t_s": 452.0, "kind": "transition", "text": "training -> refractory"},
    ]
    (run / "events.json").write_text(json.dumps({"schema_version": 1, "events": events}))
    (run / "scorecard.json").write_text(
        json.dumps({"schema_version": 1, "scenario": "valve_step", "well": well, "fault_t_s": fault_t, "samples": n})
    )
    return run


def _is_png(p: Path) -> bool:
    return p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_writes_a_png(tmp_path: Path) -> None:
    run = write_run(tmp_path / "run")
    out = scenario_figure(run)
    assert out == run / "scenario.png" and _is_png(out)
    assert 30_000 < out.stat().st_size < 2_000_000


def test_no_fault_run_plots_well1_and_cli_works(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = write_run(tmp_path / "run", well=None, fault_t=None)
    assert main(["scenario-figure", "--run", str(run)]) == 0
    assert "scenario.png" in capsys.readouterr().out and _is_png(run / "scenario.png")


def test_long_runs_use_hours(tmp_path: Path) -> None:
    run = write_run(tmp_path / "run", n=200)
    lines = (run / "trace.csv").read_text().splitlines()
    # Stretch the time column to 10 h (the figure switches its axis to hours).
    head = lines[0].split(",")
    ti = head.index("t_s")
    out = [lines[0]]
    for k, line in enumerate(lines[1:]):
        cells = line.split(",")
        cells[ti] = str(k * 180.0)
        out.append(",".join(cells))
    (run / "trace.csv").write_text("\n".join(out) + "\n")
    assert _is_png(scenario_figure(run, tmp_path / "long.png"))


def test_errors_name_the_file_and_the_column(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = write_run(tmp_path / "run", n=50)
    csv = run / "trace.csv"
    good = csv.read_text()

    csv.write_text(good.replace("well2_p_rh_bar_upper", "well2_p_rh_bar_top"))
    with pytest.raises(ValueError, match=r"trace\.csv: missing column 'well2_p_rh_bar_upper'"):
        scenario_figure(run)

    lines = good.splitlines()
    head = lines[0].split(",")
    cells = lines[3].split(",")
    cells[head.index("well2_q_l_lpm_mean")] = "abc"
    csv.write_text("\n".join([lines[0], lines[1], lines[2], ",".join(cells), *lines[4:]]) + "\n")
    with pytest.raises(ValueError, match=r"trace\.csv: line 4, column 'well2_q_l_lpm_mean': not a number: 'abc'"):
        scenario_figure(run)
    # The CLI prints the same and exits with 2.
    assert main(["scenario-figure", "--run", str(run)]) == 2
    assert "well2_q_l_lpm_mean" in capsys.readouterr().err
    csv.write_text(good)

    (run / "events.json").write_text(json.dumps({"schema_version": 1, "events": [{"kind": "drift", "t_s": "x"}]}))
    with pytest.raises(ValueError, match=r"events\.json: field 'events\[0\]\.t_s': expected a number"):
        scenario_figure(run)
    (run / "events.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"events\.json: not JSON"):
        scenario_figure(run)
    (run / "events.json").write_text(json.dumps({"schema_version": 1, "events": []}))

    card = json.loads((run / "scorecard.json").read_text())
    del card["fault_t_s"]
    (run / "scorecard.json").write_text(json.dumps(card))
    with pytest.raises(ValueError, match=r"scorecard\.json: missing field 'fault_t_s'"):
        scenario_figure(run)
    (run / "scorecard.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"scorecard\.json: missing"):
        scenario_figure(run)
    with pytest.raises(FileNotFoundError, match=r"no such run folder"):
        scenario_figure(tmp_path / "nope")
    write_run(run, n=50)
    csv.unlink()
    with pytest.raises(FileNotFoundError, match=r"trace\.csv: missing"):
        scenario_figure(run)
