"""Antenna element patterns: isotropic, and 3GPP TR 38.901 (V17.0.0) Table 7.3-1.

TR 38.901 Table 7.3-1 (theta'' zenith angle, phi'' azimuth, both in the element's local
frame, degrees):

    A_V(theta'') = -min(12 ((theta'' - 90) / theta_3dB)^2, SLA_V),  theta_3dB = 65, SLA_V = 30
    A_H(phi'')   = -min(12 (phi'' / phi_3dB)^2, A_max),              phi_3dB = 65, A_max = 30
    A(theta'', phi'') = G_E,max - min(-(A_V + A_H), A_max),          G_E,max = 8 dBi

Here the local frame is the array frame (docs/conventions.md, "Frames and geometry"): boresight local +y, azimuth from
boresight towards local +x, elevation from the horizontal (theta'' = 90 deg - el), so the
front-to-back ratio is A_max = 30 dB.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

PATTERNS: tuple[str, ...] = ("iso", "tr38901")

TR38901_MAX_GAIN_DBI = 8.0
TR38901_BEAMWIDTH_DEG = 65.0
TR38901_SLA_V_DB = 30.0
TR38901_A_MAX_DB = 30.0


def isotropic_gain_db(azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """0 dBi in every direction (shape of the broadcast inputs)."""
    return np.zeros(np.broadcast(np.asarray(azimuth_rad), np.asarray(elevation_rad)).shape)


def tr38901_gain_db(azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """TR 38.901 Table 7.3-1 element gain [dBi] at local (az, el) [rad] about boresight."""
    az_deg = np.degrees(np.angle(np.exp(1j * np.asarray(azimuth_rad, dtype=np.float64))))  # wrap to (-180, 180]
    el_deg = np.degrees(np.asarray(elevation_rad, dtype=np.float64))
    zenith_deg = 90.0 - el_deg
    a_v = -np.minimum(12.0 * ((zenith_deg - 90.0) / TR38901_BEAMWIDTH_DEG) ** 2, TR38901_SLA_V_DB)
    a_h = -np.minimum(12.0 * (az_deg / TR38901_BEAMWIDTH_DEG) ** 2, TR38901_A_MAX_DB)
    return TR38901_MAX_GAIN_DBI - np.minimum(-(a_v + a_h), TR38901_A_MAX_DB)


def gain_db(pattern: str, azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Element gain [dBi] of the named pattern ("iso" | "tr38901")."""
    if pattern == "iso":
        return isotropic_gain_db(azimuth_rad, elevation_rad)
    if pattern == "tr38901":
        return tr38901_gain_db(azimuth_rad, elevation_rad)
    raise ValueError(f"pattern={pattern!r} is not one of {PATTERNS}")


def gain_lin(pattern: str, azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Element power gain (linear) of the named pattern."""
    return np.asarray(10.0 ** (gain_db(pattern, azimuth_rad, elevation_rad) / 10.0), dtype=np.float64)
