"""Warm starts from earlier exchanges (ml mode), and the policy that keeps them safe.

The previous exchange's paths are a good start (the CRU moves 1.4 m per exchange at 14 m/s);
when the two previous exchanges have the same number of paths, a linear extrapolation of every
path's (delay, azimuth, elevation) to the new stamp is a better one. Paths are matched one to
one in order of delay (both sets are sorted by delay); a pair that moved more than
``max_cells`` resolution cells is not extrapolated (the previous value is kept).

A warm start is only worth anything while consecutive observations are neighbours. Two levels
decide (docs/estimator.md, "Safe warm start"):

* the sequence (:class:`SequentialEstimator`): no warm start for the first exchange, after a
  stamp gap longer than ``EstimatorParams.warm_max_gap_s``, for a stamp going backwards or
  repeated (the sequence restarts from that exchange, so that one stray stamp costs one cold
  start and never stops later warm starts), or when the link or the observation's shape
  changed;
* the fit (:func:`warm_fit_problem`, used by ``ChannelEstimator.estimate``): the polished warm
  fit is kept without a cold start only when its whitened residual passes a chi-square test at
  the known noise level, its earliest (LoS) path did not move by more than
  ``warm_max_los_jump_cells`` resolution cells (delay and direction) from the start, and it
  has no degenerate pair
  (two paths within one resolution cell, direction cosines taken modulo their period 2, whose
  gains cancel, or that sit on both mirror sides of an endfire edge). Otherwise the cold path
  runs on the same observation and the GLRT-penalised better fit is kept (a degenerate warm
  fit must beat a non-degenerate cold one by the GLRT threshold).
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.stats import chi2
from v2x_msgs_py.core.model import mirror_alias_threshold
from v2x_msgs_py.types import Link, PathSet

from .separable import Fit, Geometry, atoms

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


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


# --------------------------------------------------------------------------- the fit
def cell_separation(a: FloatArray, b: FloatArray, geom: Geometry) -> float:
    """Separation of two paths theta = (tau, u_x, u_z) in resolution cells, the direction
    cosines taken modulo their grating period 2 pi / kd (2 at lambda/2): sqrt((dtau W)^2 +
    (du_x N_x kd_x / 2 pi)^2 + (du_z N_z kd_z / 2 pi)^2), W = S df, du wrapped into
    [-pi, pi) / kd. A path at u_x = 0.98 and one at -0.98 (the two mirror sides of endfire)
    are 0.04 apart in u_x, not 1.96."""
    d_tau = float(a[0] - b[0]) * geom.n_subcarriers * geom.subcarrier_spacing_hz
    d2 = d_tau * d_tau
    if geom.link is Link.UL:
        for col, kd, n in ((1, geom.kd_x, geom.n_x), (2, geom.kd_z, geom.n_z)):
            phase = (float(a[col] - b[col]) * kd + math.pi) % (2.0 * math.pi) - math.pi
            d2 += (phase * n / (2.0 * math.pi)) ** 2
    return math.sqrt(d2)


def _plain_separation(a: FloatArray, b: FloatArray, geom: Geometry) -> float:
    """Like :func:`cell_separation` without the wrap of the cosines."""
    d2 = (float(a[0] - b[0]) * geom.n_subcarriers * geom.subcarrier_spacing_hz) ** 2
    if geom.link is Link.UL:
        for col, kd, n in ((1, geom.kd_x, geom.n_x), (2, geom.kd_z, geom.n_z)):
            d2 += (float(a[col] - b[col]) * kd * n / (2.0 * math.pi)) ** 2
    return math.sqrt(d2)


@lru_cache(maxsize=256)
def gof_threshold(n_entries: int, n_real_parameters: int, false_alarm: float) -> float:
    """Largest cost ||Y - mu||^2 / sigma^2 a correct model passes: for white circular Gaussian
    noise 2 cost ~ chi^2 with 2 N - n_par degrees of freedom (N complex entries, n_par real
    parameters fitted), so the threshold is chi2.isf(false_alarm, 2 N - n_par) / 2."""
    dof = max(2 * n_entries - n_real_parameters, 1)
    return float(chi2.isf(false_alarm, dof)) / 2.0


def pair_amplification(gains: ComplexArray, s0: ComplexArray, d0: ComplexArray, i: int, j: int) -> float:
    """(|rho_i| + |rho_j|) / ||rho_i b_i + rho_j b_j|| x sqrt(N): how much larger the two gains
    are than what the pair contributes together (b = s kron d, ||b||^2 = N). About 1 for
    separated paths and 1-3 for a LoS + ground bounce in one cell; a pair whose gains cancel
    (two coincident components fitting one path, or noise) gives tens to hundreds."""
    n = s0.shape[1] * d0.shape[1]
    c = complex(np.vdot(s0[i], s0[j]) * np.vdot(d0[i], d0[j])) / n
    gi, gj = complex(gains[i]), complex(gains[j])
    joint2 = abs(gi) ** 2 + abs(gj) ** 2 + 2.0 * (gi.conjugate() * gj * c).real
    total = abs(gi) + abs(gj)
    return math.inf if joint2 <= 1e-300 * max(total * total, 1e-300) else total / math.sqrt(joint2)


def degenerate_pair(fit: Fit, geom: Geometry, params: Any) -> str:
    """A pair of the fit's paths within one resolution cell (:func:`cell_separation`, cosines
    modulo 2) that is not physical: on both mirror sides of the horizontal endfire edge
    (|u_x| past ``mirror_alias_threshold`` with opposite signs), or whose gains cancel
    (:func:`pair_amplification` above ``params.warm_cancellation_max``; on the ray-traced
    default lane the true paths stay below 2.5). '' when there is none."""
    p = fit.theta.shape[0]
    thr_x = mirror_alias_threshold(geom.n_x, geom.kd_x) if geom.link is Link.UL else math.inf
    factors: tuple[ComplexArray, ComplexArray] | None = None  # the atoms, formed when needed
    for i in range(p):
        for j in range(i + 1, p):
            if cell_separation(fit.theta[i], fit.theta[j], geom) >= 1.0:
                continue
            if geom.link is Link.UL:
                ux_i, ux_j = float(fit.theta[i, 1]), float(fit.theta[j, 1])
                if min(abs(ux_i), abs(ux_j)) > thr_x and ux_i * ux_j < 0:
                    return f"degenerate pair: paths {i} and {j} on both mirror sides (u_x {ux_i:.3f}, {ux_j:.3f})"
            if factors is None:
                factors = atoms(fit.theta, geom)
            amp = pair_amplification(fit.gains, factors[0], factors[1], i, j)
            if amp > float(params.warm_cancellation_max):
                return f"degenerate pair: paths {i} and {j} in one cell cancel (gains x{amp:.1f} their joint amplitude)"
    return ""


def warm_fit_problem(fit: Fit, start_theta: FloatArray, geom: Geometry, n_entries: int, params: Any) -> str:
    """Why a polished warm fit must be checked against the cold path ('' when it need not).

    ``start_theta``: the warm start it was polished from; ``params``: the EstimatorParams (warm_gof_false_alarm,
    warm_max_los_jump_cells, warm_cancellation_max). Tests, in order (module doc): goodness
    of fit (:func:`gof_threshold`); the earliest path of the fit against the earliest of the
    start in resolution cells of delay and direction, the cosines NOT taken modulo 2 here (a
    LoS that changed endfire side between two exchanges is a changed channel, however close
    its alias); :func:`degenerate_pair`.
    """
    p = fit.theta.shape[0]
    limit = gof_threshold(n_entries, (geom.n_theta + 2) * p, float(params.warm_gof_false_alarm))
    if fit.cost > limit:
        return f"goodness of fit failed (cost {fit.cost:.1f} > {limit:.1f} sigma^2)"
    if p and start_theta.shape[0]:
        a = fit.theta[int(np.argmin(fit.theta[:, 0]))]
        b = start_theta[int(np.argmin(start_theta[:, 0]))]
        jump = _plain_separation(a, b, geom)
        if jump > float(params.warm_max_los_jump_cells):
            return f"LoS jumped {jump:.2f} resolution cells from the warm start"
    return degenerate_pair(fit, geom, params)


# --------------------------------------------------------------------------- the sequence
__all__ = [
    "SequentialEstimator",
    "cell_separation",
    "degenerate_pair",
    "extrapolate",
    "gof_threshold",
    "pair_amplification",
    "warm_fit_problem",
]


class SequentialEstimator:
    """One link's estimator over a sequence of exchanges, each warm-started from the previous
    ones (ml mode): the last result, or with ``warm_extrapolate`` the linear extrapolation of
    the last two (:func:`extrapolate`). ``estimator_node`` and the Monte Carlo study both run
    this, so a run is bit-identical through ROS topics and in the batch code.

    Cold instead (the result's ``start_reason`` says why): the first exchange; a stamp more
    than ``estimator.params.warm_max_gap_s`` after the previous one; a stamp before or equal to
    the previous one (the sequence restarts there: history dropped, that exchange's result the
    only reference, so a stray far-future stamp costs the next exchange a cold start and
    nothing more); a change of link or of the observation's shape.
    """

    def __init__(self, estimator: Any, *, warm_start: bool = True, warm_extrapolate: bool = True) -> None:
        self.estimator = estimator
        self.warm_start = bool(warm_start)
        self.warm_extrapolate = bool(warm_extrapolate)
        self._last: Any = None
        self._older: Any = None
        self._last_shape: tuple[int, ...] | None = None
        self.restarts = 0

    @property
    def bandwidth_hz(self) -> float:
        return float(self.estimator.cfg.bandwidth_hz)

    def _decide(self, link: Link, stamp_ns: int, shape: tuple[int, ...] | None) -> tuple[PathSet | None, str, bool]:
        """(warm start, reason when there is none, restart the sequence) for an observation
        of ``link`` stamped ``stamp_ns`` whose data has ``shape``."""
        if not self.warm_start:
            return None, "warm start off", False
        if self._last is None:
            return None, "first exchange of the sequence", False
        last = self._last.paths
        last_ns = int(last.stamp_ns)
        if Link(last.link) is not Link(link):
            return None, f"link changed ({Link(last.link).value} -> {Link(link).value}): sequence restarted", True
        if shape is not None and self._last_shape is not None and shape != self._last_shape:
            return None, f"observation shape changed {self._last_shape} -> {shape}: sequence restarted", True
        if stamp_ns == last_ns:
            return None, f"duplicate stamp {stamp_ns} ns: sequence restarted", True
        if stamp_ns < last_ns:
            back_s = 1e-9 * (last_ns - stamp_ns)
            return None, f"stamp {stamp_ns} ns is {back_s:.3f} s before the previous: sequence restarted", True
        gap_s = 1e-9 * (stamp_ns - last_ns)
        max_gap_s = float(getattr(self.estimator.params, "warm_max_gap_s", math.inf))
        if gap_s > max_gap_s:
            return None, f"stamp gap {gap_s:.3f} s > warm_max_gap_s {max_gap_s:g} s", True
        older = self._older.paths if (self.warm_extrapolate and self._older is not None) else None
        warm = extrapolate(older, last, stamp_ns, bandwidth_hz=self.bandwidth_hz) if older else last
        return warm, "", False

    def process(self, obs: Any, ul_paths: PathSet | None = None) -> Any:
        """Estimate ``obs`` (a ChannelObservation) and remember the result for the next one.

        ``ul_paths`` (DL only): the same exchange's UL paths as side information: the result is
        ``estimator.estimate_joint`` of the DL-alone estimate (docs/estimator.md, "Joint DL").
        The sequence (the next warm start) always continues from the DL-alone estimate, so that
        an exchange whose UL paths are missing gets the same DL-alone result as without side
        information."""
        warm, reason, restart = self._decide(Link(obs.link), int(obs.stamp_ns), tuple(obs.data.shape))
        result = self.estimator.estimate(obs, warm_start=warm)
        if warm is None and reason and hasattr(result, "start_reason"):
            result = dataclasses.replace(result, start_reason=reason)
        if restart:
            self.restarts += 1
            self._last = None
        self._older, self._last = self._last, result
        self._last_shape = tuple(obs.data.shape)
        if ul_paths is not None:
            return self.estimator.estimate_joint(obs, ul_paths, result)
        return result
