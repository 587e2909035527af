"""The joint DL's range test (v2x_estimator.core.range_test; docs/estimator.md, "The range test"):
the one-path merge bias against closed forms, the predicted MSEs against their composition from
independently computed bounds, and the decisions it exists for (joint near the RSU, where the UL
resolves the ground bounce the DL merges; the DL alone where the UL's LoS delay is poorly
determined or the UL has nothing to add)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import scenarios
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.core.glrt import GroundModel, ground_image
from v2x_estimator.core.range_test import merge_bias_s, range_test
from v2x_msgs_py.core import model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.core.geometry import rotation_matrix
from v2x_msgs_py.types import Link, PathSet, SystemConfig

CFG = SystemConfig()
GROUND = GroundModel(rotation_matrix(*CFG.rsu_rpy_rad), 10.0, 1.5)  # the scenes' heights
C = SPEED_OF_LIGHT_MPS
W = CFG.bandwidth_hz


def _merged_dl(sc: scenarios.Scene) -> PathSet:
    """The DL alone's picture of LoS + bounce: one path at their pseudo-true delay."""
    bias = merge_bias_s(float(sc.dl.delay_s[0]), complex(sc.dl.gain[0]), float(sc.dl.delay_s[1]),
                        complex(sc.dl.gain[1]), CFG)
    return PathSet(Link.DL, sc.dl.stamp_ns, np.array([sc.dl.delay_s[0] + bias]), np.zeros(1), np.zeros(1),
                   np.array([sc.dl.gain.sum()]))


def test_merge_bias_of_two_equal_paths_is_half_their_separation() -> None:
    """Equal gains: the one-path fit is symmetric about the midpoint (search tolerance 1e-6 / W)."""
    for sep in (0.02, 0.1, 0.3):
        b = merge_bias_s(1e-7, 1.0 + 0.5j, 1e-7 + sep / W, 1.0 + 0.5j, CFG)
        assert abs(b - 0.5 * sep / W) < 2e-6 / W


def test_merge_bias_of_a_weak_close_echo_is_its_amplitude_weighted_centroid() -> None:
    """rho_0 d(tau_0) (1 + g d(Delta)) with g real: ln(1 + g e^{-jx}) = ln(1 + g) - j x g / (1 + g)
    + O(x^2) (real) + O(x^3), x = 2 pi df k Delta <= 2 pi Delta W, so the fit's delay is
    tau_0 + Delta g / (1 + g) to relative O(x_max^2) = 4e-3 at Delta = 0.01 / W (tolerance 1 %);
    the sign of g sets the side."""
    delta = 0.01 / W
    for g in (0.35, -0.35, 0.8):
        b = merge_bias_s(2e-7, 0.7, 2e-7 + delta, 0.7 * g, CFG)
        assert b == pytest.approx(delta * g / (1.0 + g), rel=1e-2)


def test_predicted_mses_are_composed_of_the_bounds() -> None:
    """joint = c^2/4 (4 v_U + v_s), DL alone = c^2/4 (v_U + b^2 + v_P): v_U from the inverse of the
    (u-parametrised) UL FIM of the two paths, v_s = v_P the one-path DL closed form, b the merge
    bias. The 2-path FIM at 14 m is well conditioned (scaled condition < 1e8): relative 1e-6."""
    sc = scenarios.scene(CFG, 14.0, ("los", "ground"))
    dl = _merged_dl(sc)
    t = range_test(sc.ul, dl, CFG, CFG.noise_variance_w, GROUND)
    assert t is not None
    grad = np.tile([1.0, 0.0, 1.0], (2, 1))
    fim = model.fisher_information(sc.ul.delay_s, sc.ul.azimuth_rad, sc.ul.elevation_rad, sc.ul.gain, CFG, Link.UL,
                                   CFG.noise_variance_w, angle_jacobian=grad)
    v_u = float(np.linalg.inv(fim)[0, 0])
    v_s = 1.0 / float(model.single_path_information(float(dl.delay_s[0]), 0.0, 0.0, complex(dl.gain[0]), CFG, Link.DL,
                                                    CFG.noise_variance_w)[0, 0])
    b = merge_bias_s(float(sc.ul.delay_s[0]), complex(sc.ul.gain[0]), float(sc.ul.delay_s[1]),
                     complex(sc.ul.gain[1]), CFG)
    assert t.joint_mse_m2 == pytest.approx(C**2 / 4 * (4 * v_u + v_s), rel=1e-6)
    assert t.plain_mse_m2 == pytest.approx(C**2 / 4 * (v_u + b * b + v_s), rel=1e-6)
    assert t.ul_delay_std_m == pytest.approx(C * math.sqrt(v_u), rel=1e-6)


def test_near_the_rsu_the_joint_fit_is_kept() -> None:
    """8 m from the RSU the bounce is 0.2 m behind the LoS (0.01 cells) and 12 deg below it:
    the DL alone merges it (range bias ~0.2 m), the UL resolves it (LoS delay std ~2 mm)."""
    sc = scenarios.scene(CFG, 8.0, ("los", "ground"))
    t = range_test(sc.ul, _merged_dl(sc), CFG, CFG.noise_variance_w, GROUND)
    assert t is not None and t.keep_joint
    assert t.merge_bias_m > 0.05 and t.ul_delay_std_m < 0.01
    assert t.merge_bias_m > 10.0 * math.sqrt(t.joint_mse_m2)


