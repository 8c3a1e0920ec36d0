"""Shared test helpers of the offline_train tests.

``rig_record(name)``: one of the rig's records (.mat), with the same rule: a skip where it is
not at hand, a failure under ``CI=true``.

``require(module)`` replaces ``pytest.importorskip`` for what CI builds and installs (the pyo3
extension ``offline_train._native``, ``zenoh``): on a developer's machine without it the tests
that need it skip, but under ``CI=true`` a missing module fails them, so that an extension that
did not build cannot turn a whole module of tests into a silent pass.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[3]
# Where the rig's records are: the copies in the repository first (a clean clone has them),
# then the developers' full set beside the checkout (docs/CALIBRATION.md).
RIG_DIRS = [ROOT / "tests" / "data" / "rig", ROOT.parent / "shared" / "data" / "rig"]


def in_ci() -> bool:
    return os.environ.get("CI") == "true"


def require(module: str) -> ModuleType:
    """``module`` imported; without it a skip, or under ``CI=true`` an error naming it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        if in_ci():
            raise ImportError(f"CI=true: {module} must be importable here, not skipped ({e})") from e
        pytest.skip(f"{module} is not importable ({e}); under CI=true this fails", allow_module_level=True)


def rig_record(name: str) -> Path:
    """The rig's record ``name``.mat from the first of ``RIG_DIRS`` that has it."""
    for d in RIG_DIRS:
        if (d / f"{name}.mat").exists():
            return d / f"{name}.mat"
    where = " or ".join(str(d) for d in RIG_DIRS)
    if in_ci():
        pytest.fail(f"CI=true: the rig record {name}.mat is in neither {where}")
    pytest.skip(f"the rig record {name}.mat is in neither {where}")
