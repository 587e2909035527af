"""Position-error-bound maps of a scene's ground plane (docs/sweeps.md, "Bound maps").

At every point x = (x, y, H) of a grid at the CRU antenna height H, the ray tracer gives the
paths from the RSU reference point (LoS and bounces up to second order), and the Fisher
information of both links the equivalent 2 x 2 information of the horizontal position (height
known; gains and the clock bias nuisance),

    J(x, y) = Schur_(x, y)( sum_l T_l^T Xi_l T_l )              [2, 2] [1/m^2]

with Xi_l the Fisher information of link l at the true path parameters and T_l their
derivatives with respect to (x, y, c b): one observation model, the tracker's per-position
information (v2x_tracker.core.pcrb.position_information, through
:func:`v2x_bringup.evaluation.core.bounds.position_bound_information`; docs/tracker.md, "Posterior CRB"). Its inverse
bounds the covariance of any unbiased RTT fix (docs/conventions.md, "Position fix, EECLB and
gating"). The map shows sqrt(trace J^-1) [m] and, along and across the lane, sqrt(u^T J^-1 u)
with u the lane's unit direction (and its normal).

Bounds (:data:`BOUNDS`): ``los``, the LoS path alone; ``scene``, every path with its delay and
direction following from the position through the scene (image method); ``free``, every path
but the LoS a free nuisance on each link (the EECLB-NLOS at the true parameters, vacuous
wherever the DL's paths share one delay cell). A point without LoS has no bound (the variants
need the LoS path: inf) and is marked.

The bound is local (near the truth). A planar array measures the direction cosines along its
axes only, so a direction and its mirror in the array's plane (local y -> -y) give the same
observation: wherever the LoS leaves the RSU behind that plane (``behind``: (x - x_RSU) . b < 0,
b the boresight R [0, 1, 0]) an estimator that reports directions in front of the array
(|az| <= 90 deg) places the fix at the mirror point, however small the bound.

Points inside a building are NaN. Everything here is per point and deterministic, so a map is
split into row chunks (:func:`map_chunk`) that run on any engine (:mod:`.engine`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_channel_sim.core.raytrace import RayPath, trace
from v2x_channel_sim.core.scene import Scene

from ...evaluation.core.bounds import BOUND_VARIANTS, position_bound_information

FloatArray = npt.NDArray[np.float64]

#: Every bound (module doc), in this order along the ``information`` axis of the lane.
BOUNDS: tuple[str, ...] = BOUND_VARIANTS
#: The bounds of a map's grid: the free-nuisance bound (vacuous where it matters, and as
#: costly as the scene's) is computed along the lane only, unless asked for.
GRID_BOUNDS: tuple[str, ...] = ("los", "scene")
#: Lane statistic of docs/sweeps.md: the fraction of the lane with a bound at most this [m].
LANE_THRESHOLD_M = 0.5
MAX_ORDER = 2


@dataclass(frozen=True)
class MapGrid:
    """Cell centres x_m [Nx], y_m [Ny] [m] at height_m above the ground plane [m]."""

    x_m: FloatArray
    y_m: FloatArray
    height_m: float

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.y_m.shape[0]), int(self.x_m.shape[0]))

    def row(self, j: int) -> FloatArray:
        """The points of row j (y = y_m[j]) [Nx, 3] in map coordinates [m]."""
        pts = np.empty((self.x_m.shape[0], 3))
        pts[:, 0] = self.x_m
        pts[:, 1] = self.y_m[j]
        pts[:, 2] = self.height_m
        return pts


def scene_extent_m(scene: Scene) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the buildings, the RSU and the trajectory [m]."""
    pts = [np.asarray(scene.rsu_position_m)[:2], *scene.build_trajectory().positions_m[:, :2]]
    for b in scene.boxes:
        pts += [b.lo_m[:2], b.hi_m[:2]]
    arr = np.array(pts)
    return float(arr[:, 0].min()), float(arr[:, 0].max()), float(arr[:, 1].min()), float(arr[:, 1].max())


def map_grid(
    scene: Scene,
    *,
    resolution_m: float = 1.0,
    height_m: float | None = None,
    extent_m: tuple[float, float, float, float] | None = None,
) -> MapGrid:
    """The grid of a map: cells of ``resolution_m`` over ``extent_m`` (default
    :func:`scene_extent_m`, both ends included), at the trajectory's antenna height above
    the ground plane unless ``height_m`` is given."""
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"resolution_m={resolution_m!r} must be a positive number [m]")
    x0, x1, y0, y1 = extent_m if extent_m is not None else scene_extent_m(scene)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"extent_m={(x0, x1, y0, y1)!r} must have x_max > x_min and y_max > y_min")
    if height_m is None:
        height_m = float(scene.build_trajectory().positions_m[0, 2]) - scene.ground_z_m
    if not (math.isfinite(height_m) and height_m > 0):
        raise ValueError(f"height_m={height_m!r} must be a positive number above the ground [m]")

    def axis(lo: float, hi: float) -> FloatArray:
        n = math.floor((hi - lo) / resolution_m + 1e-9) + 1
        return np.asarray(lo + resolution_m * np.arange(n), dtype=np.float64)

    return MapGrid(axis(x0, x1), axis(y0, y1), float(height_m) + scene.ground_z_m)


