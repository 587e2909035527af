"""Model-order selection by a structured GLRT.

docs/conventions.md, "Channel-parameter estimation" and "Measured facts".

With the per-entry noise variance sigma^2 known, the ML cost C_P = ||Y - mu_P||^2 / sigma^2 of
the best P-path model is the GLRT statistic: a path is kept only while it lowers the cost by
more than ``threshold`` (default 25, docs/conventions.md, "Measured facts"). The search is
greedy in both directions:

* prune: the path whose removal raises the cost least (other paths fixed, gains re-solved) is
  removed while that rise is below the threshold (the rise after re-polishing can only be
  smaller, so every removal is one the GLRT would make), then the rest is re-polished; a rise
  below 4x the threshold gets the exact test (re-polished rise);
* grow: proposals are the ground image of each unpaired down-looking path (image method,
  ground plane and heights known), the peak of the residual periodogram, and on the DL a split
  of the earliest path when no other path shares its resolution cell; each proposal is
  polished jointly with all paths and accepted when the cost drops by more than the threshold.

For pure noise and P free paths, the drop from one more path is roughly the maximum of a few
thousand Exp(1) variables plus a few (about ln(N) + 3 ~ 11 on the UL), so 25 gives a tiny
false-alarm probability; a path 20 dB above the noise drops the cost by about 100 N.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.types import Link

from . import kernels
from .periodogram import peak_sequential
from .separable import (
    Evaluation,
    Fit,
    Geometry,
    delay_factors,
    evaluate,
    kernel_geometry,
    normalise_theta,
    polish,
    spatial_factors,
)

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


@dataclass(frozen=True)
class GroundModel:
    """Known ground plane for the image method: RSU orientation (local -> map) and the heights
    of the RSU reference and of the CRU antenna above the plane [m]."""

    rotation: FloatArray
    rsu_height_m: float
    cru_height_m: float

    @functools.cached_property
    def rotation_rows(self) -> tuple[tuple[float, float, float], ...]:
        """The rotation as nested floats (scalar arithmetic in :func:`ground_image`)."""
        return tuple((float(r[0]), float(r[1]), float(r[2])) for r in np.asarray(self.rotation))


@dataclass(frozen=True)
class OrderSettings:
    threshold: float
    max_paths: int
    lm_max_iterations: int
    lm_tolerance: float
    ground: GroundModel | None
    split_delay_s: float
    lm_stall_tolerance: float | None = None

    def lm_options(self) -> dict[str, Any]:
        """Keyword arguments of :func:`.separable.polish` (iteration cap and both convergence
        tests)."""
        return {
            "max_iterations": self.lm_max_iterations,
            "tolerance": self.lm_tolerance,
            "stall_tolerance": self.lm_stall_tolerance,
        }


def ground_image(row: FloatArray, ground: GroundModel) -> FloatArray | None:
    """theta (tau, u_x, u_z) of the ground bounce of a UL path theta, or None when the path
    does not look down. The source is put on the plane z = h_CRU along the path's direction
    (front half-space, u_y >= 0; range r = (h_RSU - h_CRU) / -u_z in map), mirrored in the
    ground; tau grows by (|v_image| - r) / c so the clock bias cancels."""
    ux, uz = float(row[1]), float(row[2])
    uy = math.sqrt(max(1.0 - ux * ux - uz * uz, 0.0))
    norm = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / norm, uy / norm, uz / norm
    rot = ground.rotation_rows
    u_map = [rot[i][0] * ux + rot[i][1] * uy + rot[i][2] * uz for i in range(3)]
    drop_m = ground.rsu_height_m - ground.cru_height_m
    if u_map[2] >= -1e-3 or drop_m <= 0.0:
        return None
    r = drop_m / -u_map[2]
    v_img = (r * u_map[0], r * u_map[1], -(ground.rsu_height_m + ground.cru_height_m))
    length = math.sqrt(v_img[0] ** 2 + v_img[1] ** 2 + v_img[2] ** 2)
    # local = R^T v_img / length: columns of R
    v_loc_x = (rot[0][0] * v_img[0] + rot[1][0] * v_img[1] + rot[2][0] * v_img[2]) / length
    v_loc_z = (rot[0][2] * v_img[0] + rot[1][2] * v_img[1] + rot[2][2] * v_img[2]) / length
    return np.array([float(row[0]) + (length - r) / SPEED_OF_LIGHT_MPS, v_loc_x, v_loc_z])


def cell_distance(a: FloatArray, b: FloatArray, geom: Geometry) -> float:
    """Separation of two paths in resolution cells: delay x bandwidth and direction-cosine
    differences x aperture / lambda."""
    bw = geom.n_subcarriers * geom.subcarrier_spacing_hz
    d2 = ((a[0] - b[0]) * bw) ** 2
    if geom.link is Link.UL:
        d2 += ((a[1] - b[1]) * geom.kd_x * geom.n_x / (2 * math.pi)) ** 2
        d2 += ((a[2] - b[2]) * geom.kd_z * geom.n_z / (2 * math.pi)) ** 2
    return math.sqrt(d2)


def cell_distances(a: FloatArray, b: FloatArray, geom: Geometry) -> FloatArray:
    """:func:`cell_distance` of every row of ``a`` [m, n] to every row of ``b`` [k, n]: [m, k]."""
    bw = geom.n_subcarriers * geom.subcarrier_spacing_hz
    d2 = ((a[:, None, 0] - b[None, :, 0]) * bw) ** 2
    if geom.link is Link.UL:
        d2 = d2 + ((a[:, None, 1] - b[None, :, 1]) * (geom.kd_x * geom.n_x / (2 * math.pi))) ** 2
        d2 = d2 + ((a[:, None, 2] - b[None, :, 2]) * (geom.kd_z * geom.n_z / (2 * math.pi))) ** 2
    return np.asarray(np.sqrt(d2), dtype=np.float64)


def _image_proposals(theta: FloatArray, geom: Geometry, ground: GroundModel) -> list[FloatArray]:
    """Ground images of the paths that have no partner near their image and are not
    themselves near another path's image ("near": closer to the image than 0.3 times the
    image's distance from its source)."""
    p = theta.shape[0]
    seeds = [ground_image(theta[i], ground) for i in range(p)]
    have = [i for i in range(p) if seeds[i] is not None]
    if not have:
        return []
    seed_rows = np.array([seeds[i] for i in have])
    dist = cell_distances(seed_rows, theta, geom)  # [seed of path have[r], path j]
    own = dist[np.arange(len(have)), have]
    near = dist < 0.3 * own[:, None]  # near[r, j]: path j near the image of path have[r]
    out: list[FloatArray] = []
    for r, i in enumerate(have):
        paired = any(near[r, j] for j in range(p) if j != i)
        is_bounce = any(near[q, i] for q, k in enumerate(have) if k != i)
        if not paired and not is_bounce:
            out.append(normalise_theta(seed_rows[r][None, :], geom)[0])
    return out


