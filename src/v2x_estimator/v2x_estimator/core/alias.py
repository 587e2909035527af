"""Endfire aliases of the direction cosines (UL, after the ML polish).

docs/conventions.md, "Frames and geometry" and "Channel-parameter estimation". The array sees a
path only through the phases ``kd_x u_x`` per horizontal and ``kd_z u_z`` per vertical element
step ([a_x]_n = exp(j kd_x n u_x), [a_z]_n = exp(j kd_z n u_z), u_x = cos(el) sin(az),
u_z = sin(el); ``separable`` module doc), so u and u -+ 2 pi / kd give the same model. At
lambda/2 spacing (kd = pi) the grating period is 2: phases pi u and pi (u -+ 2) coincide. The
physical directions are the visible disk u_x^2 + u_z^2 <= 1 (u_y >= 0,
front half-space). For |u| near 1 (endfire) the alias u -+ 2 is just outside the disk, and its
fold back into the disk, the mirrored direction -u on the opposite endfire side, differs in
phase per element from u by only 2 pi (1 - |u|):

* two directions whose phase slopes differ by less than one Rayleigh cell 2 pi / N are not
  resolved by an N-element axis, so u and its mirror -u are near-aliases when
  2 (1 - |u|) < 2 / N, i.e. ``|u| > 1 - 1/N`` (:func:`alias_threshold`). Horizontal axis,
  N_x = 4: |u_x| > 0.75 (az beyond about 49 deg at el = 0; on the lane of the default scene
  |y| > ~10 m; the lane ends, az = 88-89 deg, sit at 1 - |u_x| = 0.008-0.018).
* Vertical axis, N_z = 2 at lambda/2: an elevation alias exists as well, for |u_z| > 0.5
  (|el| > 30 deg: a path from below near the foot of the RSU, |y| < ~15 m on the default lane,
  has a near-alias from above). It is handled by the same test.

Two steps, only for paths near an edge (step 1 is optional, ``EstimatorParams.endfire_mirror``:
it costs a joint polish per flagged path; step 2 a few cost evaluations):

1. :func:`mirror_candidates`: for every path past the threshold on an axis, the mirrored start
   (that cosine -> -u, the other cosine re-optimised over its visible range on a grid with the
   gains re-solved by least squares, and the path's ground-image partner, if any, moved with
   it by the image method) is polished jointly with all paths by ``separable.polish`` (the
   estimator's ML polish), and the fit with the lower ML cost is kept.
2. :func:`visible_representative`: a path the polish left outside the visible disk (noise, made
   large by an unresolved ground bounce) has no physical direction; it is reported at the
   visible-disk point (projection of itself or of one of its aliases) with the lowest
   cost, the other paths fixed and the gains re-solved. Without this step the sign of such a
   path's azimuth is decided by which side of u_x = +-1 its phase happens to fall.

The ML polish itself works on the periodic phases (``separable.normalise_theta``) and so is not
stopped at an edge: a start on the wrong endfire side walks across u_x = +-1 to the right one
whenever the likelihood prefers it. Measured on the ray-traced lane (docs/estimator.md,
"Endfire aliases"), the wrong-sign LoS estimates at the lane ends are not a basin the polish
cannot leave: they are fits of the unresolved LoS + ground-bounce pair whose cost is at most
a few sigma^2 above (mostly below) the true parameters', i.e. the free pair does not tell the
sides apart there (the image-constrained pair does; see the docs).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.model import mirror_alias_threshold
from v2x_msgs_py.types import Link

from .glrt import OrderSettings, cell_distance, ground_image
from .separable import Fit, Geometry, evaluate, normalise_theta, polish

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

#: Points of the grid over the other direction cosine when a path is mirrored.
GRID_POINTS = 25
#: Radius just inside the visible disk for projected directions (keeps u_x = +1 from being
#: normalised to -1 by the [-1, 1) convention of ``normalise_theta``).
_INSIDE = 1.0 - 1e-12


def alias_threshold(n_elements: int, kd_rad: float = math.pi) -> float:
    """|u| beyond which u and its mirror -u are within one Rayleigh cell (the shared
    :func:`v2x_msgs_py.core.model.mirror_alias_threshold`: 1 - 1/N at lambda/2)."""
    return mirror_alias_threshold(n_elements, kd_rad)


def _partner(theta: FloatArray, i: int, geom: Geometry, settings: OrderSettings) -> int | None:
    """Index of the path within one resolution cell of path i's ground image (its bounce)."""
    if settings.ground is None or theta.shape[0] < 2:
        return None
    seed = ground_image(theta[i], settings.ground)
    if seed is None:
        return None
    seed = normalise_theta(seed[None, :], geom)[0]
    best, best_d = None, 1.0
    for j in range(theta.shape[0]):
        if j != i:
            d = cell_distance(seed, theta[j], geom)
            if d <= best_d:
                best, best_d = j, d
    return best


def _mirrored_start(
    ymat: ComplexArray,
    theta: FloatArray,
    i: int,
    col: int,
    geom: Geometry,
    noise_variance_w: float,
    settings: OrderSettings,
) -> FloatArray:
    """theta with path i's cosine ``col`` mirrored (-u, folded into the visible disk) and the
    other cosine re-optimised on a grid (gains by least squares); the ground-image partner of
    path i follows its image."""
    other = 3 - col
    j = _partner(theta, i, geom, settings)
    u = -float(theta[i, col])
    u = max(-_INSIDE, min(_INSIDE, u))
    reach = math.sqrt(max(_INSIDE**2 - u * u, 0.0))
    values = np.concatenate([np.linspace(-reach, reach, GRID_POINTS), [float(theta[i, other])]])
    best_cost, best = math.inf, theta
    for v in values:
        cand = theta.copy()
        cand[i, col] = u
        cand[i, other] = max(-reach, min(reach, float(v)))
        if j is not None and settings.ground is not None:
            img = ground_image(cand[i], settings.ground)
            if img is not None:
                cand[j] = normalise_theta(img[None, :], geom)[0]
        cost = evaluate(ymat, cand, geom, noise_variance_w).cost
        if cost < best_cost:
            best_cost, best = cost, cand
    return best


