"""Near the array's endfire: ill-conditioned EECLB, the information-form update, the boundary
azimuth, capped R_k, NIS over the observed subspace, gated / snapshot / NLOS modes.

Geometry of the default scene: RSU at (0, 0, 10) m, yaw -90 deg, so the array's horizontal axis
lies along the lane (map y) and a CRU at (1.6, -60, 1.5) arrives 88.5 deg off boresight. The
azimuth estimate is forced to exactly pi/2 (an ML estimate on the model's boundary), to the
estimator's projection onto the visible disk (radius 1 - 1e-12: pi/2 - 1.4e-6, the boundary too) or
below it (pi/2 - 1e-4: off the boundary, a plug-in Fisher information with almost no lateral
information).
"""

from __future__ import annotations

import numpy as np
import pytest
from support import synthetic as syn
from support.eeclb_oracle import eeclb_reference
from v2x_msgs_py.core import geometry
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core import eeclb as E
from v2x_tracker.core import kalman
from v2x_tracker.core.fix import rsu_rotation
from v2x_tracker.core.tracker import Tracker, TrackerParams

CFG = SystemConfig()
TRUTH = np.array([1.6, -60.0, 1.5])
PERIOD_NS = 100_000_000
BOUNDARY = np.pi / 2
JUST_BELOW = np.pi / 2 - 1e-4
#: On the boundary by the rule (the estimator's projection is pi/2 - 1.4e-6), used with the rule off
#: (ENDFIRE_EDGE_TOL < 0): a plug-in whose lateral information is cos(az)^2 = 1e-12 of the range's.
NO_LATERAL = np.pi / 2 - 1e-6
H = np.hstack([np.eye(2), np.zeros((2, 2))])


def _with_azimuth(ul: PathSet, az: float, which: tuple[int, ...] = (0,)) -> PathSet:
    a = np.array(ul.azimuth_rad)
    a[list(which)] = az
    return PathSet(Link.UL, ul.stamp_ns, ul.delay_s, a, ul.elevation_rad, ul.gain)


def _random_spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + 0.1 * np.eye(n))


def _spd(p: np.ndarray) -> bool:
    return bool(np.array_equal(p, p.T) and np.linalg.eigvalsh(p)[0] > 0.0)


