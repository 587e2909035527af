"""CRU trajectories (docs/conventions.md, "Frames and geometry"): the default lane pass, constant velocity with random
acceleration, and a waypoint list.

A :class:`Trajectory` holds, for exchange k = 0..K-1, the stamp offset [ns] from the run's
start stamp, the antenna position [m] and the velocity [m/s], all in ``map``. Exchanges are
``period_ns`` apart (100 ms, the RTT protocol: docs/conventions.md, "The job").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..errors import SceneError

FloatArray = npt.NDArray[np.float64]

#: Exchange period of the RTT protocol [ns] (docs/conventions.md, "The job"; = v2x_msgs_py.topics.EXCHANGE_PERIOD_NS).
EXCHANGE_PERIOD_NS = 100_000_000


@dataclass(frozen=True, eq=False)
class Trajectory:
    """K exchanges: offsets_ns [K] int64, positions_m [K, 3], velocities_mps [K, 3] (``map``)."""

    offsets_ns: npt.NDArray[np.int64]
    positions_m: FloatArray
    velocities_mps: FloatArray

    def __post_init__(self) -> None:
        off = np.array(self.offsets_ns, dtype=np.int64)
        pos = np.array(self.positions_m, dtype=np.float64)
        vel = np.array(self.velocities_mps, dtype=np.float64)
        if off.ndim != 1 or off.shape[0] < 1:
            raise SceneError(f"trajectory offsets_ns has shape {off.shape}, expected (K,) with K >= 1")
        k = off.shape[0]
        if pos.shape != (k, 3) or vel.shape != (k, 3):
            raise SceneError(f"trajectory positions {pos.shape} / velocities {vel.shape} must be ({k}, 3)")
        if np.any(np.diff(off) <= 0) or off[0] < 0:
            raise SceneError("trajectory offsets_ns must start >= 0 and increase strictly")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            raise SceneError("trajectory holds a non-finite position or velocity")
        for name, arr in (("offsets_ns", off), ("positions_m", pos), ("velocities_mps", vel)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_exchanges(self) -> int:
        return int(self.offsets_ns.shape[0])

    def stamp_offset_ns(self, k: int) -> int:
        return int(self.offsets_ns[self._index(k)])

    def position_m(self, k: int) -> FloatArray:
        return self.positions_m[self._index(k)]

    def velocity_mps(self, k: int) -> FloatArray:
        return self.velocities_mps[self._index(k)]

    def _index(self, k: int) -> int:
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or not 0 <= k < self.n_exchanges:
            raise IndexError(f"exchange index k={k!r} outside 0..{self.n_exchanges - 1}")
        return int(k)


def _offsets(n: int, period_ns: int) -> npt.NDArray[np.int64]:
    return np.arange(n, dtype=np.int64) * np.int64(period_ns)


def lane_pass(
    *,
    x_m: float = 1.6,
    height_m: float = 1.5,
    y_start_m: float = -70.0,
    y_end_m: float = 70.0,
    speed_mps: float = 14.0,
    period_ns: int = EXCHANGE_PERIOD_NS,
) -> Trajectory:
    """Straight pass along y at constant speed (the default of docs/conventions.md, "Frames and
    geometry": x = 1.6 m, z = 1.5 m, y = -70..+70 m at 14 m/s, 101 exchanges 1.4 m apart). The
    number of exchanges is |y_end - y_start| / (speed T) + 1, which must be an integer (to 1e-6)."""
    if not (math.isfinite(speed_mps) and speed_mps > 0):
        raise SceneError(f"trajectory.speed_mps={speed_mps!r} must be > 0")
    step_m = speed_mps * period_ns * 1e-9
    n_float = abs(y_end_m - y_start_m) / step_m
    n_steps = round(n_float)
    if n_steps < 1 or abs(n_float - n_steps) > 1e-6:
        raise SceneError(
            f"trajectory: |y_end_m - y_start_m| = {abs(y_end_m - y_start_m)!r} m is not a positive whole number "
            f"of steps of speed_mps * period = {step_m!r} m"
        )
    sign = 1.0 if y_end_m >= y_start_m else -1.0
    k = np.arange(n_steps + 1, dtype=np.float64)
    y = y_start_m + (y_end_m - y_start_m) * k / n_steps
    pos = np.stack([np.full_like(y, x_m), y, np.full_like(y, height_m)], axis=1)
    vel = np.tile([0.0, sign * speed_mps, 0.0], (n_steps + 1, 1))
    return Trajectory(_offsets(n_steps + 1, period_ns), pos, vel)


def random_acceleration(
    start_m: npt.ArrayLike,
    velocity_mps: npt.ArrayLike,
    accel_std_mps2: float,
    n_exchanges: int,
    rng: np.random.Generator,
    *,
    period_ns: int = EXCHANGE_PERIOD_NS,
) -> Trajectory:
    """Constant velocity with random acceleration: over each period T the horizontal
    acceleration is constant and drawn from N(0, sigma_a^2 I_2) (the piecewise-constant white
    acceleration, docs/conventions.md, "Tracking filter"); integrated exactly: p += v T + a T^2 / 2, v += a T.
    The height stays constant."""
    p = np.array(start_m, dtype=np.float64).reshape(3)
    v = np.array(velocity_mps, dtype=np.float64).reshape(3)
    if not (math.isfinite(accel_std_mps2) and accel_std_mps2 >= 0):
        raise SceneError(f"trajectory.accel_std_mps2={accel_std_mps2!r} must be >= 0")
    if int(n_exchanges) < 1:
        raise SceneError(f"trajectory.n_exchanges={n_exchanges!r} must be >= 1")
    v[2] = 0.0
    t_s = period_ns * 1e-9
    accel = np.zeros((int(n_exchanges), 3))
    accel[:, :2] = rng.normal(0.0, accel_std_mps2, size=(int(n_exchanges), 2))
    pos = np.empty((int(n_exchanges), 3))
    vel = np.empty((int(n_exchanges), 3))
    for k in range(int(n_exchanges)):
        pos[k], vel[k] = p, v
        p = p + v * t_s + 0.5 * accel[k] * t_s * t_s
        v = v + accel[k] * t_s
    return Trajectory(_offsets(int(n_exchanges), period_ns), pos, vel)


def waypoints(points_m: npt.ArrayLike, speed_mps: float, *, period_ns: int = EXCHANGE_PERIOD_NS) -> Trajectory:
    """Constant speed along the polyline through ``points_m`` [W, 3], sampled every period
    from the first point until the last point is passed (the last sample lies on the polyline)."""
    pts = np.array(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
        raise SceneError(f"trajectory.points_m has shape {pts.shape}, expected (W, 3) with W >= 2")
    if not (math.isfinite(speed_mps) and speed_mps > 0):
        raise SceneError(f"trajectory.speed_mps={speed_mps!r} must be > 0")
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    if np.any(seg_len <= 0):
        raise SceneError(f"trajectory.points_m has repeated consecutive points at index {int(np.argmin(seg_len))}")
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    step_m = speed_mps * period_ns * 1e-9
    s = np.arange(math.floor(cum[-1] / step_m + 1e-9) + 1) * step_m
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, seg.shape[0] - 1)
    frac = (s - cum[idx]) / seg_len[idx]
    pos = pts[idx] + frac[:, None] * seg[idx]
    vel = speed_mps * seg[idx] / seg_len[idx, None]
    return Trajectory(_offsets(s.shape[0], period_ns), pos, vel)