def _with(theta: FloatArray, row: FloatArray) -> FloatArray:
    return np.concatenate([theta, row[None, :]], axis=0)


def reseed_bounces(
    ymat: ComplexArray, fit: Fit, geom: Geometry, noise_variance_w: float, settings: OrderSettings
) -> tuple[Fit, int]:
    """Escape the local optima of a LoS + ground pair: for each path j that sits within one
    resolution cell of the ground image of a path i, restart j from that image (image method)
    and keep the re-polished fit when its cost is lower."""
    if settings.ground is None or geom.link is not Link.UL or fit.theta.shape[0] < 2:
        return fit, 0
    n_iter = 0
    for i in range(fit.theta.shape[0]):
        seed = ground_image(fit.theta[i], settings.ground)
        if seed is None:
            continue
        seed = normalise_theta(seed[None, :], geom)[0]
        dists = [cell_distance(seed, fit.theta[j], geom) if j != i else math.inf for j in range(fit.theta.shape[0])]
        j = int(np.argmin(dists))
        if dists[j] > 1.0:
            continue
        start = fit.theta.copy()
        start[j] = seed
        trial = polish(
            ymat,
            start,
            geom,
            noise_variance_w,
            **settings.lm_options(),
        )
        n_iter += trial.n_iterations
        if trial.cost < fit.cost - settings.lm_tolerance:
            fit = trial
    return fit, n_iter


def removal_rises(fit: Fit, geom: Geometry, noise_variance_w: float) -> FloatArray:
    """Cost rise [sigma^2] from removing each path with the others fixed and the gains re-solved:
    |rho_i|^2 / [G^-1]_ii / sigma^2 with G = A^H A the gain normal matrix (the least-squares
    deletion formula; equal to re-evaluating without the path). Compiled
    (``core.kernels``) when numba is available, else :func:`removal_rises_numpy`."""
    if kernels.AVAILABLE and fit.theta.shape[0]:
        return kernels.removal_rises(fit.theta, fit.gains, kernel_geometry(geom)) / noise_variance_w
    return removal_rises_numpy(fit, geom, noise_variance_w)


