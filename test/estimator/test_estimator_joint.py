"""The joint UL/DL estimate of the DL (v2x_estimator.core.joint, ChannelEstimator.estimate_joint):
exact on noise-free data, at the joint model's bound where the DL alone merges paths, DL-only
paths found by the GLRT, the DL-alone estimate kept when the UL paths do not explain the DL,
and the sequence continuing from the DL-alone estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import scenarios
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.core.warm import SequentialEstimator
from v2x_estimator.errors import EstimatorError
from v2x_msgs_py.core import model
from v2x_msgs_py.core.reciprocity import find_tie, wrap_delay
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, SystemConfig

CFG = SystemConfig()
# off by default (docs/estimator.md, "Joint DL"); the range test is its own file (test_range_test.py):
# these cases give the UL paths exactly, which the test, made for estimated UL paths, does not know
JOINT = EstimatorParams(joint_dl=True, joint_dl_range_test=False)
PERIOD = 1.0 / CFG.subcarrier_spacing_hz
BIAS_S = 1.3e-7  # the CRU clock bias of the scenes: s = 2 b


def _scene(distance_m: float, kinds: tuple[str, ...]) -> scenarios.Scene:
    return scenarios.scene(CFG, distance_m, kinds, clock_bias_s=BIAS_S, stamp_ns=5)


def _offset_information(ul: PathSet, scale: complex) -> float:
    """Fisher information of s in the DL model c T(s) with the UL paths known and c unknown:
    the Schur complement of the gain in the one-'path' information of the template,
    2 / sigma^2 (||T'||^2 - |T^H T'|^2 / ||T||^2) |c|^2."""
    k = np.arange(CFG.n_subcarriers)
    t = (ul.gain[:, None] * np.exp(-2j * np.pi * CFG.subcarrier_spacing_hz * np.outer(ul.delay_s, k))).sum(0)
    dt = t * (-2j * np.pi * CFG.subcarrier_spacing_hz * k)
    proj = np.vdot(dt, dt).real - abs(np.vdot(t, dt)) ** 2 / np.vdot(t, t).real
    return float(2.0 / CFG.noise_variance_w * abs(scale) ** 2 * proj)


def test_noise_free_dl_is_recovered_exactly_with_the_ul_paths() -> None:
    sc = _scene(70.0, ("los", "ground", "wall"))
    est = ChannelEstimator(CFG, JOINT)
    obs = scenarios.observe(CFG, sc.dl, None)
    res = est.estimate_joint(obs, sc.ul)
    assert res.joint and res.joint_reason.startswith("joint kept")
    np.testing.assert_allclose(res.paths.delay_s, sc.dl.delay_s, rtol=0, atol=1e-6 / CFG.bandwidth_hz)
    np.testing.assert_allclose(res.paths.gain, sc.dl.gain, rtol=1e-6, atol=0)
    tie = find_tie(res.paths, sc.ul, PERIOD, CFG.bandwidth_hz)
    assert tie is not None and tie.extras.size == 0
    assert abs(float(wrap_delay(tie.offset_s - 2 * BIAS_S, PERIOD))) < 1e-6 / CFG.bandwidth_hz
    assert abs(tie.scale - 1.0) < 1e-6


def test_joint_dl_is_unbiased_at_its_bound_where_the_dl_alone_merges_the_bounce() -> None:
    """LoS + ground bounce 70 m out: the DL alone merges them in one delay cell (biased LoS delay);
    with the UL's paths the DL LoS delay tau_UL + s has the error of s alone, whose variance is
    the joint model's bound with the UL paths known (_offset_information): RMSE / CRB within
    Monte Carlo limits (100 draws: the ratio of an efficient estimator is inside 0.8..1.2 with
    probability > 0.99), mean error within 3 standard errors of zero."""
    sc = _scene(70.0, ("los", "ground"))
    est = ChannelEstimator(CFG, JOINT)
    rng = np.random.default_rng(2024)
    sd = 1.0 / math.sqrt(_offset_information(sc.ul, 1.0))
    err_joint, err_plain = [], []
    for _ in range(100):
        obs = scenarios.observe(CFG, sc.dl, rng)
        plain = est.estimate(obs)
        res = est.estimate_joint(obs, sc.ul, plain)
        assert res.joint
        err_joint.append(float(res.paths.delay_s[0] - sc.dl.delay_s[0]))
        err_plain.append(float(plain.paths.delay_s[0] - sc.dl.delay_s[0]))
    ej, ep = np.array(err_joint), np.array(err_plain)
    ratio = math.sqrt(float(np.mean(ej**2))) / sd
    assert 0.8 < ratio < 1.2, ratio
    assert abs(float(np.mean(ej))) < 3.0 * sd / math.sqrt(ej.size)
    # the DL alone is biased by the merged bounce (its earliest path is the pair's centroid)
    assert abs(float(np.mean(ep))) > 5.0 * abs(float(np.mean(ej))) + 3.0 * sd / math.sqrt(ep.size)


def test_a_dl_only_path_is_added_by_the_glrt() -> None:
    """The UL side information lacks the wall echo the DL sees: the joint fit adds it as an extra
    (free delay and gain) at its delay."""
    sc = _scene(30.0, ("los", "ground", "wall"))
    ul = sc.ul.subset([0, 1])
    est = ChannelEstimator(CFG, JOINT)
    obs = scenarios.observe(CFG, sc.dl, np.random.default_rng(7))
    res = est.estimate_joint(obs, ul)
    assert res.joint and "1 extra" in res.joint_reason
    tie = find_tie(res.paths, ul, PERIOD, CFG.bandwidth_hz)
    assert tie is not None and tie.extras.size == 1
    extra = float(res.paths.delay_s[tie.extras[0]])
    assert abs(extra - sc.dl.delay_s[2]) < 0.05 / CFG.bandwidth_hz


def test_ul_paths_that_do_not_explain_the_dl_leave_the_dl_alone_estimate() -> None:
    """Side information from another geometry (a LoS 40 m away with an echo): the joint fit is
    worse than the DL-alone fit by far more than the GLRT margin, so the DL-alone estimate is
    returned, flagged."""
    sc = _scene(30.0, ("los", "wall"))
    other = scenarios.scene(CFG, 10.0, ("los", "wall2"), clock_bias_s=BIAS_S, stamp_ns=5).ul
    est = ChannelEstimator(CFG, JOINT)
    obs = scenarios.observe(CFG, sc.dl, np.random.default_rng(8))
    plain = est.estimate(obs)
    res = est.estimate_joint(obs, other, plain)
    assert not res.joint and res.joint_reason.startswith("plain kept")
    assert res.paths == plain.paths


def test_switches_and_argument_errors() -> None:
    sc = _scene(30.0, ("los",))
    obs = scenarios.observe(CFG, sc.dl, None)
    off = ChannelEstimator(CFG, EstimatorParams(joint_dl=False)).estimate_joint(obs, sc.ul)
    assert not off.joint and off.joint_reason == "joint_dl off"
    paper = ChannelEstimator(CFG, EstimatorParams(mode="sa-cpd", joint_dl=True)).estimate_joint(obs, sc.ul)
    assert not paper.joint and "mode ml" in paper.joint_reason
    est = ChannelEstimator(CFG, JOINT)
    with pytest.raises(EstimatorError, match="stamp_ns"):
        est.estimate_joint(obs, PathSet(Link.UL, 6, sc.ul.delay_s, sc.ul.azimuth_rad, sc.ul.elevation_rad,
                                        sc.ul.gain))
    with pytest.raises(EstimatorError, match="UL paths"):
        est.estimate_joint(obs, sc.dl)
    with pytest.raises(EstimatorError, match="estimates the DL"):
        est.estimate_joint(scenarios.observe(CFG, sc.ul, None), sc.ul)
    empty = est.estimate_joint(obs, PathSet.empty(Link.UL, 5))
    assert not empty.joint and "no finite path" in empty.joint_reason


def test_the_sequence_continues_from_the_dl_alone_estimates() -> None:
    """Side information changes the published DL paths, not the warm-start chain: a DL sequence
    with the UL paths on some exchanges gives, on the others, exactly the DL-alone results."""
    est = ChannelEstimator(CFG, JOINT)
    rng = np.random.default_rng(4)
    scenes = [scenarios.scene(CFG, 30.0 + 1.4 * k, ("los", "ground"), clock_bias_s=BIAS_S,
                              stamp_ns=k * scenarios.SEQUENCE_STEP_NS) for k in range(6)]
    obs = [ChannelObservation(Link.DL, s.dl.stamp_ns, scenarios.observe(CFG, s.dl, rng).data) for s in scenes]
    alone, mixed = SequentialEstimator(est), SequentialEstimator(est)
    for k, o in enumerate(obs):
        a = alone.process(o)
        m = mixed.process(o, scenes[k].ul if k % 2 == 0 else None)
        if k % 2:
            assert m.paths == a.paths and not m.joint
        else:
            assert m.joint
    assert model.params_per_path(Link.DL) == 3  # the DL path layout the tie relies on
