"""Warm starts from earlier exchanges (ml mode).

The previous exchange's paths are a good start (the CRU moves 1.4 m per exchange at 14 m/s);
when the two previous exchanges have the same number of paths, a linear extrapolation of every
path's (delay, azimuth, elevation) to the new stamp is a better one. Paths are matched one to
one in order of delay (both sets are sorted by delay); a pair that moved more than
``max_cells`` resolution cells is not extrapolated (the previous value is kept).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.types import Link, PathSet

FloatArray = npt.NDArray[np.float64]


def extrapolate(
    older: PathSet | None,
    newer: PathSet | None,
    stamp_ns: int,
    *,
    bandwidth_hz: float,
    max_ratio: float = 2.0,
    max_cells: float = 0.5,
) -> PathSet | None:
    """Warm start for ``stamp_ns``: ``newer`` moved on by the change from ``older`` to ``newer``.

    Returns ``newer`` unchanged when extrapolation does not apply (no older set, different link
    or path count, non-increasing stamps); None when there is no earlier result at all.
    """
    if newer is None:
        return None
    if older is None or older.link != newer.link or len(older) != len(newer) or len(newer) == 0:
        return newer
    dt_prev = newer.stamp_ns - older.stamp_ns
    dt_next = stamp_ns - newer.stamp_ns
    if dt_prev <= 0 or dt_next <= 0:
        return newer
    ratio = min(dt_next / dt_prev, max_ratio)
    d_tau = newer.delay_s - older.delay_s
    d_az = newer.azimuth_rad - older.azimuth_rad
    d_el = newer.elevation_rad - older.elevation_rad
    moved = np.abs(d_tau) * bandwidth_hz
    if Link(newer.link) is Link.UL:
        moved = np.maximum(moved, np.maximum(np.abs(d_az), np.abs(d_el)) / np.pi * 4.0)
    ok = np.isfinite(moved) & (moved < max_cells)
    step = np.where(ok, ratio, 0.0)
    return PathSet(
        newer.link,
        stamp_ns,
        newer.delay_s + step * d_tau,
        newer.azimuth_rad + step * d_az,
        newer.elevation_rad + step * d_el,
        newer.gain,
    )


__all__ = ["SequentialEstimator", "extrapolate"]


class SequentialEstimator:
    """One link's estimator over a sequence of exchanges, each warm-started from the previous
    ones (ml mode): the last result, or with ``warm_extrapolate`` the linear extrapolation of
    the last two (:func:`extrapolate`). ``estimator_node`` and the Monte Carlo study both run
    this, so a run is bit-identical through ROS topics and in the batch code.
    """

    def __init__(self, estimator: Any, *, warm_start: bool = True, warm_extrapolate: bool = True) -> None:
        self.estimator = estimator
        self.warm_start = bool(warm_start)
        self.warm_extrapolate = bool(warm_extrapolate)
        self._last: Any = None
        self._older: Any = None

    @property
    def bandwidth_hz(self) -> float:
        return float(self.estimator.cfg.bandwidth_hz)

    def warm_for(self, stamp_ns: int) -> PathSet | None:
        """The warm start an observation stamped ``stamp_ns`` gets (None: cold start)."""
        if not self.warm_start or self._last is None or self._last.paths.stamp_ns >= stamp_ns:
            return None
        last = self._last.paths
        older = self._older.paths if (self.warm_extrapolate and self._older is not None) else None
        return extrapolate(older, last, stamp_ns, bandwidth_hz=self.bandwidth_hz) if older else last

    def process(self, obs: Any) -> Any:
        """Estimate ``obs`` (a ChannelObservation) and remember the result for the next one."""
        result = self.estimator.estimate(obs, warm_start=self.warm_for(obs.stamp_ns))
        self._older, self._last = self._last, result
        return result
