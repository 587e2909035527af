"""LoS identification: earliest vs the tracking-aided gate (q - q_pred)^T U_k^-1 (q - q_pred) <= beta."""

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


def _mirrored(ul: PathSet, j: int = 0) -> PathSet:
    """The UL with path j replaced by its mirror estimate: u_x of the other sign, 0.03 nearer
    broadside (the visible representative of the grating alias at endfire)."""
    el = ul.elevation_rad.copy()
    ux = np.cos(el) * np.sin(ul.azimuth_rad)
    ux[j] = -np.sign(ux[j]) * (abs(ux[j]) - 0.03)
    return PathSet(Link.UL, ul.stamp_ns, ul.delay_s, np.arcsin(ux / np.cos(el)), el, ul.gain)


def test_folding_takes_a_mirror_estimate_to_the_predicted_side_and_keeps_other_paths() -> None:
    from v2x_tracker.core.identify import fold_directions

    pos = np.array([1.6, -60.0, 1.5])
    dl, ul = syn.path_sets(pos, CFG, extra=[syn.ExtraPath(syn.ground_image(pos), -0.5)])
    rot = rsu_rotation(CFG)
    _, az_p, el_p = geometry.range_azel(pos, CFG.rsu_position, rot)
    az_f, _, ax, az_ = fold_directions(ul, az_p, el_p, CFG)
    assert not ax.any() and not az_.any()
    np.testing.assert_array_equal(az_f, ul.azimuth_rad)  # not an alias: exactly its own angles
    mir = _mirrored(ul)
    az_f, _, ax, _ = fold_directions(mir, az_p, el_p, CFG)
    assert ax.tolist() == [True, False] and np.sign(az_f[0]) == np.sign(az_p)
    # u_x + 2 k nearest the prediction lies beyond the visible disk: projected onto its edge
    assert abs(az_f[0]) == pytest.approx(np.pi / 2)
    # gated: without folding the mirror LoS is out of the gate, with it in and flagged
    m = np.array([pos[0] + 0.2, pos[1] - 0.3, 0.0, 14.0])
    p = np.diag([1.0, 1.0, 1.0, 1.0])
    plain = identify_los(dl, mir.subset([0]), method="gated", prediction=(m, p), cfg=CFG)
    folded = identify_los(dl, mir.subset([0]), method="gated", prediction=(m, p), cfg=CFG, fold_aliases=True)
    assert not plain.found and folded.found and folded.aliased_x and not folded.aliased_z
    assert "alias" in folded.reason and folded.folded_azimuth_rad == pytest.approx(az_f[0])


def test_an_aliased_fix_informs_the_range_only() -> None:
    """The tracker takes the mirror estimate with its folded direction (the fix on the predicted
    side of the array, not 120 m away) and its EECLB without the azimuth information: the update
    is in information form, Y has no lateral information, and the range is used."""
    from v2x_tracker.core.tracker import Tracker, TrackerParams

    pos = np.array([1.6, -60.0, 1.5])
    stamp = 100_000_000
    dl, ul = syn.path_sets(pos, CFG, stamp_ns=stamp, clock_bias_s=2e-7)
    mir = _mirrored(ul)
    prior = dict(prior_mean=[pos[0] + 0.3, pos[1] - 0.8, 0.0, 14.0], prior_covariance=np.eye(4))
    step = Tracker(CFG, TrackerParams(identification="gated", **prior)).step(stamp, dl, mir)  # type: ignore[arg-type]
    assert step.updated and step.identification.aliased_x and step.update_form == "information"
    assert step.fix is not None and np.linalg.norm(step.fix.position_m[:2] - pos[:2]) < 3.0
    lam, vec = np.linalg.eigh(step.information_m2inv)
    assert lam[0] <= 1e-9 * lam[1]
    los = (pos - CFG.rsu_position)[:2] / np.linalg.norm((pos - CFG.rsu_position)[:2])
    assert abs(vec[:, 1] @ los) > 0.99  # the observed direction is the range
    assert abs(step.track.state[1] - pos[1]) < 0.2 < 0.7 < abs(step.predicted[0][1] - pos[1])  # type: ignore[index, union-attr]
    off = Tracker(CFG, TrackerParams(identification="gated", gate_aliases=False, **prior)).step(stamp, dl, mir)  # type: ignore[arg-type]
    assert not off.updated and "no pair in gate" in off.skipped_reason
