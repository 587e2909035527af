"""The safe warm start (core.warm, docs/estimator.md "Safe warm start"): independent inputs are
estimated as well with the warm start as without, the lane keeps its warm starts, and stray
stamps cost one cold start and nothing more."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2
from support import scenarios
from v2x_estimator.core import separable as sp
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.core.glrt import cell_distance
from v2x_estimator.core.warm import (
    SequentialEstimator,
    cell_separation,
    gof_threshold,
    pair_amplification,
)
from v2x_msgs_py.core import model
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, SystemConfig

CFG = SystemConfig()
GEOM = sp.Geometry.from_config(CFG, Link.UL)


def _z(res_paths: PathSet, true: PathSet) -> list[float]:
    """LoS errors (delay, az, el) over the CRB sd of the true model; the estimated LoS is the
    path nearest the true one in resolution cells."""
    crb = model.crb(true.delay_s, true.azimuth_rad, true.elevation_rad, true.gain, CFG, Link.UL, CFG.noise_variance_w)
    sd = np.sqrt(np.diag(crb)[:3])
    t = sp.from_azel(true.delay_s[:1], true.azimuth_rad[:1], true.elevation_rad[:1], GEOM)[0]
    e = sp.from_azel(res_paths.delay_s, res_paths.azimuth_rad, res_paths.elevation_rad, GEOM)
    j = int(np.argmin([cell_distance(t, row, GEOM) for row in e]))
    err = (
        res_paths.delay_s[j] - true.delay_s[0],
        res_paths.azimuth_rad[j] - true.azimuth_rad[0],
        res_paths.elevation_rad[j] - true.elevation_rad[0],
    )
    return [float(a / b) for a, b in zip(err, sd, strict=True)]


def _run(truths: list[PathSet], seed: int, *, warm_start: bool, params: EstimatorParams | None = None) -> np.ndarray:
    seq = SequentialEstimator(ChannelEstimator(CFG, params), warm_start=warm_start)
    rng = np.random.default_rng(seed)
    return np.array([_z(seq.process(scenarios.observe(CFG, t, rng)).paths, t) for t in truths])


N_INDEPENDENT = 30
#: RMSE/CRB an efficient estimator stays below in 99.9 % of sequences of N_INDEPENDENT draws:
#: sum z^2 ~ chi^2(N) when the errors are Gaussian at the bound.
EFFICIENT_LIMIT = math.sqrt(chi2.ppf(0.999, N_INDEPENDENT) / N_INDEPENDENT)


@pytest.mark.parametrize(("case", "seed"), [("los+far-echo", 3), ("los+ground", 8)])
def test_independent_positions_are_estimated_as_well_warm_as_cold(case: str, seed: int) -> None:
    """Consecutive observations that are not neighbours (a new vehicle each exchange): the
    warm start must not cost accuracy. Both runs see the same noise draws; each RMSE/CRB must
    be within the chi-square 99.9 % range of an efficient estimator, and the warm run's within
    25 % of the cold run's (the two coincide wherever the warm fit is replaced or reaches the
    same optimum)."""
    truths = scenarios.sequence(CFG, case, N_INDEPENDENT, np.random.default_rng([seed, 1]))
    warm = np.sqrt(np.mean(_run(truths, seed, warm_start=True) ** 2, axis=0))
    cold = np.sqrt(np.mean(_run(truths, seed, warm_start=False) ** 2, axis=0))
    assert np.all(cold <= EFFICIENT_LIMIT), cold
    assert np.all(warm <= EFFICIENT_LIMIT), (warm, cold)
    assert np.all(warm <= 1.25 * cold), (warm, cold)
    # (With the warm fit's checks switched off, as before them, these sequences gave RMSE/CRB
    # 24.6 / 11.4 / 6.3 and 4.8 / 4.6 / 6.3.)


def _lane(n: int | None = None) -> list[PathSet]:
    truths = scenarios.sequence(CFG, "lane", 0, np.random.default_rng(0))
    return truths if n is None else truths[:n]


def test_a_lane_sequence_keeps_its_warm_starts() -> None:
    """Neighbouring observations: after the first (cold) exchange the warm fit passes its
    checks nearly always (the degenerate-pair and chi-square checks may each fire now and then:
    at most 5 of the 100 exchanges; the chi-square test alone at 1e-4 would fire on 0.01)."""
    seq = SequentialEstimator(ChannelEstimator(CFG))
    rng = np.random.default_rng(21)
    results = [seq.process(scenarios.observe(CFG, t, rng)) for t in _lane()]
    assert results[0].start == "cold" and results[0].start_reason == "first exchange of the sequence"
    rest = results[1:]
    passed = sum(r.start_reason == "warm fit passed" for r in rest)
    assert sum(r.warm_started for r in rest) >= len(rest) - 5
    assert passed >= len(rest) - 5, [r.start_reason for r in rest if r.start_reason != "warm fit passed"]
    assert all((r.start == "warm") == r.warm_started for r in results)


def _restamped(paths: PathSet, stamp_ns: int) -> PathSet:
    return PathSet(paths.link, stamp_ns, paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain)


def test_a_far_future_stamp_costs_one_cold_start_and_does_not_stop_the_warm_start() -> None:
    """One observation stamped 5000 s ahead, then the normal ones again: the stray one is a
    gap (cold), the next is a stamp going backwards (cold, the sequence restarts there), and
    every later exchange is warm-started again."""
    truths = _lane()[40:56]
    stamps = [t.stamp_ns for t in truths]
    stamps[6] = 5_000 * 10**9
    seq = SequentialEstimator(ChannelEstimator(CFG))
    rng = np.random.default_rng(22)
    results = [seq.process(scenarios.observe(CFG, _restamped(t, s), rng)) for t, s in zip(truths, stamps, strict=True)]
    starts = [r.start for r in results]
    assert starts[6] == "cold" and "stamp gap" in results[6].start_reason
    assert starts[7] == "cold" and "before the previous" in results[7].start_reason
    assert "sequence restarted" in results[7].start_reason
    # Every later exchange gets its warm start (its fit checks decide, no sequence reason) ...
    later = [r.start_reason for r in results[8:]]
    assert all(r == "warm fit passed" or "cold compared" in r for r in later), later
    # ... and keeps it (in the middle of the lane the warm fit passes nearly always).
    assert starts[8:].count("warm") >= 7, later


def test_backwards_duplicate_gap_and_link_change_start_cold_and_restart() -> None:
    truths = _lane()[40:48]
    rng = np.random.default_rng(23)
    est = ChannelEstimator(CFG)
    seq = SequentialEstimator(est)
    obs = [scenarios.observe(CFG, t, rng) for t in truths]
    step = scenarios.SEQUENCE_STEP_NS
    seq.process(obs[0])
    assert seq.process(obs[1]).start == "warm"
    dup = seq.process(ChannelObservation(Link.UL, obs[1].stamp_ns, obs[2].data))
    assert dup.start == "cold" and "duplicate stamp" in dup.start_reason
    assert seq.process(ChannelObservation(Link.UL, obs[1].stamp_ns + step, obs[3].data)).start == "warm"
    back = seq.process(ChannelObservation(Link.UL, obs[0].stamp_ns - step, obs[4].data))
    assert back.start == "cold" and "before the previous" in back.start_reason
    assert seq.process(ChannelObservation(Link.UL, obs[0].stamp_ns, obs[5].data)).start == "warm"
    gap = seq.process(ChannelObservation(Link.UL, obs[0].stamp_ns + 10 * step, obs[6].data))
    assert gap.start == "cold" and "warm_max_gap_s" in gap.start_reason
    dl = scenarios.observe(CFG, scenarios.scene(CFG, 30.0, ("los",), stamp_ns=obs[0].stamp_ns + 11 * step).dl, rng)
    changed = seq.process(dl)
    assert changed.start == "cold" and "link changed" in changed.start_reason
    # warm_start off: always cold, and says so.
    off = SequentialEstimator(est, warm_start=False)
    assert [off.process(o).start_reason for o in obs[:2]] == ["warm start off"] * 2


def test_cell_separation_takes_the_direction_cosines_modulo_two() -> None:
    """u and u -+ 2 are the same phases at lambda/2: the two endfire mirror sides u_x = 0.98
    and -0.98 are 0.04 apart in u_x, i.e. 0.04 N_x / 2 = 0.08 cells on the 4-element axis."""
    a = np.array([1e-7, 0.98, -0.1])
    b = np.array([1e-7, -0.98, -0.1])
    assert cell_separation(a, b, GEOM) == pytest.approx(0.08, rel=1e-9)
    assert cell_distance(a, b, GEOM) == pytest.approx(1.96 * 2, rel=1e-9)  # the plain distance
    c = np.array([1e-7 + 1.0 / CFG.bandwidth_hz, 0.98, -0.1])  # one delay cell later
    assert cell_separation(a, c, GEOM) == pytest.approx(1.0, rel=1e-9)


def test_pair_amplification_tells_cancelling_pairs_from_physical_ones() -> None:
    """Two coincident components whose gains nearly cancel amplify by (|g| + |g|) / |g + g'|;
    a LoS + ground bounce of the image method stays near 1-2; separated paths give 1."""
    los = scenarios.scene(CFG, 30.0, ("los", "ground")).ul
    theta = sp.from_azel(los.delay_s, los.azimuth_rad, los.elevation_rad, GEOM)
    s0 = sp.spatial_factors(theta, GEOM)[0]
    d0 = sp.delay_factors(theta[:, 0], GEOM)[0]
    assert 1.0 <= pair_amplification(los.gain, s0, d0, 0, 1) < 3.0
    twin = np.stack([theta[0], theta[0]])
    s2, d2 = sp.spatial_factors(twin, GEOM)[0], sp.delay_factors(twin[:, 0], GEOM)[0]
    g = np.array([10.0 + 0j, -9.0 + 0j]) * los.gain[0]
    assert pair_amplification(g, s2, d2, 0, 1) == pytest.approx(19.0, rel=1e-9)


def test_gof_threshold_is_the_chi_square_quantile() -> None:
    """2 cost ~ chi^2(2 N - n_par): the median threshold is about N - n_par / 2 - 1/3."""
    n, npar = 2304, 10
    assert gof_threshold(n, npar, 0.5) == pytest.approx(n - npar / 2 - 1 / 3, abs=0.05)
    # white noise alone (no path): the false-alarm rate of the test is the one asked for
    rng = np.random.default_rng(5)
    costs = np.sum(np.abs(rng.standard_normal((4000, n)) + 1j * rng.standard_normal((4000, n))) ** 2, axis=1) / 2
    assert np.mean(costs > gof_threshold(n, 0, 0.05)) == pytest.approx(0.05, abs=0.015)