# ---------------------------------------------------------------------------- Kalman updates
@pytest.mark.parametrize("seed", range(6))
def test_information_update_equals_joseph_when_well_conditioned(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    for _ in range(20):
        m = rng.normal(size=4) * [30.0, 30.0, 10.0, 10.0]
        p = _random_spd(rng, 4, float(rng.uniform(0.01, 5.0)))
        r = _random_spd(rng, 2, float(rng.uniform(1e-4, 5.0)))
        z = m[:2] + rng.normal(size=2)
        mj, pj, nuj, _, nisj = kalman.update(m, p, z, r)
        mi, pi, nui, nisi, dof = kalman.update_information(m, p, z, np.linalg.inv(r))
        scale = float(np.max(np.abs(pj)))
        np.testing.assert_allclose(mi, mj, rtol=1e-9, atol=1e-9 * max(1.0, float(np.max(np.abs(mj)))))
        np.testing.assert_allclose(pi, pj, rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_array_equal(nui, nuj)
        assert dof == 2 and nisi is not None
        np.testing.assert_allclose(nisi, nisj, rtol=1e-9)
        # and the literal information form (P^-1 + H^T Y H)^-1, m + P+ H^T Y nu
        p_lit = np.linalg.inv(np.linalg.inv(p) + H.T @ np.linalg.inv(r) @ H)
        np.testing.assert_allclose(pi, p_lit, rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_allclose(mi, m + p_lit @ H.T @ np.linalg.solve(r, nuj), rtol=1e-9, atol=1e-9)
        assert _spd(pi)


@pytest.mark.parametrize("seed", range(4))
def test_rank_one_information_keeps_the_prior_along_the_unobserved_direction(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    m = rng.normal(size=4) * [5.0, 50.0, 1.0, 14.0]
    p = _random_spd(rng, 4, 1.0)
    z = m[:2] + rng.normal(size=2)
    ang = rng.uniform(0, np.pi)
    v = np.array([np.cos(ang), np.sin(ang)])  # observed direction
    w = np.array([-v[1], v[0]])  # unobserved direction
    lam = float(rng.uniform(10.0, 1e4))
    y = lam * np.outer(v, v)
    m1, p1, nu, nis, dof = kalman.update_information(m, p, z, y)
    assert _spd(p1)
    # Independent reference: the scalar Kalman update with z_s = v^T z, variance 1 / lam.
    h = v @ H
    s = h @ p @ h + 1.0 / lam
    k = p @ h / s
    np.testing.assert_allclose(m1, m + k * (v @ nu), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(p1, p - np.outer(k, k) * s, rtol=1e-10, atol=1e-12)
    # The information grows by lam along v only: for every state direction a with H a
    # orthogonal to v, a^T P+^-1 a = a^T P^-1 a.
    i0, i1 = np.linalg.inv(p), np.linalg.inv(p1)
    for a in (np.r_[w, 0.0, 0.0], np.r_[0.0, 0.0, 1.0, 0.0], np.r_[0.0, 0.0, 0.0, 1.0], np.r_[w, rng.normal(size=2)]):
        np.testing.assert_allclose(a @ i1 @ a, a @ i0 @ a, rtol=1e-9)
    np.testing.assert_allclose(H.T @ y @ H, i1 - i0, rtol=0, atol=1e-9 * lam)
    # NIS over the observed subspace: 1 dof, (v^T nu)^2 / (v^T H P H^T v + 1 / lam).
    assert dof == 1 and nis is not None
    np.testing.assert_allclose(nis, (v @ nu) ** 2 / s, rtol=1e-10)


def test_rank_one_information_leaves_an_uncorrelated_axis_exactly_unchanged() -> None:
    # Prior with (x, vx) uncorrelated with (y, vy); Y sees y only: x and vx, mean and
    # covariance, are the prior's to rounding.
    p = np.array([[4.0, 0.0, 0.7, 0.0], [0.0, 2.0, 0.0, 0.4], [0.7, 0.0, 1.0, 0.0], [0.0, 0.4, 0.0, 0.5]])
    m = np.array([1.0, -60.0, 0.2, 14.0])
    m1, p1, _, nis, dof = kalman.update_information(m, p, np.array([7.0, -59.0]), np.diag([0.0, 1e4]))
    keep = [0, 2]
    np.testing.assert_allclose(m1[keep], m[keep], rtol=1e-15, atol=0.0)
    np.testing.assert_allclose(p1[np.ix_(keep, keep)], p[np.ix_(keep, keep)], rtol=1e-15, atol=0.0)
    np.testing.assert_allclose(p1[np.ix_(keep, [1, 3])], 0.0, atol=1e-15)
    assert p1[1, 1] < 1e-3 and abs(m1[1] + 59.0) < 1e-3 and dof == 1 and nis is not None


def test_information_update_rejects_indefinite_or_nonfinite_information() -> None:
    m, p, z = np.zeros(4), np.eye(4), np.zeros(2)
    with pytest.raises(np.linalg.LinAlgError, match="not positive semidefinite"):
        kalman.update_information(m, p, z, np.diag([1.0, -1.0]))
    with pytest.raises(np.linalg.LinAlgError, match="finite"):
        kalman.update_information(m, p, z, np.array([[np.nan, 0.0], [0.0, 1.0]]))
    # Zero information: no change, no NIS.
    m1, p1, _, nis, dof = kalman.update_information(m, p, np.ones(2), np.zeros((2, 2)))
    assert np.array_equal(m1, m) and np.array_equal(p1, p) and nis is None and dof == 0


# ---------------------------------------------------------------------------- EECLB
@pytest.mark.parametrize("mode", ["los", "nlos"])
def test_information_route_is_the_inverse_of_r_when_well_conditioned(mode: str) -> None:
    rng = np.random.default_rng(3)
    for _ in range(6):
        pos = np.array([rng.uniform(-30, 30), rng.uniform(-70, 70), 1.5])
        pred = pos + np.r_[rng.normal(size=2) * 0.5, 0.0]
        dl, ul = syn.path_sets(pos, CFG, clock_bias_s=2e-7, extra=[syn.ExtraPath(syn.ground_image(pos), -0.5)])
        res = E.eeclb_detail(dl, ul, 0, 0, pred, CFG, mode=mode)  # type: ignore[arg-type]
        assert res.well_posed and not res.information_form
        y, y3 = E.position_information(res.channel_fim, pred, CFG)
        ref = eeclb_reference(dl, ul, 0, 0, pred, CFG, mode=mode)  # type: ignore[arg-type]
        # whitened: L^T Y L = I for R = L L^T (scale-free, unlike Y R = I)
        ell = np.linalg.cholesky(ref)
        np.testing.assert_allclose(ell.T @ y @ ell, np.eye(2), atol=1e-8)
        ell = np.linalg.cholesky(res.covariance_m2)
        np.testing.assert_allclose(ell.T @ res.information_m2inv @ ell, np.eye(2), atol=1e-10)
        ell3 = np.linalg.cholesky(res.fix_covariance_m2)
        np.testing.assert_allclose(ell3.T @ y3 @ ell3, np.eye(3), atol=1e-8)


def test_boundary_azimuth_evaluates_the_angular_information_at_the_prediction() -> None:
    dl, ul = syn.path_sets(TRUTH, CFG)
    pred = TRUTH + np.array([0.5, 0.8, 0.0])
    res = E.eeclb_detail(dl, _with_azimuth(ul, BOUNDARY), 0, 0, pred, CFG)
    assert res.well_posed and res.angles_from_prediction and "endfire boundary" in res.reason
    # == the plug-in EECLB of a path set whose angles are the predicted ones (the delays and
    # gains are the estimates), since the one-path FIM sees the angles only through G.
    _, az_p, el_p = geometry.range_azel(pred, CFG.rsu_position, rsu_rotation(CFG))
    moved = PathSet(Link.UL, 0, ul.delay_s, [az_p], [el_p], ul.gain)
    np.testing.assert_array_equal(res.covariance_m2, E.eeclb(dl, moved, 0, 0, pred, CFG))
    # Just below the boundary: the plug-in is kept and it has (almost) no lateral information.
    below = E.eeclb_detail(dl, _with_azimuth(ul, JUST_BELOW), 0, 0, pred, CFG)
    assert below.well_posed and below.information_form and not below.angles_from_prediction
    lam = np.linalg.eigvalsh(below.information_m2inv)
    assert lam[0] < 1e-3 < 1e3 < lam[1]  # lateral std above 30 m (cos(az) = 1e-4), range to cm
    # below the cap, the published R_k is the inverse of the information (capped_covariance)
    np.testing.assert_allclose(np.linalg.eigvalsh(below.covariance_m2)[1], 1.0 / lam[0], rtol=1e-6)
    # The observed direction carries the range information of the well-posed bound.
    good = E.eeclb_detail(dl, ul, 0, 0, pred, CFG)
    np.testing.assert_allclose(lam[1], np.linalg.eigvalsh(good.information_m2inv)[1], rtol=1e-2)


def _projected_azimuth(el: float) -> float:
    """The azimuth of a direction the estimator put on the radius 1 - 1e-12 of the visible disk
    (v2x_estimator.core.alias), with u_z = sin(el): |az| = pi/2 - 1.4e-6 rad."""
    u_x = np.sqrt((1.0 - 1e-12) ** 2 - np.sin(el) ** 2)
    return float(np.arcsin(u_x / np.cos(el)))


def test_the_estimators_projection_onto_the_visible_disk_is_on_the_boundary() -> None:
    dl, ul = syn.path_sets(TRUTH, CFG)
    el = float(ul.elevation_rad[0])
    az = _projected_azimuth(el)
    assert 1e-6 < np.pi / 2 - az < 2e-6  # not within 1e-9 rad of pi/2: the old criterion missed it
    for a in (np.pi / 2, -np.pi / 2, az, -az):
        assert E.on_endfire_boundary(a, el)
    for a in (JUST_BELOW, 1.2, 0.0, -JUST_BELOW):
        assert not E.on_endfire_boundary(a, el)
    pred = TRUTH + np.array([0.5, 0.8, 0.0])
    res = E.eeclb_detail(dl, _with_azimuth(ul, az), 0, 0, pred, CFG)
    exact = E.eeclb_detail(dl, _with_azimuth(ul, BOUNDARY), 0, 0, pred, CFG)
    assert res.angles_from_prediction and "endfire boundary" in res.reason and not res.information_form
    # one path: the bound sees the angles only through G, taken at the prediction in both cases
    np.testing.assert_array_equal(res.covariance_m2, exact.covariance_m2)


def test_boundary_with_the_prediction_on_the_axis_is_rank_one_information() -> None:
    on_axis = np.array([0.0, -60.0, 1.5])  # map x = 0: azimuth exactly pi/2 from the RSU
    for mode in ("los", "nlos"):
        dl, ul = syn.path_sets(on_axis, CFG, extra=[syn.ExtraPath(syn.ground_image(on_axis), -0.5)])
        res = E.eeclb_detail(dl, _with_azimuth(ul, BOUNDARY, (0, 1)), 0, 0, on_axis, CFG, mode=mode)  # type: ignore[arg-type]
        assert res.well_posed and res.information_form and res.angles_from_prediction
        y = res.information_m2inv
        lam, vec = np.linalg.eigh(y)
        assert abs(lam[0]) <= 1e-10 * lam[1]
        assert abs(vec[1, 0]) < 1e-6  # the unobserved direction is map x (across the array axis)
        np.testing.assert_allclose(np.linalg.eigvalsh(res.covariance_m2), [1.0 / lam[1], E.SINGULAR_COVARIANCE_M2],
                                   rtol=1e-6)
        assert np.all(np.isfinite(res.fix_covariance_m2))


# ---------------------------------------------------------------------------- tracker
def _prior(offset: tuple[float, float] = (0.5, 0.8)) -> dict[str, object]:
    return dict(prior_mean=[TRUTH[0] + offset[0], TRUTH[1] + offset[1], 0.0, 14.0], prior_covariance=np.eye(4))


@pytest.mark.parametrize(("az", "form"), [(BOUNDARY, "joseph"), (NO_LATERAL, "information")])
@pytest.mark.parametrize("identification", ["earliest", "gated"])
def test_endfire_update_happens_and_uses_the_range(az: float, form: str, identification: str,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    if az == NO_LATERAL:  # the plug-in there (boundary rule off): no lateral information
        monkeypatch.setattr(E, "ENDFIRE_EDGE_TOL", -1.0)
    dl, ul = syn.path_sets(TRUTH, CFG, stamp_ns=PERIOD_NS, clock_bias_s=2e-7)
    ul = _with_azimuth(ul, az)
    tracker = Tracker(CFG, TrackerParams(identification=identification, **_prior()))  # type: ignore[arg-type]
    step = tracker.step(PERIOD_NS, dl, ul)
    assert step.updated and step.update_form == form, step.skipped_reason
    assert step.track is not None and step.predicted is not None and step.information_m2inv is not None
    if identification == "gated":
        assert step.identification.in_gate and step.identification.reason.startswith("gated")
    m0, p0 = step.predicted
    m1, p1 = step.track.state, step.track.covariance
    assert _spd(p1)
    # y is corrected by the range (prior off by 0.8 m; range std 9 mm): the posterior sits on
    # the fix's range line (the observed direction v of Y, about the line of sight), up to the
    # prior's 0.5 m lateral offset times the 1.5 deg tilt of that line against map y.
    y = step.information_m2inv
    assert step.fix is not None
    v = np.linalg.eigh(y)[1][:, 1]
    assert abs(v @ (m1[:2] - step.fix.position_m[:2])) < 0.01
    assert abs(m1[1] - TRUTH[1]) < 0.1 < 0.7 < abs(m0[1] - TRUTH[1])
    # Exactly the information-form posterior with the Y the step reports, and no more.
    p_ref = np.linalg.inv(np.linalg.inv(p0) + H.T @ y @ H)
    np.testing.assert_allclose(p1, p_ref, rtol=1e-8, atol=1e-12)
    assert p1[0, 0] >= 1.0 / (1.0 / p0[0, 0] + y[0, 0]) * (1 - 1e-12)  # marginal bound
    lam, vec = np.linalg.eigh(y)
    a = np.r_[vec[:, 0], 0.0, 0.0]  # the weakest direction of Y
    np.testing.assert_allclose(a @ np.linalg.inv(p1) @ a - a @ np.linalg.inv(p0) @ a, lam[0],
                               atol=1e-9 * lam[1])
    assert step.nis is not None and step.nis_dof == (2 if form == "joseph" else 1)
    if form == "information":
        # The x variance stays the prior's (1 m^2) to 0.2 %: with P0 = I the reduction is
        # sum_i V_xi^2 lambda_i / (1 + lambda_i), i.e. the range's x share (V_x^2 = 1.3e-3, the
        # line of sight at the prediction is 2 deg off map y) plus the 1e-8 m^-2 of lateral info.
        assert np.array_equal(p0, np.eye(4))
        np.testing.assert_allclose(p0[0, 0] - p1[0, 0], np.sum(vec[0] ** 2 * lam / (1 + lam)), rtol=1e-8)
        assert p0[0, 0] - p1[0, 0] < 2e-3
        assert step.eeclb is not None and step.fix is not None
        np.testing.assert_array_equal(step.fix.covariance_m2, step.eeclb.covariance_m2)
        assert np.linalg.eigvalsh(step.fix.covariance_m2)[1] == pytest.approx(E.SINGULAR_COVARIANCE_M2, rel=1e-9)


def _endfire_lane(k: int, az: float, bounce: bool) -> tuple[int, PathSet, PathSet]:
    stamp = (k + 1) * PERIOD_NS
    pos = np.array([1.6, -70.0 + 1.4 * (k + 1), 1.5])
    extra = [syn.ExtraPath(syn.ground_image(pos), -0.5)] if bounce else []
    dl, ul = syn.path_sets(pos, CFG, stamp_ns=stamp, clock_bias_s=3e-7, extra=extra)
    return stamp, dl, _with_azimuth(ul, az, tuple(range(len(ul))))


@pytest.mark.parametrize("mode", ["eeclb-los", "eeclb-nlos"])
def test_gated_lane_with_every_azimuth_on_or_near_the_boundary_keeps_the_track(mode: str) -> None:
    params = TrackerParams(identification="gated", covariance_mode=mode, prior_stamp_ns=0,
                           prior_mean=[1.6, -70.0, 0.0, 14.0], prior_covariance=np.eye(4))
    tracker = Tracker(CFG, params)
    forms = set()
    for k in range(12):
        stamp, dl, ul = _endfire_lane(k, BOUNDARY if k % 2 == 0 else JUST_BELOW, bounce=True)
        step = tracker.step(stamp, dl, ul)
        assert step.updated and step.identification.in_gate, step.skipped_reason
        assert step.track is not None and _spd(step.track.covariance)
        forms.add(step.update_form)
    assert forms == {"joseph", "information"}
    truth_y = -70.0 + 1.4 * 12
    assert step.track is not None
    assert abs(step.track.state[1] - truth_y) < 0.1 and abs(step.track.state[3] - 14.0) < 0.5


def test_snapshot_at_the_boundary_publishes_the_capped_covariance() -> None:
    tracker = Tracker(CFG, TrackerParams(covariance_mode="snapshot", prior="first-fix"))
    a = tracker.step(*_endfire_lane(7, BOUNDARY, bounce=False))
    b = tracker.step(*_endfire_lane(8, BOUNDARY, bounce=False))
    for s in (a, b):
        # EECLB at the fix, whose azimuth is the boundary: no lateral information; the snapshot
        # is the fix with the capped covariance (the unobserved variance = the cap).
        assert s.updated and s.update_form == "snapshot" and s.eeclb is not None and s.eeclb.information_form
        assert s.track is not None and s.fix is not None and _spd(s.track.covariance)
        np.testing.assert_array_equal(s.track.covariance[:2, :2], s.fix.covariance_m2)
        assert np.linalg.eigvalsh(s.fix.covariance_m2)[1] == pytest.approx(E.SINGULAR_COVARIANCE_M2, rel=1e-9)
        assert s.nis is None and s.nis_dof is None
    assert b.track is not None and b.fix is not None
    np.testing.assert_allclose(b.track.state[3], 14.0, atol=0.05)  # y velocity from the range


def test_first_fix_start_at_the_boundary_then_converges() -> None:
    tracker = Tracker(CFG, TrackerParams(prior="first-fix", identification="gated"))
    steps = [tracker.step(*_endfire_lane(k, BOUNDARY, bounce=False)) for k in range(6)]
    assert steps[0].update_form == "first-fix" and all(s.updated for s in steps)
    assert all(s.update_form in ("joseph", "information") for s in steps[1:])
    last = steps[-1].track
    assert last is not None and _spd(last.covariance)
    assert abs(last.state[1] - (-70.0 + 1.4 * 6)) < 0.05
