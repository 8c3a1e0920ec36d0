"""scripts/check_layout.py: the shipped src/ keeps its floor plan; a binary's folder that uses
another binary's, a neutral home that uses a binary's folder, a main that uses another
binary's folder and a file outside the plan each fail it; comments and doc links do not."""

from __future__ import annotations

import importlib.util
import pathlib
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location(
    "check_layout", ROOT / "scripts" / "check_layout.py"
)
check = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check)  # type: ignore[union-attr]


def test_the_shipped_tree_passes() -> None:
    assert check.errors() == []
    # Every folder of the shipped src/ is in the plan, and every main.
    folders = {
        p.name for p in (ROOT / "src").iterdir() if p.is_dir() and p.name != "bin"
    }
    assert folders == check.EVERYTHING
    mains = {p.stem for p in (ROOT / "src" / "bin").glob("*.rs")}
    assert mains == set(check.BIN_USES)


@pytest.fixture
def tree(tmp_path: pathlib.Path) -> pathlib.Path:
    shutil.copytree(ROOT / "src", tmp_path / "src")
    assert check.errors(tmp_path) == []
    return tmp_path


def append(tree: pathlib.Path, rel: str, text: str) -> None:
    with open(tree / rel, "a", encoding="utf-8") as f:
        f.write(f"\n{text}\n")


@pytest.mark.parametrize(
    ("rel", "line", "used"),
    [
        ("src/twin/daemon.rs", "use crate::dash::window::Window;", "dash"),
        ("src/plant/daemon.rs", "let n = crate::optimize::seen::HISTORY;", "optimize"),
        ("src/optimize/daemon.rs", "use crate::twin::cognition::Cognition;", "twin"),
        ("src/shared/meas.rs", "use crate::plant::link::new_run_id;", "plant"),
        (
            "src/detect/sequential.rs",
            "use crate::scoring::scenario_report::Fault;",
            "scoring",
        ),
        (
            "src/dash/mod.rs",
            "use crate::scoring::band_score::DEFAULT_ALPHA;",
            "scoring",
        ),
        ("src/bin/twin.rs", "use gaslift_twin::plant::daemon::run_plant;", "plant"),
    ],
)
def test_a_use_across_binaries_fails(
    tree: pathlib.Path, rel: str, line: str, used: str
) -> None:
    append(tree, rel, line)
    errs = check.errors(tree)
    assert (
        len(errs) == 1 and errs[0].startswith(f"{rel}:") and f"uses {used}/" in errs[0]
    ), errs


def test_what_is_allowed_passes_and_comments_do_not_count(tree: pathlib.Path) -> None:
    # Own folder, neutral homes, the composition root and scoring reaching across.
    append(tree, "src/twin/daemon.rs", "use crate::twin::cognition::Cognition;")
    append(tree, "src/twin/daemon.rs", "use crate::shared::meas::sample_to_meas;")
    append(tree, "src/scenario/run.rs", "use crate::dash::window::Window;")
    append(tree, "src/scoring/optimum.rs", "use crate::optimize::seen::Seen;")
    append(
        tree, "src/sensitivity/mod.rs", "use crate::scoring::scenario_report::Fault;"
    )
    # A doc link or a comment is no dependency.
    append(tree, "src/plant/daemon.rs", "/// see [`crate::twin::daemon::run_twin`]")
    append(tree, "src/plant/daemon.rs", "let x = 1; // like crate::dash does")
    assert check.errors(tree) == []


def test_a_file_outside_the_plan_fails(tree: pathlib.Path) -> None:
    (tree / "src" / "helpers.rs").write_text("pub fn f() {}\n")
    (tree / "src" / "bin" / "extra.rs").write_text("fn main() {}\n")
    errs = check.errors(tree)
    assert any(e.startswith("src/helpers.rs: not in a folder") for e in errs), errs
    assert any(
        e.startswith("src/bin/extra.rs: a binary that the floor plan does not name")
        for e in errs
    ), errs