def inside_building(scene: Scene, points_m: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """[N] True where a point lies in a building (or on its surface)."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(p.shape[0], dtype=bool)
    for b in scene.boxes:
        out |= np.all((p >= b.lo_m - 1e-6) & (p <= b.hi_m + 1e-6), axis=1)
    return out


def bound_from_information(info: FloatArray, direction: FloatArray | None = None) -> float:
    """sqrt(trace J^-1) [m], or sqrt(u^T J^-1 u) along unit ``direction``; inf where J is
    singular or not positive definite."""
    if not np.all(np.isfinite(info)):
        return math.inf
    w = np.linalg.eigvalsh(info)
    if w[0] <= 1e-12 * max(w[-1], 1e-300):
        return math.inf
    cov = np.linalg.inv(info)
    v = float(np.trace(cov)) if direction is None else float(direction @ cov @ direction)
    return math.sqrt(v) if v > 0 else math.inf


@dataclass(frozen=True)
class PointGeometry:
    """What the tracer says about one point."""

    inside: bool
    los: bool
    paths: list[RayPath]


def point_geometry(scene: Scene, position_m: FloatArray) -> PointGeometry:
    if inside_building(scene, position_m)[0]:
        return PointGeometry(True, False, [])
    paths = trace(scene, scene.rsu_position, position_m, max_order=MAX_ORDER)
    return PointGeometry(False, any(p.type == "los" for p in paths), paths)


def point_information(
    scene: Scene, position_m: FloatArray, geom: PointGeometry, bounds: tuple[str, ...] = BOUNDS
) -> FloatArray:
    """J of every bound in ``bounds`` [n_bounds, 2, 2]; NaN inside buildings, zeros where
    there is no LoS (no information the variants can use)."""
    out = np.zeros((len(bounds), 2, 2))
    if geom.inside:
        return np.full_like(out, np.nan)
    if not geom.los:
        return out
    for b, variant in enumerate(bounds):
        out[b] = position_bound_information(scene, position_m, variant=variant, ray_paths=geom.paths)
    return out


def lane_direction(scene: Scene) -> FloatArray:
    """Unit horizontal direction of the trajectory (first to last position) [2]."""
    pos = scene.build_trajectory().positions_m
    d = pos[-1, :2] - pos[0, :2]
    n = float(np.hypot(d[0], d[1]))
    return np.array([0.0, 1.0]) if n == 0 else d / n


def boresight(scene: Scene) -> FloatArray:
    """The array's boresight in ``map``: R [0, 1, 0] (docs/conventions.md, "Frames and geometry")."""
    return np.asarray(scene.rotation @ np.array([0.0, 1.0, 0.0]), dtype=np.float64)


def behind_array(scene: Scene, points_m: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """[N] True where the direction from the RSU lies behind the array's plane (module doc)."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    return np.asarray((p - scene.rsu_position) @ boresight(scene) < 0.0)


def map_chunk(scene: Scene, points_m: FloatArray, bounds: tuple[str, ...] = BOUNDS) -> dict[str, Any]:
    """The map at ``points_m`` [N, 3]: ``inside`` [N], ``los`` [N], ``behind`` [N], ``n_paths`` [N],
    ``information`` [N, n_bounds, 2, 2] [1/m^2] and ``bound_m`` / ``lateral_m`` / ``along_m``
    [N, n_bounds] [m] for each of ``bounds`` (module doc)."""
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    n, nb = pts.shape[0], len(bounds)
    u = lane_direction(scene)
    normal = np.array([u[1], -u[0]])
    out: dict[str, Any] = {
        "inside": np.zeros(n, dtype=bool),
        "los": np.zeros(n, dtype=bool),
        "behind": behind_array(scene, pts),
        "n_paths": np.zeros(n, dtype=np.int64),
        "information": np.zeros((n, nb, 2, 2)),
        "bound_m": np.full((n, nb), np.nan),
        "lateral_m": np.full((n, nb), np.nan),
        "along_m": np.full((n, nb), np.nan),
    }
    for i, p in enumerate(pts):
        geom = point_geometry(scene, p)
        info = point_information(scene, p, geom, bounds)
        out["inside"][i], out["los"][i], out["n_paths"][i] = geom.inside, geom.los, len(geom.paths)
        out["information"][i] = info
        if geom.inside:
            continue
        for b in range(nb):
            out["bound_m"][i, b] = bound_from_information(info[b])
            out["lateral_m"][i, b] = bound_from_information(info[b], normal)
            out["along_m"][i, b] = bound_from_information(info[b], u)
    return out


def stack_chunks(chunks: list[dict[str, Any]], shape: tuple[int, int]) -> dict[str, Any]:
    """Row chunks (in row order) -> arrays of the map's shape [Ny, Nx, ...]."""
    return {k: np.concatenate([c[k] for c in chunks]).reshape(*shape, *chunks[0][k].shape[1:]) for k in chunks[0]}


def lane_statistics(bound_m: FloatArray, threshold_m: float = LANE_THRESHOLD_M) -> dict[str, float]:
    """Of a bound along the lane [K]: the fraction at most ``threshold_m``, median, p90, max."""
    b = np.asarray(bound_m, dtype=np.float64)
    finite = np.where(np.isnan(b), np.inf, b)
    return {
        "fraction_at_most_threshold": float(np.mean(finite <= threshold_m)),
        "threshold_m": float(threshold_m),
        "median_m": float(np.median(finite)),
        "p90_m": float(np.percentile(finite, 90)),
        "max_m": float(np.max(finite)),
    }
