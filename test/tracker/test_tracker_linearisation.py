"""The EECLB's linearisation point (docs/tracker.md, "Linearisation point"): the angular
derivatives at the estimate (the paper's plug-in) or at the position the bound is evaluated at
(``angles_at="position"``), and the iterated update (``relinearise_updates``).

Geometry of the default scene: RSU at (0, 0, 10) m, yaw -90 deg; the lane at x = 1.6 m runs along
the array's horizontal axis, so at y = -60 m the CRU is 88.5 deg off boresight (near endfire).
"""

from __future__ import annotations

import numpy as np
import pytest
from support import synthetic as syn
from v2x_msgs_py.core import geometry
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core import eeclb as E
from v2x_tracker.core import kalman
from v2x_tracker.core.filters import KalmanFilter
from v2x_tracker.core.fix import rsu_rotation
from v2x_tracker.core.identify import identify_los
from v2x_tracker.core.measurement import EeclbCovariance
from v2x_tracker.core.tracker import Tracker, TrackerParams
from v2x_tracker.errors import TrackerError

CFG = SystemConfig()
PERIOD_NS = 100_000_000


def _moved(ul: PathSet, az: float, el: float) -> PathSet:
    """The UL path set with the LoS (index 0) at other angles (delays and gains kept)."""
    a, e = np.array(ul.azimuth_rad), np.array(ul.elevation_rad)
    a[0], e[0] = az, el
    return PathSet(Link.UL, ul.stamp_ns, ul.delay_s, a, e, ul.gain)


def _whitened(y: np.ndarray, r_ref: np.ndarray) -> np.ndarray:
    ell = np.linalg.cholesky(r_ref)
    return np.asarray(ell.T @ y @ ell)


