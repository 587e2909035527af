"""Frames and angles (docs/conventions.md, "Frames and geometry"; REP-103: metres, radians, z up).

The array local frame has its elements at [n_x d_x, 0, n_z d_z], boresight local +y.
A direction in that frame is u = [cos(el) sin(az), cos(el) cos(az), sin(el)].
The RSU orientation maps local to ``map``: v_map = R v_local, R = Rz(yaw) Ry(pitch) Rx(roll).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .constants import SPEED_OF_LIGHT_MPS

FloatArray = npt.NDArray[np.float64]


def rotation_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (intrinsic z-y-x), local -> map [3, 3]."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def direction_local(azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike) -> FloatArray:
    """Unit vector(s) u [..., 3] for the given az, el [rad]: u = [cos(el) sin(az), cos(el) cos(az), sin(el)]
    in the array frame (docs/conventions.md, "Frames and geometry")."""
    az = np.asarray(azimuth_rad, dtype=np.float64)
    el = np.asarray(elevation_rad, dtype=np.float64)
    ce = np.cos(el)
    return np.stack([ce * np.sin(az), ce * np.cos(az), np.sin(el)], axis=-1)


def azel_from_local(v_local: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(az, el) [rad] of vector(s) [..., 3] in the array frame (need not be unit)."""
    v = np.asarray(v_local, dtype=np.float64)
    az = np.arctan2(v[..., 0], v[..., 1])
    el = np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))
    return az, el


def range_azel(position_m: npt.ArrayLike, rsu_position_m: npt.ArrayLike, rot: FloatArray) -> FloatArray:
    """q = [range_m, az_rad, el_rad] of a point seen from the array reference point."""
    v = rot.T @ (np.asarray(position_m, dtype=np.float64) - np.asarray(rsu_position_m, dtype=np.float64))
    az, el = azel_from_local(v)
    return np.array([float(np.linalg.norm(v)), float(az), float(el)])


def range_azel_jacobian(position_m: npt.ArrayLike, rsu_position_m: npt.ArrayLike, rot: FloatArray) -> FloatArray:
    """M = d[range, az, el] / d[x, y, z] [3, 3]: the gate's Jacobian, U_k = M P M^T in
    (q - q_pred)^T U_k^-1 (q - q_pred) <= beta (docs/conventions.md, "Position fix, EECLB and gating")."""
    v = rot.T @ (np.asarray(position_m, dtype=np.float64) - np.asarray(rsu_position_m, dtype=np.float64))
    vx, vy, vz = v
    rho2 = vx * vx + vy * vy
    rho = np.sqrt(rho2)
    r2 = rho2 + vz * vz
    r = np.sqrt(r2)
    j_local = np.array(
        [
            [vx / r, vy / r, vz / r],
            [vy / rho2, -vx / rho2, 0.0],
            [-vz * vx / (rho * r2), -vz * vy / (rho * r2), rho / r2],
        ]
    )
    return j_local @ rot.T


def position_from_range_azel(
    range_m: float, azimuth_rad: float, elevation_rad: float, rsu_position_m: npt.ArrayLike, rot: FloatArray
) -> FloatArray:
    """x = x_RSU + r R u(az, el) [3] (docs/conventions.md, "Position fix, EECLB and gating")."""
    return np.asarray(rsu_position_m, dtype=np.float64) + range_m * (rot @ direction_local(azimuth_rad, elevation_rad))


def los_channel_parameters(
    position_m: npt.ArrayLike, rsu_position_m: npt.ArrayLike, rot: FloatArray, clock_bias_s: float
) -> FloatArray:
    """[tau_DL, tau_UL, az, el] of the LoS path (docs/conventions.md, "Propagation and signals": tau = L/c +- b)."""
    r, az, el = range_azel(position_m, rsu_position_m, rot)
    return np.array([r / SPEED_OF_LIGHT_MPS + clock_bias_s, r / SPEED_OF_LIGHT_MPS - clock_bias_s, az, el])


def los_channel_jacobian(position_m: npt.ArrayLike, rsu_position_m: npt.ArrayLike, rot: FloatArray) -> FloatArray:
    """d[tau_DL, tau_UL, az, el] / d[x, y, z, b] [4, 4] (docs/conventions.md, "Position fix, EECLB and gating")."""
    m = range_azel_jacobian(position_m, rsu_position_m, rot)
    jac = np.zeros((4, 4))
    jac[0, :3] = m[0] / SPEED_OF_LIGHT_MPS
    jac[1, :3] = m[0] / SPEED_OF_LIGHT_MPS
    jac[0, 3] = 1.0
    jac[1, 3] = -1.0
    jac[2, :3] = m[1]
    jac[3, :3] = m[2]
    return jac


def rtt_range_m(delay_dl_s: float, delay_ul_s: float) -> float:
    """r_ij = c (tau_DL,i + tau_UL,j) / 2 [m] (docs/conventions.md, "Propagation and signals")."""
    return SPEED_OF_LIGHT_MPS * (delay_dl_s + delay_ul_s) / 2.0
