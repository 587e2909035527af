"""The endfire mirror hypothesis: which paths are mirrored, and that the mirror really is an
alias of the array (steering vectors within one Rayleigh cell), while a broadside path is not."""

from __future__ import annotations

import numpy as np
from v2x_msgs_py.core import model
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core.ambiguity import endfire_mirror, near_endfire

CFG = SystemConfig()


def _paths(az_deg: list[float], el_deg: list[float]) -> PathSet:
    n = len(az_deg)
    return PathSet(Link.UL, 10, np.linspace(1e-7, 2e-7, n), np.radians(az_deg), np.radians(el_deg), np.ones(n))


def test_threshold_is_one_minus_one_over_n_at_half_wavelength() -> None:
    assert model.mirror_alias_threshold(4) == 0.75
    assert model.mirror_alias_threshold(2) == 0.5
    assert model.mirror_alias_threshold(1) == float("inf")
    assert model.mirror_alias_threshold(4, kd_rad=np.pi / 2) == float("inf")  # lambda/4: no near-alias


def test_only_near_endfire_paths_are_mirrored() -> None:
    ul = _paths([88.0, 30.0, -80.0], [-8.0, -8.0, -5.0])
    assert near_endfire(ul, CFG).tolist() == [True, False, True]
    mirrored = endfire_mirror(ul, CFG)
    assert mirrored is not None
    np.testing.assert_allclose(np.degrees(mirrored.azimuth_rad), [-88.0, 30.0, 80.0])
    np.testing.assert_array_equal(mirrored.delay_s, ul.delay_s)  # ranges are unchanged
    np.testing.assert_array_equal(mirrored.elevation_rad, ul.elevation_rad)
    assert endfire_mirror(_paths([10.0], [-20.0]), CFG) is None
    dl = PathSet(Link.DL, 10, [1e-7], [0.0], [0.0], [1.0 + 0j])
    assert endfire_mirror(dl, CFG) is None


def test_mirror_is_an_alias_near_endfire_and_not_at_broadside() -> None:
    def correlation(az: float, el: float) -> float:
        a = model.steering_vector(az, el, CFG)
        b = model.steering_vector(-az, el, CFG)
        return float(abs(np.vdot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))

    assert correlation(np.radians(88.3), np.radians(-9.0)) > 0.99  # lane end: nearly the same
    assert correlation(np.radians(20.0), np.radians(-30.0)) < 0.7  # broadside side: resolvable
