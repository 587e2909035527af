"""The endfire mirror ambiguity of the RSU array, resolved by the tracker's prediction.

With lambda/2 spacing, a direction cosine u_x = cos(el) sin(az) along the array's horizontal
axis and its mirror -u_x give steering vectors within one Rayleigh cell of each other when
|u_x| > 1 - 1/N_x (:func:`v2x_msgs_py.core.model.mirror_alias_threshold`; 0.75 for N_x = 4).
With the default orientation (SPEC section 2) the lane runs along that axis, so beyond
|y| ~ 35 m the CRU sits near endfire: the estimated LoS is equally consistent with the CRU at
+y and at -y (at these SNRs, with the unresolved ground bounce, the likelihood cannot tell
them apart; docs/estimator.md, "Endfire aliases"). A snapshot fix cannot resolve this.

Tracking can (the paper's idea of tracking-aided LoS identification): under gating, the UL
path set is evaluated under both hypotheses, as estimated and with every near-endfire path
mirrored (az -> -az, which maps u_x -> -u_x and keeps u_z), and the gate decides. Among the
hypotheses with a pair inside the gate the paper's rule applies (the RTT range closest to the
prediction); mirroring leaves ranges unchanged, so a tie is broken by the smaller Mahalanobis
distance. Without gating (``earliest``) the set is used as estimated.
"""

from __future__ import annotations

import numpy as np
from v2x_msgs_py.core.model import mirror_alias_threshold
from v2x_msgs_py.types import Link, PathSet, SystemConfig


def near_endfire(ul: PathSet, cfg: SystemConfig) -> np.ndarray:
    """Mask of UL paths whose |u_x| exceeds the mirror-alias threshold of the array."""
    kd = 2.0 * np.pi * cfg.d_x_m / cfg.wavelength_m
    thr = mirror_alias_threshold(cfg.n_x, kd)
    u_x = np.cos(ul.elevation_rad) * np.sin(ul.azimuth_rad)
    return np.asarray(np.abs(u_x) > thr)


def endfire_mirror(ul: PathSet, cfg: SystemConfig) -> PathSet | None:
    """``ul`` with every near-endfire path mirrored (az -> -az), or None when no path is
    near endfire (then there is no second hypothesis)."""
    if Link(ul.link) is not Link.UL or len(ul) == 0:
        return None
    mask = near_endfire(ul, cfg)
    if not np.any(mask):
        return None
    az = np.where(mask, -ul.azimuth_rad, ul.azimuth_rad)
    return PathSet(ul.link, ul.stamp_ns, ul.delay_s, az, ul.elevation_rad, ul.gain)
