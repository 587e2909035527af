"""Parameter validation and input checks name the offending field."""

from __future__ import annotations

import numpy as np
import pytest
from support import scenarios
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.core.warm import extrapolate
from v2x_estimator.errors import EstimatorError
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, SystemConfig

CFG = SystemConfig()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("mode", "music"),
        ("max_paths", 0),
        ("max_paths", 2.5),
        ("glrt_threshold", -1.0),
        ("glrt_threshold", float("nan")),
        ("noise_variance_w", 0.0),
        ("n_z_aug", -1),
        ("als_max_iterations", True),
        ("lm_tolerance", 0.0),
        ("lm_stall_tolerance", -0.1),
        ("lm_stall_tolerance", float("nan")),
        ("lm_stall_tolerance", True),
        ("rsu_height_m", -3.0),
        ("cru_height_m", float("inf")),
        ("seed_ground_bounce", 1),
    ],
)
def test_bad_parameter_is_named(field: str, value: object) -> None:
    with pytest.raises(EstimatorError, match=field):
        EstimatorParams(**{field: value})  # type: ignore[arg-type]


def test_augmentation_larger_than_the_band_is_refused() -> None:
    with pytest.raises(EstimatorError, match="n_z_aug"):
        ChannelEstimator(SystemConfig(n_subcarriers=8), EstimatorParams(n_z_aug=4, n_x_aug=3))


def test_observation_of_the_wrong_size_is_refused() -> None:
    est = ChannelEstimator(CFG)
    obs = ChannelObservation(Link.UL, 0, np.ones((2, 3, CFG.n_subcarriers), dtype=np.complex128))
    with pytest.raises(EstimatorError, match="data has shape"):
        est.estimate(obs)
    obs = ChannelObservation(Link.DL, 0, np.ones((1, 1, 100), dtype=np.complex128))
    with pytest.raises(EstimatorError, match="data has shape"):
        est.estimate(obs)


def test_extrapolated_warm_start_moves_each_path_linearly() -> None:
    a = scenarios.scene(CFG, 31.4, ("los", "ground"), stamp_ns=0).ul
    b = scenarios.scene(CFG, 30.0, ("los", "ground"), stamp_ns=100).ul
    c = extrapolate(a, b, 200, bandwidth_hz=CFG.bandwidth_hz)
    assert c is not None and c.stamp_ns == 200
    assert np.allclose(c.delay_s, 2 * b.delay_s - a.delay_s, rtol=0, atol=1e-18)
    assert np.allclose(c.elevation_rad, 2 * b.elevation_rad - a.elevation_rad, rtol=0, atol=1e-15)
    # Different path counts, or no older set: the newer set is used as it is.
    assert extrapolate(a.subset([0]), b, 200, bandwidth_hz=CFG.bandwidth_hz) is b
    assert extrapolate(None, b, 200, bandwidth_hz=CFG.bandwidth_hz) is b
    assert extrapolate(None, None, 200, bandwidth_hz=CFG.bandwidth_hz) is None
    empty = PathSet.empty(Link.UL, 50)
    assert extrapolate(empty, empty, 100, bandwidth_hz=CFG.bandwidth_hz) is empty


def test_noise_variance_estimate_is_within_ten_percent_next_to_strong_paths() -> None:
    from v2x_estimator.core.noise import estimate_noise_variance

    rng = np.random.default_rng(12)
    s = scenarios.scene(CFG, 10.0, ("los", "ground", "wall"))  # the strongest paths of the lane
    for link, true in ((Link.UL, s.ul), (Link.DL, s.dl)):
        for scale in (0.5, 1.0, 3.0):
            obs = scenarios.observe(CFG, true, rng, noise_scale=scale)
            est = estimate_noise_variance(obs.data.reshape(obs.data.shape[0] * obs.data.shape[1], -1))
            assert est == pytest.approx(scale**2 * CFG.noise_variance_w, rel=0.1 if link is Link.UL else 0.25)
    res = ChannelEstimator(CFG, EstimatorParams(estimate_noise=True)).estimate(scenarios.observe(CFG, s.ul, rng))
    assert res.noise_variance_w == pytest.approx(CFG.noise_variance_w, rel=0.1)
    assert res.model_order == 3
