"""LoS identification: earliest vs tracking-aided gate (paper eq. gate)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2
from support import synthetic as syn
from v2x_msgs_py.core import geometry
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core.fix import rsu_rotation
from v2x_tracker.core.identify import DEFAULT_GATE_FLOOR_STD, gate_distances, identify_los
from v2x_tracker.core.tracker import Tracker, TrackerParams
from v2x_tracker.errors import TrackerError

CFG = SystemConfig()


def _scene_with_spurious(y_m: float) -> tuple[np.ndarray, PathSet, PathSet]:
    """LoS + ground bounce + a spurious path 10 m shorter than the LoS from another direction."""
    pos = np.array([1.6, y_m, 1.5])
    r_los = float(np.linalg.norm(pos - CFG.rsu_position))
    el = np.radians(-20.0)
    spurious_src = CFG.rsu_position + (r_los - 10.0) * np.array([np.cos(el) * 0.8, np.cos(el) * 0.6, np.sin(el)])
    dl, ul = syn.path_sets(pos, CFG, clock_bias_s=4e-7, extra=[
        syn.ExtraPath(syn.ground_image(pos), -0.5),
        syn.ExtraPath(tuple(spurious_src), 0.05),
    ])
    return pos, dl, ul


@pytest.mark.parametrize("y_m", [-60.0, -25.0, 30.0])
def test_spurious_path_10_m_earlier_earliest_takes_it_gated_does_not(y_m: float) -> None:
    pos, dl, ul = _scene_with_spurious(y_m)
    earliest = identify_los(dl, ul, method="earliest", prediction=None, cfg=CFG)
    assert (earliest.dl_index, earliest.ul_index) == (2, 2)
    # A prediction 0.14 m off: the range is then closer to the LoS than to the mixed
    # LoS/bounce pairs (the bounce is 0.5 m longer at 60 m); the rule is nearest range.
    m = np.array([pos[0] + 0.1, pos[1] + 0.1, 0.0, 14.0])
    p = np.diag([1.0, 1.0, 1.0, 1.0])
    for selection, reason in (("nearest-range", "nearest predicted range"), ("earliest", "earliest")):
        gated = identify_los(dl, ul, method="gated", prediction=(m, p), cfg=CFG, selection=selection)  # type: ignore[arg-type]
        assert (gated.dl_index, gated.ul_index) == (0, 0)
        assert gated.in_gate and gated.gate_d2 <= chi2.ppf(0.99, 3)
        # LoS-LoS, LoS-bounce, bounce-LoS and bounce-bounce pairs are all near the prediction;
        # every pair with the spurious path is 5-10 m off in range and out of the gate.
        assert gated.n_candidates == 4
        assert reason in gated.reason
    # earliest with a prediction reports (but does not act on) the gate: the spurious pair is out.
    earliest_p = identify_los(dl, ul, method="earliest", prediction=(m, p), cfg=CFG)
    assert (earliest_p.dl_index, earliest_p.ul_index) == (2, 2) and not earliest_p.in_gate


def test_gate_distance_is_the_mahalanobis_form_of_the_paper() -> None:
    _, dl, ul = _scene_with_spurious(-30.0)
    m = np.array([2.0, -29.0, 0.0, 14.0])
    p = np.array([[0.5, 0.1, 0.0, 0.0], [0.1, 0.8, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    d2, rng, q_pred = gate_distances(dl, ul, m, p, CFG)
    rot = rsu_rotation(CFG)
    x_pred = np.array([m[0], m[1], 1.5])
    q_ref = geometry.range_azel(x_pred, CFG.rsu_position, rot)
    big_m = geometry.range_azel_jacobian(x_pred, CFG.rsu_position, rot)
    p_pos = np.zeros((3, 3))
    p_pos[:2, :2] = p[:2, :2]
    u = big_m @ p_pos @ big_m.T + np.diag(np.square(DEFAULT_GATE_FLOOR_STD))
    for i in range(len(dl)):
        for j in range(len(ul)):
            q = np.array([geometry.rtt_range_m(dl.delay_s[i], ul.delay_s[j]), ul.azimuth_rad[j], ul.elevation_rad[j]])
            dq = q - q_ref
            assert d2[i, j] == pytest.approx(float(dq @ np.linalg.solve(u, dq)), rel=1e-10)
            assert rng[i, j] == pytest.approx(q[0], rel=1e-14)
    np.testing.assert_allclose(q_pred, q_ref, rtol=1e-14)


def test_no_candidate_in_gate_skips_the_update_and_says_so() -> None:
    _, dl, ul = _scene_with_spurious(-30.0)
    ident = identify_los(dl, ul, method="gated", prediction=(np.array([1.6, 0.0, 0.0, 14.0]), 0.01 * np.eye(4)),
                         cfg=CFG)
    assert ident.dl_index is None and ident.ul_index is None and ident.n_candidates == 0
    assert "no pair in gate" in ident.reason and not ident.in_gate
    params = TrackerParams(identification="gated", prior_mean=[1.6, 0.0, 0.0, 14.0], prior_covariance=0.01 * np.eye(4),
                           prior_stamp_ns=0)
    tracker = Tracker(CFG, params)
    dl5 = PathSet(Link.DL, 100_000_000, dl.delay_s, dl.azimuth_rad, dl.elevation_rad, dl.gain)
    ul5 = PathSet(Link.UL, 100_000_000, ul.delay_s, ul.azimuth_rad, ul.elevation_rad, ul.gain)
    step = tracker.step(100_000_000, dl5, ul5)
    assert step.fix is None and step.nis is None and step.track is not None
    assert not step.track.updated and "no pair in gate" in step.skipped_reason
    assert step.predicted is not None
    np.testing.assert_array_equal(step.track.state, step.predicted[0])


def test_edge_cases() -> None:
    _, dl, ul = _scene_with_spurious(-30.0)
    none = identify_los(PathSet.empty(Link.DL, 0), ul, method="gated", prediction=None, cfg=CFG)
    assert none.dl_index is None and none.reason == "no DL path"
    fallback = identify_los(dl, ul, method="gated", prediction=None, cfg=CFG)
    assert (fallback.dl_index, fallback.ul_index) == (2, 2) and "without a prediction" in fallback.reason
    # A prediction straight below the RSU (azimuth undefined) does not crash; the azimuth is
    # then effectively not gated.
    below = identify_los(dl, ul, method="gated", prediction=(np.array([0.0, 0.0, 0.0, 0.0]), np.eye(4)), cfg=CFG)
    assert below.dl_index is None and np.isfinite(below.gate_d2)
    with pytest.raises(TrackerError, match="method="):
        identify_los(dl, ul, method="nearest", prediction=None, cfg=CFG)  # type: ignore[arg-type]
    with pytest.raises(TrackerError, match="gate_probability="):
        identify_los(dl, ul, method="gated", prediction=None, cfg=CFG, gate_probability=1.0)


def test_los_first_takes_the_los_pair_where_nearest_range_takes_a_mixed_one() -> None:
    """The study's lock loss (mechanism A): the prediction 2.7 m short of the truth at the lane
    start, a DL wall echo 5 m longer than the LoS. Both the LoS pair (range 2.7 m beyond the
    prediction) and the mixed pair DL echo / UL LoS (5 m longer still, but in range space the
    prediction's spread and the floor let it in) are in the gate; the paper's nearest-range rule
    takes whichever range is nearer the prediction, the LoS-first rule the shorter one."""
    pos = np.array([1.6, -70.0, 1.5])
    echo = syn.ExtraPath((40.0, -70.0, 1.5), 0.6, extra_length_m=0.0)
    dl, ul = syn.path_sets(pos, CFG, clock_bias_s=2e-7, extra=[echo])
    ul = ul.subset([0])  # the UL resolves the echo in angle; keep its LoS only
    r_los = float(np.linalg.norm(pos - CFG.rsu_position))
    r_echo = geometry.rtt_range_m(float(dl.delay_s[1]), float(ul.delay_s[0]))
    # a prediction nearer the mixed pair's range than the LoS's, both in the gate
    d_pred = 0.55 * (r_echo - r_los)
    m = np.array([pos[0], pos[1] - d_pred, 0.0, 14.0])
    p = np.diag([9.0, 9.0, 1.0, 1.0])
    near = identify_los(dl, ul, method="gated", prediction=(m, p), cfg=CFG, selection="nearest-range")
    first = identify_los(dl, ul, method="gated", prediction=(m, p), cfg=CFG, selection="earliest")
    assert near.n_candidates == first.n_candidates == 2
    assert (near.dl_index, near.ul_index) == (1, 0)
    assert (first.dl_index, first.ul_index) == (0, 0)
    with pytest.raises(TrackerError, match="selection"):
        identify_los(dl, ul, method="gated", prediction=(m, p), cfg=CFG, selection="closest")  # type: ignore[arg-type]
