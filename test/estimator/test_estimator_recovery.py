"""Noise-free recovery in both modes, and the behaviour of warm starts and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import scenarios
from v2x_estimator.core import cpd
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.errors import EstimatorError
from v2x_msgs_py.types import Link, PathSet, SystemConfig

CFG = SystemConfig()
REL = 1e-6


def _assert_recovered(est: PathSet, true: PathSet) -> None:
    assert len(est) == len(true)
    order = np.argsort(true.delay_s)
    t = true.subset(order)
    assert est.link == t.link and est.stamp_ns == t.stamp_ns
    assert np.all(np.abs(est.delay_s - t.delay_s) <= REL * np.abs(t.delay_s))
    if t.link is Link.UL:
        # Angles: 1e-6 relative to a radian (az near +-90 deg makes a relative-to-value test meaningless).
        assert np.max(np.abs(est.azimuth_rad - t.azimuth_rad)) <= REL
        assert np.max(np.abs(est.elevation_rad - t.elevation_rad)) <= REL
    else:
        assert np.all(est.azimuth_rad == 0.0) and np.all(est.elevation_rad == 0.0)
    assert np.all(np.abs(est.gain - t.gain) <= REL * np.abs(t.gain))


SCENES = [
    (10.0, ("los",)),
    (30.0, ("los", "wall")),
    (30.0, ("los", "ground")),
    (50.0, ("los", "ground", "wall")),
]


#: Which paths an estimator can see depends on the noise level it is told. sa-cpd's starting
#: rank counts singular values above the noise edge; a ground bounce 2-3 ns behind the LoS is
#: below that edge at the link budget (on the DL 8.5 sigma vs 48 sigma at 30 m), and on the DL
#: beyond ~40 m it lowers the ML cost by less than the GLRT threshold (about 4 sigma^2 at 50 m).
#: Those cases tell the estimator that the noise is 40 dB weaker than the link budget's, so that
#: every path of these noise-free inputs is detectable; the UL ml case uses the real level.
NOISE_SCALE = {("ml", Link.UL): 1.0, ("ml", Link.DL): 1e-8, ("sa-cpd", Link.UL): 1e-8, ("sa-cpd", Link.DL): 1e-8}


@pytest.mark.parametrize("mode", ["ml", "sa-cpd"])
@pytest.mark.parametrize("link", list(Link))
@pytest.mark.parametrize(("distance_m", "kinds"), SCENES)
def test_noise_free_observation_is_recovered(mode: str, link: Link, distance_m: float, kinds: tuple[str, ...]) -> None:
    s = scenarios.scene(CFG, distance_m, kinds, stamp_ns=123_456_789)
    true = s.ul if link is Link.UL else s.dl
    obs = scenarios.observe(CFG, true, None)
    sigma2 = CFG.noise_variance_w * NOISE_SCALE[(mode, link)]
    res = ChannelEstimator(CFG, EstimatorParams(mode=mode, noise_variance_w=sigma2)).estimate(obs)
    _assert_recovered(res.paths, true)
    assert res.model_order == len(true)
    assert res.cost * sigma2 / CFG.noise_variance_w < 1e-3  # residual far below the real noise


@pytest.mark.parametrize("link", list(Link))
@pytest.mark.parametrize(
    ("mode", "distance_m", "kinds"),
    [
        ("ml", 10.0, ("los",)),
        ("ml", 30.0, ("los", "wall")),
        ("ml", 10.0, ("los", "ground")),
        ("sa-cpd", 10.0, ("los",)),
        ("sa-cpd", 30.0, ("los", "wall")),
    ],
)
def test_detectable_paths_are_recovered_at_the_link_budget_noise_level(
    mode: str, link: Link, distance_m: float, kinds: tuple[str, ...]
) -> None:
    s = scenarios.scene(CFG, distance_m, kinds)
    true = s.ul if link is Link.UL else s.dl
    res = ChannelEstimator(CFG, EstimatorParams(mode=mode)).estimate(scenarios.observe(CFG, true, None))
    _assert_recovered(res.paths, true)


def test_sa_tensor_holds_the_augmented_steering_vectors() -> None:
    """The paper's spatial augmentation: a path contributes
    (a_z kron d[:n_z'+1]) o (a_x kron d[:n_x'+1]) o d[:V] to the augmented tensor."""
    s = scenarios.scene(CFG, 20.0, ("los",))
    obs = scenarios.observe(CFG, s.ul, None)
    nz, nx = 2, 1
    t = cpd.augment(obs.data, nz, nx)
    v = CFG.n_subcarriers - nz - nx
    assert t.shape == (CFG.n_z * (nz + 1), CFG.n_x * (nx + 1), v)
    from v2x_msgs_py.core import model

    az = model.steering_z(s.ul.elevation_rad, CFG)[0]
    ax = model.steering_x(s.ul.azimuth_rad, s.ul.elevation_rad, CFG)[0]
    d = model.delay_response(s.ul.delay_s, CFG)[0]
    ref = s.ul.gain[0] * np.einsum("i,j,k->ijk", np.kron(az, d[: nz + 1]), np.kron(ax, d[: nx + 1]), d[:v])
    assert np.max(np.abs(t - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_same_input_gives_bit_identical_output() -> None:
    rng = np.random.default_rng(11)
    s = scenarios.scene(CFG, 40.0, ("los", "ground", "wall"))
    obs = scenarios.observe(CFG, s.ul, rng)
    a = ChannelEstimator(CFG).estimate(obs)
    b = ChannelEstimator(CFG).estimate(obs)
    assert a.paths == b.paths and a.cost == b.cost and a.n_iterations == b.n_iterations


def test_warm_start_reaches_the_cold_optimum_and_is_validated() -> None:
    rng = np.random.default_rng(5)
    est = ChannelEstimator(CFG)
    prev = scenarios.scene(CFG, 31.4, ("los", "ground"), stamp_ns=0)
    now = scenarios.scene(CFG, 30.0, ("los", "ground"), stamp_ns=100_000_000)
    obs = scenarios.observe(CFG, now.ul, rng)
    cold = est.estimate(obs)
    warm = est.estimate(obs, warm_start=prev.ul)
    assert warm.warm_started and warm.model_order == cold.model_order == 2
    # Same optimum: the costs agree to far below one sigma^2.
    assert abs(warm.cost - cold.cost) < 1e-2
    assert np.max(np.abs(warm.paths.delay_s - cold.paths.delay_s)) < 1e-12
    with pytest.raises(EstimatorError, match="warm_start.link"):
        est.estimate(obs, warm_start=prev.dl)


def test_result_is_sorted_by_delay_with_the_observation_stamp() -> None:
    rng = np.random.default_rng(2)
    s = scenarios.scene(CFG, 45.0, ("wall", "los", "ground"), stamp_ns=42)
    for link, true in ((Link.UL, s.ul), (Link.DL, s.dl)):
        res = ChannelEstimator(CFG).estimate(scenarios.observe(CFG, true, rng))
        assert res.paths.stamp_ns == 42 and res.paths.link is link
        assert np.all(np.diff(res.paths.delay_s) >= 0)
        assert res.model_order == len(res.paths)
        assert math.isfinite(res.cost) and res.n_iterations >= 1


def test_periodogram_baseline_finds_an_on_grid_path_exactly() -> None:
    """A path on the 4x zero-padded DFT grid is the grid's peak: delay m / (4 S df), phase steps
    2 pi i / (4 N) (u = phase / kd)."""
    from v2x_estimator.core import separable as sp

    geom = sp.Geometry.from_config(CFG, Link.UL)
    tau = 37 / (4 * CFG.n_subcarriers * CFG.subcarrier_spacing_hz)
    ux = (2 * math.pi * 13 / (4 * CFG.n_x)) / geom.kd_x - 2 * math.pi / geom.kd_x
    uz = (2 * math.pi * 1 / (4 * CFG.n_z)) / geom.kd_z
    _, az, el = sp.to_azel(np.array([[tau, ux, uz]]), geom)
    true = PathSet(Link.UL, 5, np.array([tau]), az, el, np.array([3e-6 + 1e-6j]))
    res = ChannelEstimator(CFG, EstimatorParams(mode="periodogram")).estimate(scenarios.observe(CFG, true, None))
    assert res.model_order == 1
    assert res.paths.delay_s[0] == pytest.approx(tau, rel=1e-12)
    assert res.paths.azimuth_rad[0] == pytest.approx(az[0], abs=1e-9)
    assert res.paths.elevation_rad[0] == pytest.approx(el[0], abs=1e-9)
    assert abs(res.paths.gain[0] - true.gain[0]) < 1e-9 * abs(true.gain[0])
