"""Shared test helpers of the offline_train tests.

``require(module)`` replaces ``pytest.importorskip`` for what CI builds and installs (the pyo3
extension ``offline_train._native``, ``zenoh``): on a developer's machine without it the tests
that need it skip, but under ``CI=true`` a missing module fails them, so that an extension that
did not build cannot turn a whole module of tests into a silent pass.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

import pytest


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
