"""Model-order selection (structured GLRT): no path from pure noise, no miss 20 dB above it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import scenarios
from v2x_estimator.core import separable as sp
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.core.glrt import GroundModel, ground_image
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, SystemConfig

CFG = SystemConfig()
SIGMA2 = CFG.noise_variance_w
#: Over 50 pure-noise draws at most one may gain a path. The expected rate is far lower: one
#: more path lowers the cost by about the largest of ~N Exp(1) variables plus a few
#: (ln 2304 + 3 ~ 11 on the UL) and P(> 25) ~ N e^-22 ~ 1e-6 per draw.
MAX_FALSE_ALARMS = 1


def _noise(link: Link, rng: np.random.Generator) -> ChannelObservation:
    shape = (CFG.n_z, CFG.n_x, CFG.n_subcarriers) if link is Link.UL else (1, 1, CFG.n_subcarriers)
    data = math.sqrt(SIGMA2 / 2) * (rng.standard_normal(shape) + 1j * rng.standard_normal(shape))
    return ChannelObservation(link, 7, data)


@pytest.mark.parametrize("mode", ["ml", "sa-cpd", "periodogram"])
@pytest.mark.parametrize("link", list(Link))
def test_pure_noise_gets_no_path(mode: str, link: Link) -> None:
    rng = np.random.default_rng(100)
    est = ChannelEstimator(CFG, EstimatorParams(mode=mode))
    orders = [est.estimate(_noise(link, rng)).model_order for _ in range(50)]
    assert sum(o > 0 for o in orders) <= MAX_FALSE_ALARMS, orders


def test_noise_residual_cost_is_chi_square_like() -> None:
    """With no path the final cost is ||Y||^2 / sigma^2 ~ Gamma(N, 1): mean N, sd sqrt(N)."""
    rng = np.random.default_rng(4)
    est = ChannelEstimator(CFG)
    costs = np.array([est.estimate(_noise(Link.UL, rng)).cost for _ in range(20)])
    n = CFG.n_z * CFG.n_x * CFG.n_subcarriers
    assert abs(costs.mean() - n) < 4 * math.sqrt(n / 20)


def _single_path(link: Link, snr_db: float, rng: np.random.Generator) -> tuple[ChannelObservation, PathSet]:
    """One path with per-entry SNR |rho|^2 / sigma^2 = snr_db, random delay and direction."""
    tau = rng.uniform(50e-9, 400e-9)
    az, el = rng.uniform(-1.2, 1.2), rng.uniform(-0.8, 0.2)
    gain = math.sqrt(SIGMA2 * 10 ** (snr_db / 10)) * np.exp(1j * rng.uniform(0, 2 * math.pi))
    angles = (az, el) if link is Link.UL else (0.0, 0.0)
    paths = PathSet(link, 9, np.array([tau]), np.array([angles[0]]), np.array([angles[1]]), np.array([gain]))
    return scenarios.observe(CFG, paths, rng), paths


@pytest.mark.parametrize("mode", ["ml", "sa-cpd"])
@pytest.mark.parametrize("link", list(Link))
def test_path_20_db_above_the_noise_is_never_missed(mode: str, link: Link) -> None:
    rng = np.random.default_rng(21)
    est = ChannelEstimator(CFG, EstimatorParams(mode=mode))
    for _ in range(20):
        obs, true = _single_path(link, 20.0, rng)
        res = est.estimate(obs)
        assert res.model_order == 1
        assert abs(res.paths.delay_s[0] - true.delay_s[0]) * CFG.bandwidth_hz < 0.05


def test_second_path_20_db_above_the_noise_is_added_next_to_a_strong_los() -> None:
    rng = np.random.default_rng(8)
    est = ChannelEstimator(CFG)
    los = scenarios.scene(CFG, 20.0, ("los",)).ul
    for _ in range(10):
        _, extra = _single_path(Link.UL, 20.0, rng)
        delay = los.delay_s[0] + 2.0 / CFG.bandwidth_hz + rng.uniform(0, 3) / CFG.bandwidth_hz
        both = PathSet(
            Link.UL,
            0,
            np.array([los.delay_s[0], delay]),
            np.array([los.azimuth_rad[0], extra.azimuth_rad[0]]),
            np.array([los.elevation_rad[0], extra.elevation_rad[0]]),
            np.array([los.gain[0], extra.gain[0]]),
        )
        assert est.estimate(scenarios.observe(CFG, both, rng)).model_order == 2


@pytest.mark.parametrize("distance_m", [10.0, 30.0])
def test_ground_bounce_merged_with_the_los_is_found(distance_m: float) -> None:
    """The bounce is far inside the delay resolution (docs/conventions.md, "Measured facts"); the image-method seed and
    the GLRT still find it on the UL at these ranges."""
    rng = np.random.default_rng(int(distance_m))
    s = scenarios.scene(CFG, distance_m, ("los", "ground"))
    est = ChannelEstimator(CFG)
    for _ in range(5):
        res = est.estimate(scenarios.observe(CFG, s.ul, rng))
        assert res.model_order == 2
        assert np.max(np.abs(res.paths.delay_s - s.ul.delay_s)) < 0.05 / CFG.bandwidth_hz


def test_ground_image_of_the_los_is_the_true_bounce() -> None:
    """Image method from the exact LoS direction reproduces the bounce's delay and direction."""
    from v2x_msgs_py.core.geometry import rotation_matrix

    ground = GroundModel(rotation_matrix(*CFG.rsu_rpy_rad), 10.0, 1.5)
    geom = sp.Geometry.from_config(CFG, Link.UL)
    for d in (8.0, 30.0, 70.0):
        s = scenarios.scene(CFG, d, ("los", "ground"))
        th = sp.from_azel(s.ul.delay_s, s.ul.azimuth_rad, s.ul.elevation_rad, geom)
        seed = ground_image(th[0], ground)
        assert seed is not None
        assert seed == pytest.approx(th[1], abs=1e-12, rel=1e-12)
    # A path looking up has no ground image.
    assert ground_image(np.array([1e-7, 0.5, 0.2]), ground) is None


def test_removal_rise_formula_equals_re_evaluation() -> None:
    from v2x_estimator.core.glrt import removal_rises
    from v2x_estimator.core.separable import Fit

    rng = np.random.default_rng(6)
    s = scenarios.scene(CFG, 30.0, ("los", "ground", "wall"))
    geom = sp.Geometry.from_config(CFG, Link.UL)
    ymat = scenarios.observe(CFG, s.ul, rng).data.reshape(geom.n_spatial, -1)
    th = sp.from_azel(s.ul.delay_s, s.ul.azimuth_rad, s.ul.elevation_rad, geom)
    ev = sp.evaluate(ymat, th, geom, SIGMA2)
    fit = Fit(ev.theta, ev.gains, ev.cost, 0, True, ev.residual)
    ref = [sp.evaluate(ymat, np.delete(th, i, axis=0), geom, SIGMA2).cost - ev.cost for i in range(3)]
    assert removal_rises(fit, geom, SIGMA2) == pytest.approx(ref, rel=1e-6)
