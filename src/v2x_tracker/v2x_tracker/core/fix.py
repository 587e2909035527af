"""Position fix from one (DL path, UL path) pair (docs/conventions.md, "Position fix, EECLB and gating").

The RTT range r = c (tau_DL + tau_UL) / 2 cancels the CRU clock bias b (tau = L/c +- b,
docs/conventions.md, "Propagation and signals"); the UL angles give the direction u(az, el)
in the array frame, rotated to ``map`` by the RSU orientation R = Rz(yaw) Ry(pitch) Rx(roll):
x = x_RSU + r R u.
The measurement of the 2-D filter is the horizontal part, H = [I_2 0].
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import geometry
from v2x_msgs_py.types import SystemConfig

FloatArray = npt.NDArray[np.float64]


@lru_cache(maxsize=32)
def rsu_rotation(cfg: SystemConfig) -> FloatArray:
    """R (local -> map) [3, 3] of the RSU array (cached per configuration; read-only)."""
    rot = geometry.rotation_matrix(*cfg.rsu_rpy_rad)
    rot.setflags(write=False)
    return rot


def position_fix(
    dl_delay_s: float, ul_delay_s: float, azimuth_rad: float, elevation_rad: float, cfg: SystemConfig
) -> FloatArray:
    """3-D fix x = x_RSU + r R u(az, el) [m], r = c (tau_DL + tau_UL) / 2.

    docs/conventions.md, "Position fix, EECLB and gating".

    dl_delay_s, ul_delay_s [s]: delays of the chosen DL and UL paths; azimuth_rad,
    elevation_rad [rad]: the UL path's angles in the array frame (docs/conventions.md, "Frames and geometry").
    Returns float64 [3] in ``map``.
    """
    range_m = geometry.rtt_range_m(float(dl_delay_s), float(ul_delay_s))
    # geometry.position_from_range_azel with the direction u (docs/conventions.md, "Frames and geometry") unrolled
    # (tested against geometry.los_channel_parameters).
    az, el = float(azimuth_rad), float(elevation_rad)
    ce = math.cos(el)
    u = np.array([ce * math.sin(az), ce * math.cos(az), math.sin(el)])
    return cfg.rsu_position + range_m * (rsu_rotation(cfg) @ u)
