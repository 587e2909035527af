"""The composed tracker: parameters, stamps, NaN paths, modes, determinism, a lane drive."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from support import synthetic as syn
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core import eeclb as E
from v2x_tracker.core import kalman
from v2x_tracker.core.tracker import Tracker, TrackerParams
from v2x_tracker.errors import StampError, TrackerError

CFG = SystemConfig()
PERIOD_NS = 100_000_000
PRIOR = dict(prior_mean=[1.6, -70.0, 0.0, 14.0], prior_covariance=np.eye(4))


def _exchange(k: int, *, bias_s: float = 3e-7, bounce: bool = True) -> tuple[int, np.ndarray, PathSet, PathSet]:
    stamp = (k + 1) * PERIOD_NS
    pos = np.array([1.6, -70.0 + 1.4 * (k + 1), 1.5])
    extra = [syn.ExtraPath(syn.ground_image(pos), -0.5)] if bounce else []
    dl, ul = syn.path_sets(pos, CFG, stamp_ns=stamp, clock_bias_s=bias_s, extra=extra)
    return stamp, pos, dl, ul


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(identification="nearest"), "identification"),
        (dict(covariance_mode="eeclb"), "covariance_mode"),
        (dict(sigma_a_mps2=-0.1), "sigma_a_mps2"),
        (dict(predict_step_s=0.0), "predict_step_s"),
        (dict(gate_probability=1.5), "gate_probability"),
        (dict(covariance_mode="fixed"), "fixed_covariance_m2"),
        (dict(covariance_mode="fixed", fixed_covariance_m2=[[1.0, 2.0], [2.0, 1.0]]), "fixed_covariance_m2"),
        (dict(covariance_mode="per-exchange"), "per_exchange_covariance_m2"),
        (dict(covariance_mode="per-exchange", per_exchange_covariance_m2=np.eye(2)), "per_exchange_covariance_m2"),
        (dict(prior="from-truth"), "prior"),
        (dict(prior_mean=[0.0, 1.0]), "prior_mean"),
        (dict(prior_covariance=-np.eye(4)), "prior_covariance"),
        (dict(antenna_height_m=float("nan")), "antenna_height_m"),
        (dict(gate_floor_std=(0.5, 0.0, 0.1)), "gate_floor_std"),
    ],
)
def test_bad_parameters_name_the_field(kwargs: dict[str, object], field: str) -> None:
    merged = {**PRIOR, **kwargs}
    with pytest.raises(TrackerError, match=field):
        TrackerParams(**merged)  # type: ignore[arg-type]


def test_prior_parameters_required_without_first_fix() -> None:
    with pytest.raises(TrackerError, match="prior_mean"):
        TrackerParams()
    TrackerParams(prior="first-fix")


def test_stamps_must_increase_and_errors_leave_the_state_unchanged() -> None:
    tracker = Tracker(CFG, TrackerParams(**PRIOR))
    stamp, _, dl, ul = _exchange(0)
    tracker.step(stamp, dl, ul)
    before = tracker.state
    with pytest.raises(StampError, match=rf"stamp_ns={stamp}.*{stamp}"):
        tracker.step(stamp, dl, ul)
    with pytest.raises(StampError, match=f"last processed stamp {stamp}"):
        tracker.step(stamp - 1, None, None)
    with pytest.raises(TrackerError, match="dl.stamp_ns"):
        tracker.step(stamp + PERIOD_NS, dl, ul)
    with pytest.raises(TrackerError, match="dl must be a 'dl' PathSet"):
        tracker.step(stamp + PERIOD_NS, ul, ul)
    after = tracker.state
    assert before is not None and after is not None
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
    assert tracker.last_stamp_ns == stamp


def test_lane_drive_converges_and_is_bit_identical() -> None:
    params = TrackerParams(identification="gated", covariance_mode="eeclb-los", prior_stamp_ns=0, **PRIOR)
    runs = []
    for _ in range(2):
        tracker = Tracker(CFG, params)
        steps = [tracker.step(*_exchange(k)[::2][:1], *_exchange(k)[2:]) for k in range(60)]
        runs.append(steps)
    for a, b in zip(*runs, strict=True):
        assert a.track is not None and b.track is not None
        assert a.track == b.track and a.fix == b.fix and a.nis == b.nis
    last = runs[0][-1]
    _, pos, _, _ = _exchange(59)
    assert last.track is not None and last.fix is not None
    # Path sets are noise-free: the LoS fix is the truth, the track converges to it.
    np.testing.assert_allclose(last.fix.position_m, pos, atol=1e-6)
    assert np.linalg.norm(last.track.state[:2] - pos[:2]) < 0.05
    assert abs(last.track.state[3] - 14.0) < 0.2
    assert all(s.updated and s.identification.ul_index == 0 for s in runs[0])
    assert last.fix.covariance_mode == "eeclb-los" and last.eeclb is not None and last.eeclb.well_posed


def test_nan_paths_are_dropped_and_counted() -> None:
    stamp, _, dl, ul = _exchange(0)
    bad_ul = PathSet(Link.UL, stamp, np.r_[np.nan, ul.delay_s], np.r_[0.1, ul.azimuth_rad],
                     np.r_[0.0, ul.elevation_rad], np.r_[1e-6, ul.gain])
    a = Tracker(CFG, TrackerParams(**PRIOR)).step(stamp, dl, bad_ul)
    b = Tracker(CFG, TrackerParams(**PRIOR)).step(stamp, dl, ul)
    assert a.n_dropped_ul == 1 and a.n_dropped_dl == 0
    assert a.track == b.track
    assert a.fix is not None and b.fix is not None and a.fix.ul_index == b.fix.ul_index + 1  # original index


def test_missing_link_is_a_skipped_update_with_the_prediction() -> None:
    tracker = Tracker(CFG, TrackerParams(**PRIOR))
    stamp, _, dl, _ = _exchange(0)
    step = tracker.step(stamp, dl, None)
    assert step.track is not None and not step.track.updated and step.skipped_reason == "UL link missing"
    # The prior holds at the first stamp (prior_stamp_ns None): the prediction is the prior.
    np.testing.assert_array_equal(step.track.state, PRIOR["prior_mean"])


def test_fixed_and_per_exchange_covariances_are_used() -> None:
    r_fixed = np.array([[0.3, 0.05], [0.05, 0.2]])
    t_fixed = Tracker(CFG, TrackerParams(covariance_mode="fixed", fixed_covariance_m2=r_fixed, **PRIOR))
    r_seq = np.stack([np.diag([0.1 + k, 0.2 + k]) for k in range(3)])
    t_seq = Tracker(CFG, TrackerParams(covariance_mode="per-exchange", per_exchange_covariance_m2=r_seq, **PRIOR))
    for k in range(3):
        stamp, _, dl, ul = _exchange(k)
        a = t_fixed.step(stamp, dl, ul, exchange_index=k)
        b = t_seq.step(stamp, dl, ul, exchange_index=k)
        assert a.fix is not None and b.fix is not None
        assert np.array_equal(a.fix.covariance_m2, r_fixed)
        assert a.update_form == "joseph" and a.nis_dof == 2 and a.information_m2inv is not None
        np.testing.assert_allclose(a.information_m2inv, np.linalg.inv(r_fixed), rtol=1e-12)
        assert np.array_equal(b.fix.covariance_m2, r_seq[k])
        assert a.eeclb is None
    stamp, _, dl, ul = _exchange(3)
    with pytest.raises(TrackerError, match="exchange_index=3"):
        t_seq.step(stamp, dl, ul, exchange_index=3)


def test_filter_step_equals_predict_then_update() -> None:
    tracker = Tracker(CFG, TrackerParams(covariance_mode="eeclb-nlos", prior_stamp_ns=0, **PRIOR))
    stamp, _, dl, ul = _exchange(0)
    step = tracker.step(stamp, dl, ul)
    m, p = kalman.predict(np.array(PRIOR["prior_mean"]), np.eye(4), stamp / 1e9, 0.1, 0.01)
    assert step.predicted is not None
    np.testing.assert_array_equal(step.predicted[0], m)
    r = E.eeclb(dl, ul, 0, 0, [m[0], m[1], 1.5], CFG, mode="nlos")
    assert step.fix is not None
    np.testing.assert_array_equal(step.fix.covariance_m2, r)
    m2, p2, _, _, nis = kalman.update(m, p, step.fix.position_m[:2], r)
    assert step.track is not None
    np.testing.assert_array_equal(step.track.state, m2)
    np.testing.assert_array_equal(step.track.covariance, p2)
    assert step.nis == nis and step.update_form == "joseph" and step.nis_dof == 2
    assert step.eeclb is not None and not step.eeclb.information_form
    assert step.information_m2inv is not None
    np.testing.assert_allclose(step.information_m2inv @ r, np.eye(2), atol=1e-9)


def test_snapshot_mode_is_the_fix_with_difference_velocity() -> None:
    tracker = Tracker(CFG, TrackerParams(covariance_mode="snapshot", prior="first-fix"))
    s0, p0, dl0, ul0 = _exchange(0, bounce=False)
    s1, _, dl1, ul1 = _exchange(1, bounce=False)
    a = tracker.step(s0, dl0, ul0)
    b = tracker.step(s1, dl1, ul1)
    assert a.track is not None and b.track is not None and a.fix is not None and b.fix is not None
    np.testing.assert_allclose(a.track.state, [*p0[:2], 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(b.track.state[2:], [0.0, 14.0], atol=1e-4)
    dt = (s1 - s0) / 1e9
    np.testing.assert_allclose(b.track.covariance[2:, 2:], (a.fix.covariance_m2 + b.fix.covariance_m2) / dt**2)
    np.testing.assert_array_equal(b.track.covariance[:2, :2], b.fix.covariance_m2)
    # Snapshot R is EECLB-LOS at the fix itself.
    np.testing.assert_array_equal(b.fix.covariance_m2, E.eeclb(dl1, ul1, 0, 0, [*b.fix.position_m[:2], 1.5], CFG))


def test_dead_reckoning_predicts_from_the_prior_only() -> None:
    tracker = Tracker(CFG, TrackerParams(covariance_mode="dead-reckoning", prior_stamp_ns=0, **PRIOR))
    m, p = np.array(PRIOR["prior_mean"], dtype=float), np.eye(4)
    t_prev = 0
    for k in range(5):
        stamp, _, dl, ul = _exchange(k)
        step = tracker.step(stamp, dl, ul)
        m, p = kalman.predict(m, p, (stamp - t_prev) / 1e9, 0.1, 0.01)
        t_prev = stamp
        assert step.track is not None and not step.track.updated and step.fix is not None
        np.testing.assert_array_equal(step.track.state, m)
        np.testing.assert_array_equal(step.track.covariance, p)
        assert "dead reckoning" in step.skipped_reason


def test_first_fix_prior_and_predict_to() -> None:
    tracker = Tracker(CFG, TrackerParams(prior="first-fix"))
    stamp, pos, dl, _ = _exchange(0)
    first = tracker.step(stamp, dl, None)
    assert first.track is None and "no state yet" in first.skipped_reason
    with pytest.raises(TrackerError, match="no state yet"):
        tracker.predict_to(stamp + 1)
    stamp, pos, dl, ul = _exchange(1)
    step = tracker.step(stamp, dl, ul)
    assert step.track is not None and step.track.updated and step.fix is not None
    np.testing.assert_allclose(step.track.state, [pos[0], pos[1], 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(step.track.covariance[2:, 2:], 400.0 * np.eye(2))
    pred = tracker.predict_to(stamp + 30_000_000)
    m, p = kalman.predict(step.track.state, step.track.covariance, 0.03, 0.1, 0.01)
    np.testing.assert_array_equal(pred.state, m)
    np.testing.assert_array_equal(pred.covariance, p)
    assert not pred.updated and tracker.last_stamp_ns == stamp
    with pytest.raises(StampError):
        tracker.predict_to(stamp - 1)


def test_core_imports_no_ros() -> None:
    code = (
        "import sys; import v2x_tracker.core.tracker, v2x_tracker.core.pcrb; "
        "bad = [m for m in sys.modules if m.startswith(('rclpy', 'sensor_msgs', 'nav_msgs', 'geometry_msgs'))]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
