"""Regression: the tracker on a recorded sequence of real estimator outputs gives the same
TrackStep quantities as the code at the time of recording, within tolerances that follow from
the conditioning of each quantity (data/record_tracker_sequence.py: what is compared, in which
metric, and how the tolerances were measured). A numeric reference test: ``make test`` runs it
again under another OpenBLAS kernel (OPENBLAS_CORETYPE=Prescott)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = pytest.mark.numeric_reference

_SCRIPT = Path(__file__).resolve().parent / "data" / "record_tracker_sequence.py"
_spec = importlib.util.spec_from_file_location("record_tracker_sequence", _SCRIPT)
assert _spec is not None and _spec.loader is not None
rec = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rec)


@pytest.fixture(scope="module")
def replayed() -> tuple[Any, Any, Any]:
    ref, tol = rec.load_reference()
    return ref, tol, rec.replay(rec.load_sequence())


def test_sequence_covers_the_branches(replayed: tuple[Any, Any, Any]) -> None:
    ref, _, _ = replayed
    flags = [s["eeclb_flags"] for s in ref["eeclb-nlos/gated"][0] if s["eeclb_flags"] is not None]
    assert any(f[3] > 1 or f[4] > 1 for f in flags)  # multi-path resolution cells (NLOS FIM)
    forms = {s[1] for case in ref.values() for s in case[1]}
    assert {"joseph", "snapshot", "first-fix", ""} <= forms
    assert any(s[0].startswith("no pair in gate") for s in ref["eeclb-los/gated"][1])


def test_tolerances_are_tight_where_the_quantities_are_well_conditioned(replayed: tuple[Any, Any, Any]) -> None:
    """The measured conditioning leaves the LoS-only, fixed-R and benchmark cases at the floor
    (or near it): loose tolerances are where an EECLB-NLOS Schur complement is ill-conditioned
    and where a covariance carries a capped direction."""
    _, tol, _ = replayed
    for name in ("eeclb-los/earliest", "eeclb-los/gated", "fixed/gated", "per-exchange/gated",
                 "dead-reckoning/earliest", "eeclb-los/gated/first-fix"):
        assert np.median(tol[name]) == rec.TOL_FLOOR and tol[name].max() <= 1e-7, (name, tol[name].max())
    # snapshot mode: the state covariance holds the capped direction of information-form fixes
    # (1e6 m^2, and 1e8 (m/s)^2 for the velocity): its representation is what limits it
    assert np.median(tol["snapshot/earliest"]) == rec.TOL_FLOOR


@pytest.mark.parametrize("case", [c[0] for c in rec.CASES])
def test_same_quantities_as_recorded(replayed: tuple[Any, Any, Any], case: str) -> None:
    ref, tol, now = replayed
    lines: list[str] = []
    assert rec.report({case: now[case]}, {case: ref[case]}, {case: tol[case]}, lines.append), lines[0]


def test_unchecked_results_equal_validated_ones() -> None:
    """The hot path builds PositionFix / TrackEstimate without re-validating (their
    ``unchecked`` constructors):
    they must equal (bit-exact ==) the validating constructors' results and be read-only."""
    from v2x_msgs_py.types import PositionFix, TrackEstimate
    from v2x_tracker.core.tracker import Tracker

    seq = rec.load_sequence()
    tracker = Tracker(seq["cfg"], rec.case_params(seq, "eeclb-los", "gated", "parameters"))
    n_fix = 0
    for k, stamp in enumerate(seq["stamps_ns"][:8]):
        step = tracker.step(stamp, seq["dl"][k], seq["ul"][k], exchange_index=k)
        tr = step.track
        assert tr is not None
        assert tr == TrackEstimate(tr.stamp_ns, tr.state, tr.covariance, tr.height_m, tr.updated)
        assert not tr.state.flags.writeable and not tr.covariance.flags.writeable
        if step.fix is not None:
            f = step.fix
            assert f == PositionFix(f.stamp_ns, f.position_m, f.covariance_m2, f.dl_index, f.ul_index,
                                    f.covariance_mode)
            assert not f.position_m.flags.writeable and not f.covariance_m2.flags.writeable
            n_fix += 1
        state = tracker.state
        assert state is not None
        np.testing.assert_array_equal(state[0], tr.state)  # the tracker keeps what it published
    assert n_fix >= 6