def removal_rises_numpy(fit: Fit, geom: Geometry, noise_variance_w: float) -> FloatArray:
    """:func:`removal_rises` in numpy (the oracle of the compiled kernel)."""
    s0, _, _ = spatial_factors(fit.theta, geom)
    d0, _ = delay_factors(fit.theta[:, 0], geom)
    gram = (s0.conj() @ s0.T) * (d0.conj() @ d0.T)
    try:
        inv_diag = np.real(np.diag(np.linalg.inv(gram)))
    except np.linalg.LinAlgError:
        return np.zeros(fit.theta.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        rises = np.abs(fit.gains) ** 2 / inv_diag / noise_variance_w
    return np.asarray(np.where(np.isfinite(rises) & (inv_diag > 0), rises, 0.0), dtype=np.float64)


def prune(
    ymat: ComplexArray, fit: Fit, geom: Geometry, noise_variance_w: float, settings: OrderSettings, *, repolish: bool
) -> tuple[Fit, int]:
    """Remove paths the GLRT rejects (module doc); returns the fit and the LM iterations.

    The path with the smallest removal rise (others fixed) goes when that rise is below the
    threshold; when it is below ``4 x threshold`` (and ``repolish``) the exact backward test is
    made: the reduced model is polished and the path goes if the polished rise is below the
    threshold (a stale warm-start path that the others have bent around).
    """
    n_iter = 0
    while fit.theta.shape[0] > 0:
        rises = removal_rises(fit, geom, noise_variance_w)
        i = int(np.argmin(rises))
        if rises[i] >= (4.0 if repolish else 1.0) * settings.threshold:
            break
        reduced = np.delete(fit.theta, i, axis=0)
        if repolish:
            trial = polish(
                ymat,
                reduced,
                geom,
                noise_variance_w,
                **settings.lm_options(),
            )
            n_iter += trial.n_iterations
            if rises[i] >= settings.threshold and trial.cost - fit.cost >= settings.threshold:
                break
            fit = trial
        else:
            ev = evaluate(ymat, reduced, geom, noise_variance_w)
            fit = Fit(ev.theta, ev.gains, ev.cost, 0, True, ev.residual)
    return fit, n_iter


def grow(
    ymat: ComplexArray, fit: Fit, geom: Geometry, noise_variance_w: float, settings: OrderSettings
) -> tuple[Fit, int]:
    """Add paths while the GLRT accepts them (module doc); returns the fit and LM iterations."""
    n_iter = 0
    for _ in range(2 * settings.max_paths + 2):
        p = fit.theta.shape[0]
        if p >= settings.max_paths:
            break
        # (proposal, evaluation of the model with it added when already computed)
        trials: list[tuple[FloatArray, Evaluation | None]] = []
        if settings.ground is not None and geom.link is Link.UL and p:
            images = _image_proposals(fit.theta, geom, settings.ground)
            if images:
                evs = [evaluate(ymat, _with(fit.theta, s), geom, noise_variance_w) for s in images]
                k = int(np.argmax([fit.cost - e.cost for e in evs]))
                trials.append((images[k], evs[k]))
        if geom.link is Link.DL and p:
            i0 = int(np.argmin(fit.theta[:, 0]))
            first = fit.theta[i0]
            alone = all(cell_distance(first, fit.theta[j], geom) > 1.0 for j in range(p) if j != i0)
            if alone:  # the earliest path has no partner in its resolution cell yet
                trials.append((first + settings.split_delay_s, None))
        peak = normalise_theta(peak_sequential(fit.residual, geom)[None, :], geom)[0]
        peak_ev = evaluate(ymat, _with(fit.theta, peak), geom, noise_variance_w)
        if fit.cost - peak_ev.cost > 0.5 * settings.threshold:
            trials.insert(0, (peak, peak_ev))
        best: Fit | None = None
        for row, start in trials:
            trial = polish(
                ymat,
                _with(fit.theta, row),
                geom,
                noise_variance_w,
                **settings.lm_options(),
                abort_above=fit.cost - settings.threshold,
                start=start,
            )
            n_iter += trial.n_iterations
            if fit.cost - trial.cost > settings.threshold:
                best = trial
                break
        if best is None:
            break
        fit, n = prune(ymat, best, geom, noise_variance_w, settings, repolish=True)
        n_iter += n
    return fit, n_iter


__all__ = [
    "GroundModel",
    "OrderSettings",
    "cell_distance",
    "cell_distances",
    "ground_image",
    "grow",
    "prune",
    "removal_rises",
    "removal_rises_numpy",
    "reseed_bounces",
]
