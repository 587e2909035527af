"""LoS identification (paper Sec. III-C; docs/conventions.md, "Position fix, EECLB and gating").

``earliest``: the earliest DL path with the earliest UL path (the usual rule, paper Sec. III).

``gated`` (tracking-aided): every (DL i, UL j) pair gives q_ij = [r_ij, az_j, el_j] with the
RTT range r_ij = c (tau_DL,i + tau_UL,j) / 2. From the predicted state m_{k|k-1} (x, y and the
known antenna height) the predicted q = geometry.range_azel(...). The gate is

    H_k = { q : (q - q_pred)^T U_k^-1 (q - q_pred) <= beta },   beta = chi2.ppf(p_G, 3),

and among the pairs inside it one is taken by the selection rule (``selection``):

- ``earliest`` (LoS first, the default): the pair with the shortest RTT range inside the gate.
  The LoS is the shortest path on both links, so whenever the LoS pair is in the gate it is
  chosen, whatever the prediction's error. Measured on the study's paths: with a prior 2.6-2.8 m
  short, "nearest predicted range" took a DL wall echo with the UL LoS (range 5 m long) over the
  LoS pair 0.02-0.4 m farther from the prediction, and the track followed that mixed pair for
  20 exchanges (2 of 100 runs lost lock that way; docs/tracker.md, "Lock");
- ``nearest-range`` (the paper): the pair whose r is closest to the predicted range (the
  closest ToA).

No pair inside: no LoS, the update is skipped.

U_k conditioning (a choice, the paper is silent). With the height known, the position
covariance is P_pos = [[P_xy, 0], [0, 0]] (3 x 3), so M P_pos M^T (M =
geometry.range_azel_jacobian) has rank 2: range and elevation both depend on the horizontal
distance only, and the direction "range and elevation inconsistent with the known height" has
zero predicted spread. Any real measurement error in that direction would be gated out, and
when P is small (a converged filter) so would be the LoS itself. We therefore gate with

    U_k = M P_pos M^T + diag(sigma_r^2, sigma_az^2, sigma_el^2),

the floor (``gate_floor_std``) standing for the measurement error of q that the prediction
does not carry (the estimator's noise plus the LoS/ground-bounce merging, docs/conventions.md, "Measured facts").
Defaults: sigma_r = 0.5 m (about 3x the 17 cm bounce bias), sigma_az = 2 deg, sigma_el = 5 deg
(the 2-element vertical aperture resolves elevation poorly and the bounce biases it
downwards). The gate is therefore never narrower than about 3.4 sigma of the floor in each
coordinate; a path 10 m shorter than the LoS is 20 floor sigmas away.
Azimuth differences are wrapped to (-pi, pi].

Aliases (``fold_aliases``, on in the default configuration, off for the paper's rows). The
array measures direction cosines modulo their grating period (2 at lambda/2; v2x_msgs_py.core.model
.wrap_direction_cosine): near endfire the estimator often returns the LoS as its mirror
component, u_x of the wrong sign, 2 - 2 |u_x| from the truth modulo the period (0.03-0.04 at the
lane ends, where the azimuth differs by ~170 deg). Every UL candidate's direction is therefore
taken on the branch of the direction cosines nearest the prediction,
u_f = u_pred + wrap(u - u_pred) per axis, when that lands within half a Rayleigh cell (1 / N)
of the visible region (an estimate constrained to the visible region represents a direction
just beyond its edge, not one a cell or more away), projected onto the
visible region (|u_x| <= cos el), and the gate compares that folded direction with the
prediction (:func:`fold_directions`; for a candidate that is not an alias, u_f = u exactly).
A candidate in the gate only through its fold is an alias (``Identification.aliased_x`` /
``aliased_z``): the fix takes its folded direction, and its EECLB treats the direction cosine
of the aliased axis as unknown (the estimate is the visible representative of a grating
ambiguity, not a measurement of it), so the fix gives its range (and the other axis) only. An
aliased update counts as a miss for the re-initialisation (v2x_tracker.core.deletion): a run of
them says the track itself may be on the mirror side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.stats import chi2
from v2x_msgs_py.core import geometry, model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.types import PathSet, SystemConfig

from ..errors import TrackerError
from .fix import rsu_rotation

FloatArray = npt.NDArray[np.float64]
Method = Literal["earliest", "gated"]
Selection = Literal["earliest", "nearest-range"]
SELECTIONS: tuple[str, ...] = ("earliest", "nearest-range")

#: Default floor of the gate covariance, std of [range m, azimuth rad, elevation rad].
DEFAULT_GATE_FLOOR_STD: tuple[float, float, float] = (0.5, math.radians(2.0), math.radians(5.0))


@dataclass(frozen=True)
class Identification:
    """Result of LoS identification.

    dl_index / ul_index: chosen paths (None when there is no candidate); n_candidates: pairs
    inside the gate (0 when no prediction was available); gate_d2: Mahalanobis distance^2 of
    the chosen pair (nan without a prediction); in_gate: the chosen pair is inside the gate;
    reason: why (e.g. "gated: nearest predicted range among 2 in gate", "no pair in gate");
    method: the method asked for; predicted_q: [r m, az rad, el rad] of the prediction or None;
    threshold: beta; aliased_x / aliased_z: the chosen UL path was folded on that axis (module
    docstring), and folded_azimuth_rad / folded_elevation_rad its folded direction (nan if not).
    """

    dl_index: int | None
    ul_index: int | None
    n_candidates: int
    gate_d2: float
    in_gate: bool
    reason: str
    method: str = "earliest"
    predicted_q: FloatArray | None = None
    threshold: float = math.nan
    aliased_x: bool = False
    aliased_z: bool = False
    folded_azimuth_rad: float = math.nan
    folded_elevation_rad: float = math.nan

    @property
    def aliased(self) -> bool:
        """The chosen UL path is an alias of a direction near the prediction (module docstring)."""
        return self.aliased_x or self.aliased_z

    @property
    def found(self) -> bool:
        return self.dl_index is not None and self.ul_index is not None


@lru_cache(maxsize=64)
def gate_threshold(gate_probability: float) -> float:
    """beta = chi-square 3-dof quantile of the gate probability (cached: scipy's ppf is slow)."""
    return float(chi2.ppf(gate_probability, 3))


def _wrap(angle: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    return np.asarray((angle + np.pi) % (2.0 * np.pi) - np.pi)


def fold_directions(ul: PathSet, azimuth_rad: float, elevation_rad: float, cfg: SystemConfig
                    ) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """(az_f [P], el_f [P], aliased_x [P], aliased_z [P]): every UL path's direction on the
    branch of the direction cosines nearest (azimuth_rad, elevation_rad), projected onto the
    visible region (module docstring); a path that is not an alias keeps its angles exactly."""
    kd_x = 2.0 * math.pi * cfg.d_x_m / cfg.wavelength_m
    kd_z = 2.0 * math.pi * cfg.d_z_m / cfg.wavelength_m
    az, el = ul.azimuth_rad, ul.elevation_rad
    # a fold counts only if it lands within half a Rayleigh cell (1 / N in the normalised cosine)
    # of the visible region: the estimate constrained to the visible region is the visible
    # representative of a direction just beyond its edge, not of one a cell or more away
    cell_x, cell_z = (1.0 / cfg.n_x) * (math.pi / kd_x), (1.0 / cfg.n_z) * (math.pi / kd_z)
    uz, uz_p = np.sin(el), math.sin(elevation_rad)
    uz_f = uz_p + model.wrap_direction_cosine(uz - uz_p, kd_z)
    alias_z = (np.abs(uz_f - uz) > 1e-9) & (np.abs(uz_f) - 1.0 < cell_z)
    uz_f = np.where(alias_z, uz_f, uz)
    el_f = np.where(alias_z, np.arcsin(np.clip(uz_f, -1.0, 1.0)), el)
    ux, ux_p = np.cos(el) * np.sin(az), math.cos(elevation_rad) * math.sin(azimuth_rad)
    ux_f = ux_p + model.wrap_direction_cosine(ux - ux_p, kd_x)
    alias_x = (np.abs(ux_f - ux) > 1e-9) & (np.abs(ux_f) - np.cos(el_f) < cell_x)
    ux_f = np.where(alias_x, ux_f, ux)
    folded = alias_x | alias_z
    az_f = np.where(folded, np.arcsin(np.clip(ux_f / np.cos(el_f), -1.0, 1.0)), az)
    return az_f, el_f, alias_x, alias_z


def gate_distances(
    dl: PathSet,
    ul: PathSet,
    mean: FloatArray,
    covariance: FloatArray,
    cfg: SystemConfig,
    *,
    antenna_height_m: float = 1.5,
    gate_floor_std: tuple[float, float, float] = DEFAULT_GATE_FLOOR_STD,
    folded: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(d2 [P_DL, P_UL], range_m [P_DL, P_UL], predicted q [3]) of every pair (module doc);
    ``folded``: (az [P_UL], el [P_UL]) to gate instead of the paths' own angles
    (:func:`fold_directions`)."""
    rot = rsu_rotation(cfg)
    # geometry.range_azel and geometry.range_azel_jacobian unrolled on one v = R^T (x - x_RSU)
    # (the tests compare with them); at this size numpy's per-call overhead dominates.
    rel = np.array([mean[0], mean[1], antenna_height_m]) - cfg.rsu_position
    vx, vy, vz = (rot.T @ rel).tolist()
    # Straight below the RSU the azimuth is undefined: clamp the horizontal distance to 1 um,
    # which makes the predicted azimuth spread huge (the azimuth is then not gated).
    rho2 = max(vx * vx + vy * vy, 1e-12)
    rho = math.sqrt(rho2)
    r2 = rho2 + vz * vz
    r = math.sqrt(r2)
    q_pred = np.array([r, math.atan2(vx, vy), math.atan2(vz, rho)])
    j_local = np.array([[vx / r, vy / r, vz / r], [vy / rho2, -vx / rho2, 0.0],
                        [-vz * vx / (rho * r2), -vz * vy / (rho * r2), rho / r2]])
    m_jac = j_local @ rot[:2, :].T  # d q / d[x, y] [3, 2]
    u = m_jac @ covariance[:2, :2] @ m_jac.T
    f_r, f_az, f_el = gate_floor_std
    (a, b, c), (_, d, e), (_, _, f) = u.tolist()
    a += f_r * f_r
    d += f_az * f_az
    f += f_el * f_el
    # W = U^{-1} of the symmetric [[a, b, c], [b, d, e], [c, e, f]] by cofactors.
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * c00 + b * c01 + c * c02
    w = np.array([[c00, c01, c02], [c01, a * f - c * c, b * c - a * e], [c02, b * c - a * e, a * d - b * b]])
    w /= det
    rng = (0.5 * SPEED_OF_LIGHT_MPS) * np.add.outer(dl.delay_s, ul.delay_s)
    dq = np.empty((len(dl), len(ul), 3))
    dq[:, :, 0] = rng - q_pred[0]
    az_c, el_c = (ul.azimuth_rad, ul.elevation_rad) if folded is None else folded
    dq[:, :, 1] = _wrap(az_c - q_pred[1])
    dq[:, :, 2] = el_c - q_pred[2]
    d2 = ((dq @ w) * dq).sum(axis=-1)
    return d2, rng, q_pred


def identify_los(
    dl: PathSet,
    ul: PathSet,
    *,
    method: Method = "earliest",
    prediction: tuple[FloatArray, FloatArray] | None = None,
    cfg: SystemConfig,
    gate_probability: float = 0.99,
    antenna_height_m: float = 1.5,
    gate_floor_std: tuple[float, float, float] = DEFAULT_GATE_FLOOR_STD,
    selection: Selection = "earliest",
    fold_aliases: bool = False,
) -> Identification:
    """Choose the LoS (DL, UL) pair (module docstring); ``selection`` is the rule among the
    pairs in the gate (``earliest`` | ``nearest-range``).

    prediction: (m_{k|k-1} [4], P_{k|k-1} [4, 4]) or None. ``gated`` without a prediction
    (a first-fix prior before the first fix) falls back to ``earliest`` and says so.
    With ``earliest`` and a prediction, the gate is still evaluated for the diagnostics.
    Paths must be finite (the tracker drops NaN paths first).
    """
    if method not in ("earliest", "gated"):
        raise TrackerError(f"method={method!r} must be 'earliest' or 'gated'")
    if selection not in SELECTIONS:
        raise TrackerError(f"selection={selection!r} must be one of {list(SELECTIONS)}")
    if not 0.0 < gate_probability < 1.0:
        raise TrackerError(f"gate_probability={gate_probability!r} must be in (0, 1)")
    beta = gate_threshold(gate_probability)
    if len(dl) == 0 or len(ul) == 0:
        missing = "DL" if len(dl) == 0 else "UL"
        return Identification(None, None, 0, math.nan, False, f"no {missing} path", method, None, beta)

    d2: FloatArray | None = None
    rng: FloatArray | None = None
    q_pred: FloatArray | None = None
    fold: tuple[FloatArray, FloatArray, npt.NDArray[np.bool_], npt.NDArray[np.bool_]] | None = None
    if prediction is not None:
        mean, cov = prediction
        if fold_aliases and method == "gated":
            _, az_p, el_p = geometry.range_azel(np.array([mean[0], mean[1], antenna_height_m]), cfg.rsu_position,
                                                rsu_rotation(cfg)).tolist()
            fold = fold_directions(ul, az_p, el_p, cfg)
        d2, rng, q_pred = gate_distances(dl, ul, np.asarray(mean), np.asarray(cov), cfg,
                                         antenna_height_m=antenna_height_m, gate_floor_std=gate_floor_std,
                                         folded=None if fold is None or not np.any(fold[2] | fold[3])
                                         else (fold[0], fold[1]))
    inside = d2 <= beta if d2 is not None else None
    n_cand = int(np.count_nonzero(inside)) if inside is not None else 0
    n_ul = len(ul)

    if method == "gated" and d2 is not None and rng is not None and q_pred is not None and inside is not None:
        if n_cand == 0:
            i_min, j_min = divmod(int(np.argmin(d2)), n_ul)
            d2_min = float(d2[i_min, j_min])
            return Identification(None, None, 0, d2_min, False,
                                  f"no pair in gate (smallest d2 = {d2_min:.3g} > beta = {beta:.3g})",
                                  method, q_pred, beta)
        if selection == "earliest":
            cost, rule = np.where(inside, rng, np.inf), "earliest"
        else:
            cost, rule = np.where(inside, np.abs(rng - q_pred[0]), np.inf), "nearest predicted range"
        i_c, j_c = divmod(int(np.argmin(cost)), n_ul)
        if fold is not None and (fold[2][j_c] or fold[3][j_c]):
            return Identification(i_c, j_c, n_cand, float(d2[i_c, j_c]), True,
                                  f"gated: {rule} among {n_cand} in gate (UL path an alias, folded)", method, q_pred,
                                  beta, bool(fold[2][j_c]), bool(fold[3][j_c]), float(fold[0][j_c]),
                                  float(fold[1][j_c]))
        return Identification(i_c, j_c, n_cand, float(d2[i_c, j_c]), True, f"gated: {rule} among {n_cand} in gate",
                              method, q_pred, beta)

    i = int(np.argmin(dl.delay_s))
    j = int(np.argmin(ul.delay_s))
    if d2 is None:
        reason = "earliest" if method == "earliest" else "earliest (gated without a prediction)"
        return Identification(i, j, 0, math.nan, False, reason, method, None, beta)
    d2_ij = float(d2[i, j])
    return Identification(i, j, n_cand, d2_ij, d2_ij <= beta, "earliest", method, q_pred, beta)
