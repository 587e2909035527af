"""The endfire mirror alias of a lambda/2 axis (shared by the estimator's alias handling)."""

from __future__ import annotations

import numpy as np
from v2x_msgs_py.core import model
from v2x_msgs_py.types import SystemConfig

CFG = SystemConfig()


def test_threshold_is_one_minus_one_over_n_at_half_wavelength() -> None:
    assert model.mirror_alias_threshold(4) == 0.75
    assert model.mirror_alias_threshold(2) == 0.5
    assert model.mirror_alias_threshold(1) == float("inf")
    assert model.mirror_alias_threshold(4, kd_rad=np.pi / 2) == float("inf")  # lambda/4: no near-alias


def test_mirror_is_an_alias_near_endfire_and_not_at_broadside() -> None:
    def correlation(az: float, el: float) -> float:
        a = model.steering_vector(az, el, CFG)
        b = model.steering_vector(-az, el, CFG)
        return float(abs(np.vdot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))

    assert correlation(np.radians(88.3), np.radians(-9.0)) > 0.99  # lane end: nearly the same
    assert correlation(np.radians(20.0), np.radians(-30.0)) < 0.7  # resolvable away from endfire
