"""Endfire aliases (core.alias): the lane ends of the default scene lie near the array's endfire,
where u_x and its mirror -u_x differ in phase per element by only 2 pi (1 - |u_x|)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from v2x_estimator.core import alias
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.core.glrt import GroundModel, OrderSettings
from v2x_estimator.core.separable import Geometry, evaluate, from_azel, polish
from v2x_estimator.errors import EstimatorError
from v2x_msgs_py.core import model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.core.geometry import range_azel, rotation_matrix
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, SystemConfig

CFG = SystemConfig()
GEOM = Geometry.from_config(CFG, Link.UL)
S2 = CFG.noise_variance_w
SETTINGS = OrderSettings(
    threshold=25.0,
    max_paths=6,
    lm_max_iterations=50,
    lm_tolerance=1e-3,
    ground=GroundModel(rotation_matrix(*CFG.rsu_rpy_rad), 10.0, 1.5),
    split_delay_s=10e-9,
)


def _los_and_bounce(y_m: float) -> PathSet:
    """LoS and ground bounce of a CRU at (1.6, y, 1.5) m seen by the RSU at (0, 0, 10) m, yaw
    -90 deg (image method, ground z = 0, |Gamma| = 0.45 with phase pi - 0.15), at the link
    budget's amplitude sqrt(P_T/S) lambda / (4 pi L) (isotropic antennas)."""
    rot = rotation_matrix(*CFG.rsu_rpy_rad)
    amp0 = math.sqrt(CFG.tx_power_per_subcarrier_w) * CFG.wavelength_m / (4 * math.pi)
    delay, az, el, gain = [], [], [], []
    for z_m, refl in ((1.5, 1.0 + 0j), (-1.5, 0.45 * np.exp(1j * (math.pi - 0.15)))):
        length_m, a, e = range_azel(np.array([1.6, y_m, z_m]), CFG.rsu_position_m, rot)
        delay.append(length_m / SPEED_OF_LIGHT_MPS)
        az.append(a)
        el.append(e)
        gain.append(refl * amp0 / length_m * np.exp(-2j * math.pi * length_m / CFG.wavelength_m))
    return PathSet(Link.UL, 0, np.array(delay), np.array(az), np.array(el), np.array(gain))


def _observe(paths: PathSet, rng: np.random.Generator | None) -> ChannelObservation:
    data = model.mu(paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain, CFG, Link.UL)
    if rng is not None:
        data = data + math.sqrt(S2 / 2) * (rng.standard_normal(data.shape) + 1j * rng.standard_normal(data.shape))
    return ChannelObservation(Link.UL, 0, data)


def test_alias_threshold_is_one_rayleigh_cell_from_the_mirror() -> None:
    # lambda/2 (kd = pi): the mirror -u is 2 - 2|u| away modulo 2; one cell is 2/N.
    assert alias.alias_threshold(4, math.pi) == pytest.approx(0.75, abs=1e-15)
    assert alias.alias_threshold(2, math.pi) == pytest.approx(0.5, abs=1e-15)
    # Spacing lambda/4 (kd = pi/2, period 4): the threshold 1.5 is outside the visible range.
    assert alias.alias_threshold(4, math.pi / 2) == math.inf
    assert alias.alias_threshold(1, math.pi) == math.inf
    # The lane end: true LoS at y = 53 m is past it on the horizontal axis, not the vertical.
    los = _los_and_bounce(53.0)
    theta = from_azel(los.delay_s, los.azimuth_rad, los.elevation_rad, GEOM)
    assert abs(theta[0, 1]) > alias.alias_threshold(CFG.n_x) and abs(theta[0, 2]) < alias.alias_threshold(CFG.n_z)
    # The mirror's per-element phase differs by 2 pi (1 - |u_x|) modulo 2 pi, under 0.1 rad here.
    dphi = (math.pi * (theta[0, 1] - (-theta[0, 1]))) % (2 * math.pi)
    assert min(dphi, 2 * math.pi - dphi) == pytest.approx(2 * math.pi * (1 - abs(theta[0, 1])), rel=1e-12)
    assert 2 * math.pi * (1 - abs(theta[0, 1])) < 0.1


@pytest.mark.parametrize("y_m", [-53.0, 53.0])
def test_wrong_side_warm_start_comes_back(y_m: float) -> None:
    true = _los_and_bounce(y_m)
    obs = _observe(true, np.random.default_rng(11))
    mirrored = PathSet(Link.UL, 0, true.delay_s, -true.azimuth_rad, true.elevation_rad, true.gain)
    est = ChannelEstimator(CFG, EstimatorParams(rsu_height_m=10.0, cru_height_m=1.5))
    res = est.estimate(obs, warm_start=mirrored)
    los = int(np.argmin(res.paths.delay_s))
    assert np.sign(res.paths.azimuth_rad[los]) == np.sign(true.azimuth_rad[0])
    ux = math.cos(res.paths.elevation_rad[los]) * math.sin(res.paths.azimuth_rad[los])
    ux_true = math.cos(true.elevation_rad[0]) * math.sin(true.azimuth_rad[0])
    assert abs(ux - ux_true) < 0.01  # the unresolved bounce biases the pair (module doc of core.alias)


