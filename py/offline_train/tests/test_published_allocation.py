"""field_alloc reproduces the published optimum of a multi-well allocation problem: the rig
RTO of Matias et al. (2022) in the record shipped with the repository (HRTO trial 1, CC BY
4.0), every fourth logged solve, by scripts/published_allocation.py (scoring code: it reads
the record's applied openings). Each allocation is recomputed against the log's u0 here."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
from conftest import ROOT, rig_record

spec = importlib.util.spec_from_file_location("published_allocation", ROOT / "scripts" / "published_allocation.py")
pa = importlib.util.module_from_spec(spec)
# Registered before it runs: its dataclass looks its module up by name.
sys.modules[spec.name] = pa
spec.loader.exec_module(pa)


def test_the_published_rig_optimum_is_reproduced() -> None:
    rig_record("HRTO_results_trial_1")  # a clear failure under CI=true if it is missing
    ss = pa.solves("HRTO_results_trial_1", every=4)
    assert len(ss) == 30
    for s in ss:
        # A feasible allocation of the published problem.
        assert s.u.sum() <= pa.GAS_LIMIT_SLPM + 1e-9
        assert np.all(s.u >= pa.Q_G_MIN_SLPM - 1e-12) and np.all(s.u <= pa.Q_G_MAX_SLPM + 1e-12)
        # The model is the paper's: its flows at the published optimum are the published ones.
        assert np.all(np.abs(s.ours_q_l_at_u0 / s.published_q_l - 1) < 0.03), s
        # The same optimum: the allocation is the published one to a few hundredths of a
        # sL/min, and on the same model neither is better by more than the 0.02 sL/min grid.
        assert np.abs(s.u - s.u0).max() < 0.06, (s.u, s.u0)
        assert abs(s.objective - s.objective_at_u0) <= 5e-5 * s.objective_at_u0, s
    du = np.asarray([np.abs(s.u - s.u0).max() for s in ss])
    assert np.median(du) < 0.02