def test_a_weak_los_at_the_lane_end_keeps_the_dl_alone() -> None:
    """60 m out (endfire): LoS and bounce 0.04 cells and one vertical beam apart. At 20 dB less
    SNR (the RSU pattern's attenuation of the LoS there in the ray-traced scene) the UL's LoS
    delay std grows tenfold (v_U ~ sigma^2) while the merge bias does not: the DL alone wins."""
    sc = scenarios.scene(CFG, 60.0, ("los", "ground"))
    dl = _merged_dl(sc)
    strong = range_test(sc.ul, dl, CFG, CFG.noise_variance_w, GROUND)
    weak = range_test(sc.ul, dl, CFG, 100.0 * CFG.noise_variance_w, GROUND)
    assert strong is not None and weak is not None
    assert weak.ul_delay_std_m == pytest.approx(10.0 * strong.ul_delay_std_m, rel=1e-9)
    assert weak.merge_bias_m == pytest.approx(strong.merge_bias_m, rel=1e-12)
    assert not weak.keep_joint


def test_the_ul_bound_is_the_larger_of_the_image_and_the_estimated_picture() -> None:
    """A split whose partner was estimated 0.05 cells and 0.03 in u_z off the bounce: the bound
    with the partner moved to the LoS's ground image (same gain) is that of the true bounce,
    whatever the estimate; the bound at the estimates is computed from the paths as given; the
    test takes the larger. At the true paths the two agree."""
    sc = scenarios.scene(CFG, 45.0, ("los", "ground"))
    image = ground_image(np.array([sc.ul.delay_s[0], math.cos(sc.ul.elevation_rad[0]) * math.sin(sc.ul.azimuth_rad[0]),
                                   math.sin(sc.ul.elevation_rad[0])]), GROUND)
    assert image is not None
    assert abs(image[0] - sc.ul.delay_s[1]) < 1e-12  # the scene's bounce is the image
    el = np.array(sc.ul.elevation_rad)
    el[1] = math.asin(math.sin(el[1]) + 0.03)
    off = PathSet(Link.UL, 0, sc.ul.delay_s + np.array([0.0, 0.05 / W]), sc.ul.azimuth_rad, el, sc.ul.gain)
    dl = _merged_dl(sc)
    a = range_test(sc.ul, dl, CFG, CFG.noise_variance_w, GROUND)
    b = range_test(off, dl, CFG, CFG.noise_variance_w, GROUND)
    assert a is not None and b is not None
    assert b.ul_image_std_m == pytest.approx(a.ul_image_std_m, rel=1e-6)
    assert a.ul_estimate_std_m == pytest.approx(a.ul_image_std_m, rel=1e-6)
    v_est = model.delay_variance_s2(off, 0, CFG, CFG.noise_variance_w)
    assert b.ul_estimate_std_m == pytest.approx(C * math.sqrt(v_est), rel=1e-12)
    assert b.ul_estimate_std_m > 1.2 * b.ul_image_std_m  # this split is the worse determined (4.7 vs 3.0 cm)
    assert b.ul_delay_std_m == b.ul_estimate_std_m


def test_a_ul_with_one_path_in_its_cell_adds_nothing() -> None:
    """UL and DL both one path: no merge bias to remove, and the joint DL would count the UL's
    delay error 4 times instead of once (4 v_U + v_s > v_U + v_s): the DL alone."""
    sc = scenarios.scene(CFG, 30.0, ("los",))
    t = range_test(sc.ul, sc.dl, CFG, CFG.noise_variance_w, GROUND)
    assert t is not None and not t.keep_joint and t.merge_bias_m == 0.0
    assert range_test(PathSet.empty(Link.UL, 0), sc.dl, CFG, CFG.noise_variance_w, GROUND) is None


def test_estimate_joint_reports_the_range_test() -> None:
    """In ChannelEstimator.estimate_joint (noise-free DL of LoS + bounce, the UL paths exact): kept
    near the RSU with the test's numbers in joint_reason; at 60 m with the UL's information cut
    by 20 dB (the estimator's configured noise) the DL alone, flagged; the test switched off: the
    joint fit again."""
    near = scenarios.scene(CFG, 8.0, ("los", "ground"), clock_bias_s=1.3e-7, stamp_ns=5)
    res = ChannelEstimator(CFG, EstimatorParams(joint_dl=True)).estimate_joint(
        scenarios.observe(CFG, near.dl, None), near.ul)
    assert res.joint and "RTT range RMS joint" in res.joint_reason
    far = scenarios.scene(CFG, 60.0, ("los", "ground"), clock_bias_s=1.3e-7, stamp_ns=5)
    obs = scenarios.observe(CFG, far.dl, None)
    noisy = dict(joint_dl=True, noise_variance_w=100.0 * CFG.noise_variance_w)
    res = ChannelEstimator(CFG, EstimatorParams(**noisy)).estimate_joint(obs, far.ul)
    assert not res.joint and res.joint_reason.startswith("plain kept by the range test")
    res = ChannelEstimator(CFG, EstimatorParams(**noisy, joint_dl_range_test=False)).estimate_joint(obs, far.ul)
    assert res.joint
