"""Regression: the tracker on a recorded sequence of real estimator outputs gives the same
TrackStep numbers as the code at the time of recording (before the speed pass), to 1e-12
relative (data/record_tracker_sequence.py records the sequence and the reference)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

_SCRIPT = Path(__file__).resolve().parent / "data" / "record_tracker_sequence.py"
_spec = importlib.util.spec_from_file_location("record_tracker_sequence", _SCRIPT)
assert _spec is not None and _spec.loader is not None
rec = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rec)

REL_TOL = 1e-12
_FLOAT = re.compile(r"-?\d+\.\d+(?:e[-+]?\d+)?")


def _loose(text: str) -> str:
    """Numbers printed at full precision (e.g. eigenvalues in a reason) to 9 digits."""
    return _FLOAT.sub(lambda m: f"{float(m.group()):.9g}", text)


@pytest.fixture(scope="module")
def replayed() -> tuple[dict, dict]:
    return rec.load_reference(), rec.replay(rec.load_sequence())


def test_sequence_covers_the_branches(replayed: tuple[dict, dict]) -> None:
    ref, _ = replayed
    nlos = ref["eeclb-nlos/gated"][0]
    cells = {(a, b) for a, b in nlos[:, -2:] if np.isfinite(a)}
    assert any(a > 1 or b > 1 for a, b in cells)  # multi-path resolution cells (NLOS FIM)
    forms = {s[1] for case in ref.values() for s in case[1]}
    assert {"joseph", "snapshot", "first-fix", ""} <= forms
    assert any(s[0].startswith("no pair in gate") for s in ref["eeclb-los/gated"][1])


@pytest.mark.parametrize("case", [c[0] for c in rec.CASES])
def test_same_numbers_as_recorded(replayed: tuple[dict, dict], case: str) -> None:
    ref, now = replayed
    r_nums, r_strs = ref[case]
    nums, strs = now[case]
    assert nums.shape == r_nums.shape
    np.testing.assert_array_equal(np.isnan(nums), np.isnan(r_nums))
    fin = np.isfinite(r_nums)
    err = np.abs(nums[fin] - r_nums[fin])
    bound = REL_TOL * np.abs(r_nums[fin])
    worst = int(np.argmax(err - bound)) if err.size else 0
    assert np.all(err <= bound), (
        f"{case}: entry {np.flatnonzero(fin)[worst]} differs by {err[worst]:.3g} (ref {r_nums[fin][worst]!r})")
    assert [[_loose(s) for s in row] for row in strs] == [[_loose(s) for s in row] for row in r_strs]


def test_trusted_results_equal_validated_ones() -> None:
    """The hot path builds PositionFix / TrackEstimate without re-validating (core._trusted):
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