def mirror_candidates(
    ymat: ComplexArray, fit: Fit, geom: Geometry, noise_variance_w: float, settings: OrderSettings
) -> tuple[Fit, int]:
    """Step 1 of the module doc: for every UL path past :func:`alias_threshold` on an axis,
    polish all paths jointly from the mirrored start and keep the lower-cost fit (the ML
    choice between the two endfire sides). Returns (fit, LM iterations spent)."""
    if geom.link is not Link.UL or fit.theta.shape[0] == 0:
        return fit, 0
    thresholds = {1: alias_threshold(geom.n_x, geom.kd_x), 2: alias_threshold(geom.n_z, geom.kd_z)}
    n_iter = 0
    for i in range(fit.theta.shape[0]):
        for col, thr in thresholds.items():
            if not abs(float(fit.theta[i, col])) > thr:
                continue
            start = _mirrored_start(ymat, fit.theta, i, col, geom, noise_variance_w, settings)
            trial = polish(
                ymat,
                start,
                geom,
                noise_variance_w,
                **settings.lm_options(),
                abort_above=fit.cost,
            )
            n_iter += trial.n_iterations
            if trial.cost < fit.cost - settings.lm_tolerance:
                fit = trial
    return fit, n_iter


def _aliases(row: FloatArray, geom: Geometry) -> list[tuple[float, float]]:
    """(u_x, u_z) of the path and of its aliases one grating period away on each axis."""
    px, pz = 2.0 * math.pi / geom.kd_x, 2.0 * math.pi / geom.kd_z
    ux, uz = float(row[1]), float(row[2])
    return [(ux + a * px, uz + b * pz) for a in (0, -1, 1) for b in (0, -1, 1)]


def _projections(ux: float, uz: float) -> list[tuple[float, float]]:
    """Visible-disk points for (u_x, u_z): itself when inside; else the radial projection and
    the projections along each axis (the other cosine kept) where they exist."""
    r = math.hypot(ux, uz)
    if r <= 1.0:
        return [(ux, uz)]
    out = [(ux * _INSIDE / r, uz * _INSIDE / r)]
    if abs(uz) < _INSIDE:
        out.append((math.copysign(math.sqrt(_INSIDE**2 - uz * uz), ux), uz))
    if abs(ux) < _INSIDE:
        out.append((ux, math.copysign(math.sqrt(_INSIDE**2 - ux * ux), uz)))
    return out


def visible_representative(ymat: ComplexArray, fit: Fit, geom: Geometry, noise_variance_w: float) -> Fit:
    """Step 2 of the module doc: every UL path outside the visible disk (u_x^2 + u_z^2 > 1) is
    moved to the lowest-cost projection onto the disk (radial, or along u_x or u_z) of itself
    or of one of its aliases (other paths fixed, gains re-solved); the returned fit's cost and gains are those
    of the moved parameters (the reported model). Visible paths are untouched."""
    if geom.link is not Link.UL or fit.theta.shape[0] == 0:
        return fit
    theta = fit.theta
    radius = np.hypot(theta[:, 1], theta[:, 2])
    outside = np.flatnonzero(radius > 1.0)
    if outside.size == 0:
        return fit
    theta = theta.copy()
    ev = None
    for i in outside:
        best_cost, best_row = math.inf, theta[i]
        seen: list[tuple[float, float]] = []
        for ux, uz in _aliases(theta[i], geom):
            r = math.hypot(ux, uz)
            if r > 2.0:  # far outside: its projection is a different direction, not an alias
                continue
            for point in _projections(ux, uz):
                if any(abs(point[0] - a) < 1e-12 and abs(point[1] - b) < 1e-12 for a, b in seen):
                    continue
                seen.append(point)
                cand = theta.copy()
                cand[i, 1], cand[i, 2] = point
                cost = evaluate(ymat, cand, geom, noise_variance_w).cost
                if cost < best_cost:
                    best_cost, best_row = cost, cand[i].copy()
        theta[i] = best_row
    ev = evaluate(ymat, theta, geom, noise_variance_w)
    return Fit(theta, ev.gains, ev.cost, fit.n_iterations, fit.converged, ev.residual)


def resolve_aliases(
    ymat: ComplexArray,
    fit: Fit,
    geom: Geometry,
    noise_variance_w: float,
    settings: OrderSettings,
    *,
    mirror: bool = False,
) -> tuple[Fit, int]:
    """Step 1 (only with ``mirror``) and step 2 of the module doc (UL; the DL has no
    directions): (fit, LM iterations). Step 1 is off by default: on the ray-traced lane it did
    not lower the wrong-sign rate and cost tens of ms per lane-end exchange
    (docs/estimator.md, "Endfire aliases")."""
    n_iter = 0
    if mirror:
        fit, n_iter = mirror_candidates(ymat, fit, geom, noise_variance_w, settings)
    return visible_representative(ymat, fit, geom, noise_variance_w), n_iter


__all__ = ["GRID_POINTS", "alias_threshold", "mirror_candidates", "resolve_aliases", "visible_representative"]
