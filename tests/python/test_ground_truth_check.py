"""scripts/check_ground_truth.py: the shipped tree passes; a read of the ground truth in any
file on the loop's paths fails it, in Rust and in Python, as code, as a string key or in a
comment; the allowances and exceptions are exactly as narrow as they say."""

from __future__ import annotations

import importlib.util
import pathlib
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location(
    "check_ground_truth", ROOT / "scripts" / "check_ground_truth.py"
)
check = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check)  # type: ignore[union-attr]

PKG = "py/offline_train/python/offline_train"


def test_the_shipped_tree_passes() -> None:
    assert check.errors() == []


def test_every_file_on_the_paths_is_scanned() -> None:
    scanned = {p.relative_to(ROOT).as_posix() for p in check.files()}
    # The whole trainer package, the extension, the binaries, every crate.
    on_paths = (
        [p for p in (ROOT / PKG).glob("*.py")]
        + list((ROOT / "py/offline_train/src").glob("*.rs"))
        + list((ROOT / "src").glob("*.rs"))
        + list((ROOT / "src").glob("*/*.rs"))
        + list((ROOT / "src").glob("*/*/*.rs"))
        + list((ROOT / "crates").glob("*/src/*.rs"))
    )
    missing = {p.relative_to(ROOT).as_posix() for p in on_paths} - scanned
    assert missing == set()
    for f in [
        "doe.py",
        "narx.py",
        "pipeline.py",
        "msgs.py",
        "config.py",
        "cli.py",
        "export.py",
        "serve.py",
    ]:
        assert f"{PKG}/{f}" in scanned
    for f in [
        "py/offline_train/src/lib.rs",
        "src/bin/twin.rs",
        "src/twin/daemon.rs",
        "src/optimize/daemon.rs",
        "crates/ensemble_alloc/src/lib.rs",
    ]:
        assert f in scanned
    # What is allowed is few files, none of them on the twin's, the optimiser's or the
    # trainer's own code.
    allowed = {f for f in scanned if check.allowed(f)}
    for f in [
        "src/twin/daemon.rs",
        "src/twin/cognition.rs",
        "src/optimize/daemon.rs",
        "src/optimize/seen.rs",
        "crates/ensemble_alloc/src/lib.rs",
        f"{PKG}/serve.py",
    ]:
        assert f not in allowed


@pytest.fixture
def tree(tmp_path: pathlib.Path) -> pathlib.Path:
    """A copy of the scanned part of the shipped tree (and of what ALLOWED names)."""
    for d in ["src", "py/offline_train/src", PKG] + [
        p.relative_to(ROOT).as_posix() for p in ROOT.glob("crates/*/src")
    ]:
        shutil.copytree(
            ROOT / d, tmp_path / d, ignore=shutil.ignore_patterns("__pycache__")
        )
    assert check.errors(tmp_path) == []
    return tmp_path


def append(tree: pathlib.Path, rel: str, text: str) -> None:
    with open(tree / rel, "a", encoding="utf-8") as f:
        f.write(text)


@pytest.mark.parametrize(
    ("rel", "line"),
    [
        (f"{PKG}/serve.py", 'v_o = [w["v_o"] for w in msg["truth"]["wells"]]'),
        (f"{PKG}/serve.py", "v_o = [w.v_o for w in meas.truth]"),
        (f"{PKG}/doe.py", 'x = getattr(m, "truth")'),
        (f"{PKG}/pipeline.py", "# the holdups: read from the truth part"),
        ("src/twin/daemon.rs", "let v = meas.truth.as_ref().map(|t| t.wells[0].v_o);"),
        ("crates/ensemble_alloc/src/lib.rs", "fn f(t: &bus::msg::GroundTruth) {}"),
        ("src/bin/optimize.rs", 'let v: serde_json::Value = raw["truth"].clone();'),
        ("crates/cognitive/src/identify.rs", 'let m = row.value("well1.m_l_kg");'),
        ("crates/twin_core/src/band.rs", "// reads the plant's ground truth"),
        ("py/offline_train/src/lib.rs", 'let c = ds.column("well2_m_g_kg");'),
    ],
)
def test_a_read_on_the_paths_fails(tree: pathlib.Path, rel: str, line: str) -> None:
    append(tree, rel, f"\n{line}\n")
    errs = check.errors(tree)
    assert len(errs) == 1 and errs[0].startswith(f"{rel}:") and line in errs[0], errs


def test_a_new_file_on_the_paths_is_scanned(tree: pathlib.Path) -> None:
    (tree / PKG / "oracle.py").write_text('def f(msg):\n    return msg["truth"]\n')
    errs = check.errors(tree)
    assert len(errs) == 1 and errs[0].startswith(f"{PKG}/oracle.py:2:"), errs


def test_exceptions_and_allowances_are_narrow(tree: pathlib.Path) -> None:
    # An allowed file may read the truth.
    append(tree, "src/scoring/scenario_report.rs", "\nlet v = meas.truth.as_ref();\n")
    assert check.errors(tree) == []
    # An excepted line is excepted in its own file only, and only as written.
    excepted = "# never read (scripts/check_ground_truth.py)."
    append(tree, f"{PKG}/serve.py", f"\n{excepted}\n")
    assert check.errors(tree) == []
    append(tree, f"{PKG}/train.py", f"\n{excepted}\n")
    append(
        tree,
        f"{PKG}/serve.py",
        "\n# never read (scripts/check_ground_truth.py), but msg.truth is\n",
    )
    errs = check.errors(tree)
    assert (
        len(errs) == 2
        and errs[0].startswith(f"{PKG}/serve.py:")
        and errs[1].startswith(f"{PKG}/train.py:")
    ), errs


def test_an_exception_that_matches_nothing_fails(tree: pathlib.Path) -> None:
    path = tree / PKG / "serve.py"
    path.write_text(
        path.read_text().replace(
            "# never read (scripts/check_ground_truth.py).", "# never read."
        )
    )
    errs = check.errors(tree)
    assert len(errs) == 1 and "exception matches no line" in errs[0], errs
