"""scripts/check_ground_truth.py: the tree passes, and a read of the ground truth on a
sensor-only path is caught (in Rust and in Python), while comments and strings are not."""

from __future__ import annotations

import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location(
    "check_ground_truth", ROOT / "scripts" / "check_ground_truth.py"
)
check = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check)  # type: ignore[union-attr]


def test_the_tree_reads_no_ground_truth_on_sensor_only_paths() -> None:
    assert check.violations() == []
    # The list covers the twin, its cognition, the two pure crates and the trainer.
    listed = {
        str(p.relative_to(ROOT))
        for p in check.files(check.RUST, ".rs") + check.files(check.PYTHON, ".py")
    }
    assert "src/twin_daemon.rs" in listed
    assert "crates/cognitive/src/identify.rs" in listed
    assert "py/offline_train/python/offline_train/serve.py" in listed


def test_a_read_is_caught_and_comments_are_not() -> None:
    rust = 'let v = meas.truth.as_ref().map(|t| t.wells[0].v_o); // ground truth\n/* truth */ let s = "truth";\n'
    code = check.rust_code(rust)
    hits = [line for line in code.splitlines() if check.FORBIDDEN.search(line)]
    assert len(hits) == 1 and "meas.truth" in hits[0]
    assert not check.FORBIDDEN.search(
        check.rust_code('// the truth part\nlet s = "truth";\n')
    )
    py = '"""Reads no truth."""\nx = 1  # truth\nv = m.truth.wells[0].v_o\n'
    code = check.python_code(py)
    assert [line for line in code.splitlines() if check.FORBIDDEN.search(line)] == [
        "v = m . truth . wells [ 0 ] . v_o"
    ]