def test_cold_start_sign_at_the_lane_ends_is_the_likelihoods() -> None:
    # 30 draws at |y| = 50..70 m (both ends), LoS + ground bounce at the link budget (isotropic
    # antennas). The LoS alone would have sd(u_x) ~ 1e-4 against a distance 1 - |u_x| ~
    # 0.008-0.015 to the alias line, but the bounce, 0.4-0.7 ns behind it and opposite in phase,
    # makes the two-path fit ambiguous: a fit on the wrong side can cost no more than the truth.
    # So the sign is right in all but a rare draw, and every wrong-sign fit is an ML-equivalent
    # one (cost within 10 sigma^2 of the cost at the true parameters), never a basin the polish
    # could not leave (that would cost >> 100 sigma^2 at these SNRs).
    est = ChannelEstimator(CFG, EstimatorParams(rsu_height_m=10.0, cru_height_m=1.5))
    rng = np.random.default_rng(2026)
    ys = [s * d for d in (50.0, 55.0, 60.0, 65.0, 70.0) for s in (-1.0, 1.0)]
    wrong = 0
    for draw in range(30):
        true = _los_and_bounce(ys[draw % len(ys)])
        obs = _observe(true, rng)
        res = est.estimate(obs)
        los = int(np.argmin(res.paths.delay_s))
        if np.sign(res.paths.azimuth_rad[los]) != np.sign(true.azimuth_rad[0]):
            wrong += 1
            theta_t = from_azel(true.delay_s, true.azimuth_rad, true.elevation_rad, GEOM)
            cost_true = evaluate(obs.data.reshape(GEOM.n_spatial, -1), theta_t, GEOM, S2).cost
            assert res.cost <= cost_true + 10.0
    assert wrong <= 2


def test_mirror_candidate_recovers_the_right_side() -> None:
    # Noise-free LoS + bounce at y = +53 m; the fit handed in has both paths mirrored and
    # unpolished. The mirrored candidate of the LoS (its bounce follows the image) polishes to
    # the truth: cost ~0 (noise-free), far below the handed-in fit's.
    true = _los_and_bounce(53.0)
    ymat = _observe(true, None).data.reshape(GEOM.n_spatial, -1)
    theta_t = from_azel(true.delay_s, true.azimuth_rad, true.elevation_rad, GEOM)
    wrong = theta_t.copy()
    wrong[:, 1] *= -1.0
    ev = evaluate(ymat, wrong, GEOM, S2)
    start = polish(ymat, wrong, GEOM, S2, max_iterations=0, tolerance=1e-3)
    assert start.cost == pytest.approx(ev.cost)
    fit, n_iter = alias.mirror_candidates(ymat, start, GEOM, S2, SETTINGS)
    assert n_iter > 0
    assert fit.cost < 1e-6 * ev.cost
    assert np.all(np.sign(fit.theta[:, 1]) == np.sign(theta_t[:, 1]))


def test_invisible_path_goes_to_the_cheaper_side() -> None:
    # Noise-free data of one path on the -u_x side near endfire; the fit has it at u_x = +0.995
    # (outside the visible disk with u_z = -0.15, nearer the + edge than the - edge in phase).
    az, el = -math.radians(89.0), math.asin(-0.15)
    true = PathSet(Link.UL, 0, np.array([180e-9]), np.array([az]), np.array([el]), np.array([3e-6 + 1e-6j]))
    ymat = _observe(true, None).data.reshape(GEOM.n_spatial, -1)
    theta = np.array([[180e-9, 0.995, -0.15]])
    ev = evaluate(ymat, theta, GEOM, S2)
    fit = polish(ymat, theta, GEOM, S2, max_iterations=0, tolerance=1e-3)
    out = alias.visible_representative(ymat, fit, GEOM, S2)
    ux, uz = out.theta[0, 1], out.theta[0, 2]
    assert ux < 0.0 and math.hypot(ux, uz) <= 1.0
    # Its cost is that of the reported point, and lower than the + edge's.
    plus = evaluate(ymat, np.array([[180e-9, math.sqrt(1 - 0.15**2) * (1 - 1e-12), -0.15]]), GEOM, S2).cost
    assert out.cost == pytest.approx(evaluate(ymat, out.theta, GEOM, S2).cost, rel=1e-12)
    assert out.cost < plus and out.cost < ev.cost
    # A visible path is left as it is.
    same = alias.visible_representative(ymat, out, GEOM, S2)
    assert np.array_equal(same.theta, out.theta) and same.cost == out.cost


def test_endfire_mirror_flag_is_validated() -> None:
    with pytest.raises(EstimatorError, match="endfire_mirror"):
        EstimatorParams(endfire_mirror=1)  # type: ignore[arg-type]
    res = ChannelEstimator(CFG, EstimatorParams(endfire_mirror=True)).estimate(
        _observe(_los_and_bounce(-60.0), np.random.default_rng(5))
    )
    assert np.sign(res.paths.azimuth_rad[int(np.argmin(res.paths.delay_s))]) > 0