def test_angles_at_position_is_the_plug_in_at_the_positions_angles() -> None:
    """One path: with ``position`` the bound is the plug-in EECLB of the same estimate moved to the
    angles of the evaluation point (the angles enter only through G = d(u_x, u_z)/d(az, el))."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        truth = np.array([rng.uniform(-20, 20), rng.uniform(-60, 60), 1.5])
        pred = truth + np.r_[rng.normal(size=2) * 0.7, 0.0]
        dl, ul = syn.path_sets(truth, CFG, clock_bias_s=1e-7)
        res = E.eeclb_detail(dl, ul, 0, 0, pred, CFG, angles_at="position")
        _, az_p, el_p = geometry.range_azel(pred, CFG.rsu_position, rsu_rotation(CFG))
        ref = E.eeclb_detail(dl, _moved(ul, az_p, el_p), 0, 0, pred, CFG)
        assert res.well_posed and ref.well_posed and res.angles_from_prediction and not ref.angles_from_prediction
        np.testing.assert_allclose(res.channel_fim, ref.channel_fim, rtol=1e-12, atol=0.0)
        np.testing.assert_allclose(_whitened(res.information_m2inv, ref.covariance_m2), np.eye(2), atol=1e-9)


@pytest.mark.parametrize("mode", ["los", "nlos", "joint"])
def test_angles_at_position_equals_the_plug_in_where_the_position_has_the_estimated_angles(mode: str) -> None:
    """Evaluated at a position in the estimate's direction (the fix, the prediction on the same ray),
    ``position`` and ``estimate`` are the same bound, in every mode (the in-cell paths stay the
    estimates)."""
    rng = np.random.default_rng(12)
    for _ in range(5):
        truth = np.array([rng.uniform(-20, 20), rng.uniform(-60, 60), 1.5])
        dl, ul = syn.path_sets(truth, CFG, clock_bias_s=1e-7, extra=[syn.ExtraPath(syn.ground_image(truth), -0.5)])
        az, el = float(ul.azimuth_rad[0]) + rng.normal() * 0.01, float(ul.elevation_rad[0]) + rng.normal() * 0.01
        ul = _moved(ul, az, el)
        u = geometry.direction_local(float(ul.azimuth_rad[0]), float(ul.elevation_rad[0]))
        on_ray = CFG.rsu_position + rng.uniform(20.0, 60.0) * (rsu_rotation(CFG) @ np.ravel(u))
        res = E.eeclb_detail(dl, ul, 0, 0, on_ray, CFG, mode=mode, angles_at="position")  # type: ignore[arg-type]
        ref = E.eeclb_detail(dl, ul, 0, 0, on_ray, CFG, mode=mode)  # type: ignore[arg-type]
        assert res.well_posed and ref.well_posed
        np.testing.assert_allclose(res.channel_fim, ref.channel_fim, rtol=1e-8,
                                   atol=1e-10 * float(np.max(np.abs(ref.channel_fim))))


def test_angles_at_position_does_not_depend_on_the_estimated_angles() -> None:
    """One path: the information of the spatial frequencies (u_x, u_z) does not depend on the
    angles, so with ``position`` two estimates that differ only in their angles (one 1.3 deg
    from endfire, one 0.06 deg) give the same position information; the plug-in gives the
    estimate nearer the axis far less lateral information (the cos^2(az_hat) of the module
    docstring of v2x_tracker.core.eeclb)."""
    truth = np.array([1.6, -60.0, 1.5])
    dl, ul = syn.path_sets(truth, CFG)
    _, az0, el0 = geometry.range_azel(truth, CFG.rsu_position, rsu_rotation(CFG))
    sign = np.sign(az0)
    near = _moved(ul, sign * (np.pi / 2 - 1e-3), el0)  # 0.06 deg from endfire
    far = _moved(ul, az0, el0)  # the truth's azimuth, 1.5 deg from endfire
    a = E.eeclb_detail(dl, near, 0, 0, truth, CFG, angles_at="position")
    b = E.eeclb_detail(dl, far, 0, 0, truth, CFG, angles_at="position")
    assert a.well_posed and b.well_posed and not b.information_form
    np.testing.assert_allclose(_whitened(a.information_m2inv, b.covariance_m2), np.eye(2), atol=1e-8)
    plug_near = E.eeclb_detail(dl, near, 0, 0, truth, CFG)
    plug_far = E.eeclb_detail(dl, far, 0, 0, truth, CFG)
    np.testing.assert_allclose(plug_far.information_m2inv, b.information_m2inv, rtol=1e-9)  # same point
    # The lateral information (across the range direction, the smaller eigenvalue of Y) of the
    # plug-in at az_hat scales with cos^2(az_hat).
    ratio = np.linalg.eigvalsh(plug_near.information_m2inv)[0] / np.linalg.eigvalsh(plug_far.information_m2inv)[0]
    np.testing.assert_allclose(ratio, (np.cos(near.azimuth_rad[0]) / np.cos(az0)) ** 2, rtol=0.05)
    assert ratio < 0.01


def test_angles_at_rejects_an_unknown_choice() -> None:
    dl, ul = syn.path_sets(np.array([3.0, -20.0, 1.5]), CFG)
    with pytest.raises(TrackerError, match="angles_at='prediction'"):
        E.eeclb_detail(dl, ul, 0, 0, np.array([3.0, -20.0, 1.5]), CFG, angles_at="prediction")  # type: ignore[arg-type]


@pytest.mark.parametrize(("name", "value"), [("eeclb_angles", "fix"), ("relinearise_updates", -1),
                                             ("relinearise_updates", 1.5), ("relinearise_updates", True)])
def test_tracker_params_name_the_bad_field(name: str, value: object) -> None:
    with pytest.raises(TrackerError, match=name):
        TrackerParams(**{name: value})  # type: ignore[arg-type]


def _lane_exchange(k: int, rng: np.random.Generator) -> tuple[int, PathSet, PathSet]:
    pos = np.array([1.6, -62.0 + 1.4 * k, 1.5])
    dl, ul = syn.path_sets(pos, CFG, stamp_ns=(k + 1) * PERIOD_NS, clock_bias_s=2e-7,
                           extra=[syn.ExtraPath(syn.ground_image(pos), -0.5)])
    ul = PathSet(Link.UL, ul.stamp_ns, ul.delay_s + rng.normal(size=len(ul)) * 0.05e-9,
                 ul.azimuth_rad + rng.normal(size=len(ul)) * 0.01, ul.elevation_rad + rng.normal(size=len(ul)) * 0.01,
                 ul.gain)
    return (k + 1) * PERIOD_NS, dl, ul


def _params(**kw: object) -> TrackerParams:
    base: dict[str, object] = dict(identification="gated", covariance_mode="eeclb-joint", prior_stamp_ns=0,
                                   prior_mean=[2.2, -62.5, 0.3, 14.0], prior_covariance=np.eye(4))
    base.update(kw)
    return TrackerParams(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize("angles_at", ["estimate", "position"])
def test_iterated_update_is_the_update_with_the_eeclb_at_the_posterior(angles_at: str) -> None:
    """relinearise_updates = 1: the update from the prediction with the EECLB evaluated at the
    posterior of the update with the EECLB at the prediction (computed here step by step from
    the components)."""
    rng = np.random.default_rng(5)
    params = _params(eeclb_angles=angles_at, relinearise_updates=1)
    tracker = Tracker(CFG, params)
    source = EeclbCovariance(CFG, "joint", None, angles_at)  # type: ignore[arg-type]
    m, p, t_prev = np.array(params.prior_mean), np.array(params.prior_covariance), 0
    for k in range(6):
        stamp, dl, ul = _lane_exchange(k, rng)
        step = tracker.step(stamp, dl, ul)
        m_pred, p_pred = kalman.predict(m, p, (stamp - t_prev) / 1e9, params.sigma_a_mps2, params.predict_step_s)
        ident = identify_los(dl, ul, method="gated", prediction=(m_pred, p_pred), cfg=CFG,
                             gate_probability=params.gate_probability, antenna_height_m=1.5,
                             gate_floor_std=params.gate_floor_std, selection="earliest", fold_aliases=True)
        assert ident.found and step.updated and step.fix is not None and step.track is not None
        z = step.fix.position_m[:2]
        first = source.measure(dl, ul, ident, np.array([m_pred[0], m_pred[1], 1.5]), k)
        post = KalmanFilter().update((m_pred, p_pred), stamp, z, first, None)
        again = source.measure(dl, ul, ident, np.array([post.mean[0], post.mean[1], 1.5]), k)
        post = KalmanFilter().update((m_pred, p_pred), stamp, z, again, None)
        np.testing.assert_allclose(step.track.state, post.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(step.track.covariance, post.covariance, rtol=1e-10, atol=1e-14)
        np.testing.assert_array_equal(step.fix.covariance_m2, again.covariance_m2)  # the R_k used
        m, p, t_prev = post.mean, post.covariance, stamp


def test_relinearise_changes_nothing_with_a_given_covariance() -> None:
    """A given R does not depend on the position: the iterated update is the plain one, bit for bit."""
    rng = np.random.default_rng(8)
    lane = [_lane_exchange(k, rng) for k in range(5)]
    r = np.array([[2.0, 0.3], [0.3, 0.5]])
    a = Tracker(CFG, _params(covariance_mode="fixed", fixed_covariance_m2=r))
    b = Tracker(CFG, _params(covariance_mode="fixed", fixed_covariance_m2=r, relinearise_updates=3))
    for stamp, dl, ul in lane:
        sa, sb = a.step(stamp, dl, ul), b.step(stamp, dl, ul)
        assert sa.track is not None and sb.track is not None
        np.testing.assert_array_equal(sa.track.state, sb.track.state)
        np.testing.assert_array_equal(sa.track.covariance, sb.track.covariance)


def test_relinearise_zero_and_estimate_are_the_paper_tracker() -> None:
    """The defaults (``estimate``, 0) are the tracker as it was: the same steps as a tracker whose
    parameters do not name the two settings."""
    rng = np.random.default_rng(9)
    lane = [_lane_exchange(k, rng) for k in range(5)]
    a = Tracker(CFG, _params())
    b = Tracker(CFG, _params(eeclb_angles="estimate", relinearise_updates=0))
    for stamp, dl, ul in lane:
        sa, sb = a.step(stamp, dl, ul), b.step(stamp, dl, ul)
        assert sa.track is not None and sb.track is not None
        np.testing.assert_array_equal(sa.track.state, sb.track.state)


def test_native_information_mapped_by_g_is_the_information_in_the_angles() -> None:
    """The Schur complement commutes with a reparametrisation of the kept parameters: the LoS's
    (tau, az, el) information with the nuisance removed equals M^T J_native M, M the Jacobian of
    (tau, u_x, u_z) in (tau, az, el), at any angles (what the iterated update reuses,
    v2x_tracker.core.eeclb.EeclbTerms); compared whitened by the direct one."""
    from v2x_tracker.core import nuisance

    rng = np.random.default_rng(21)
    sigma2 = CFG.noise_variance_w
    for _ in range(6):
        truth = np.array([rng.uniform(-20, 20), rng.uniform(-60, 60), 1.5])
        wall = truth + np.array([rng.uniform(5, 15), rng.uniform(-5, 5), 0.0])
        _, ul = syn.path_sets(truth, CFG, extra=[syn.ExtraPath(syn.ground_image(truth), -0.5),
                                                 syn.ExtraPath(tuple(wall), 0.3)])
        idx = np.arange(len(ul))
        native = nuisance.los_information(ul, idx, CFG, sigma2, native=True)
        for az, el in ((rng.uniform(-1.4, 1.4), rng.uniform(-0.6, 0.0)), (np.pi / 2 - 1e-3, -0.1)):
            direct = nuisance.los_information(ul, idx, CFG, sigma2, (az, el))
            mapped = E._native_to_angles(native, az, el)
            ell = np.linalg.cholesky(np.linalg.inv(direct[[0, 2]][:, [0, 2]]))  # tau and el: well conditioned
            np.testing.assert_allclose(ell.T @ mapped[[0, 2]][:, [0, 2]] @ ell, np.eye(2), atol=1e-7)
            np.testing.assert_allclose(mapped, direct, rtol=1e-7, atol=1e-9 * float(np.max(np.abs(direct))))
    with pytest.raises(ValueError, match="native"):
        nuisance.los_information(ul, idx[:1], CFG, sigma2, native=True)
