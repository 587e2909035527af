"""Position fix: inverse of the LoS channel parameters.

docs/conventions.md, "Propagation and signals" and "Position fix, EECLB and gating".
"""

from __future__ import annotations

import numpy as np
from v2x_msgs_py.core import geometry
from v2x_msgs_py.types import SystemConfig
from v2x_tracker.core.fix import position_fix, rsu_rotation


def test_fix_recovers_the_position_for_any_bias_and_orientation() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        rpy = tuple(rng.uniform(-0.4, 0.4, size=3) + np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
        rsu = tuple(rng.uniform(-5, 5, size=3) + np.array([0.0, 0.0, 10.0]))
        cfg = SystemConfig(rsu_position_m=rsu, rsu_rpy_rad=rpy)
        rot = rsu_rotation(cfg)
        # A point in front of the array (local +y half-space), 5..80 m away.
        local = geometry.direction_local(rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 0.3)) * rng.uniform(5, 80)
        pos = cfg.rsu_position + rot @ local
        bias = float(rng.uniform(-1e-6, 1e-6))
        tau_dl, tau_ul, az, el = geometry.los_channel_parameters(pos, cfg.rsu_position, rot, bias)
        fix = position_fix(tau_dl, tau_ul, az, el, cfg)
        np.testing.assert_allclose(fix, pos, rtol=0, atol=1e-8)


def test_fix_uses_rtt_range_and_default_orientation() -> None:
    cfg = SystemConfig()  # yaw = -90 deg: boresight (local +y) faces map +x
    # az = 0, el = 0, r = c (tau_DL + tau_UL) / 2 = 20 m -> straight along +x at the RSU height.
    c = 299_792_458.0
    fix = position_fix(20.0 / c + 3e-7, 20.0 / c - 3e-7, 0.0, 0.0, cfg)
    np.testing.assert_allclose(fix, [20.0, 0.0, 10.0], atol=1e-9)
