"""Position-error-bound maps of a scene's ground plane (docs/sweeps.md, "Bound maps").

At every point x = (x, y, H) of a grid at the CRU antenna height H, the ray tracer gives the
paths from the RSU reference point (LoS and bounces up to second order), and
:func:`v2x_channel_sim.core.simulate.path_sets` their parameters on both links (clock bias
b = 0, the bound does not depend on it; CRU heading +y). The Fisher information of each link
with gains as nuisance gives the equivalent information of the channel parameters eta, and
with T = d eta / d(x, y, b) (height known) the position information

    J(x, y) = Schur_b(T^T F_eta T)                              [2, 2] [1/m^2]

(clock bias b marginalised by the Schur complement), whose inverse bounds the covariance of
any unbiased RTT fix (docs/conventions.md, "Position fix, EECLB and gating"). The map shows
sqrt(trace J^-1) [m] and, along and across the lane, sqrt(u^T J^-1 u) with u the lane's unit
direction (and its normal).

Bounds: ``los``: the LoS path of both links alone (F_eta = diag(J_DL, J_UL) of eta =
[tau_DL, tau_UL, az, el], each the LoS path's equivalent Fisher information with its gain as
nuisance, v2x_tracker.core.eeclb.los_equivalent_fim), T from the LoS geometry
(v2x_msgs_py.core.geometry.los_channel_jacobian without the z column). A point without LoS
has no ``los`` bound (inf) and is marked.

Points inside a building are NaN. Everything here is per point and deterministic, so a map
is split into row chunks (:func:`map_chunk`) that run on any engine (:mod:`.engine`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_channel_sim.core.raytrace import RayPath, trace
from v2x_channel_sim.core.scene import Scene
from v2x_channel_sim.core.simulate import path_sets
from v2x_msgs_py.core.geometry import los_channel_jacobian
from v2x_msgs_py.types import PathSet
from v2x_tracker.core.eeclb import los_equivalent_fim

FloatArray = npt.NDArray[np.float64]

#: The bounds a map holds, in this order along the ``information`` axis.
BOUNDS: tuple[str, ...] = ("los",)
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


def los_position_information(scene: Scene, position_m: FloatArray, dl: PathSet, ul: PathSet, los: int) -> FloatArray:
    """J [2, 2] of the ``los`` bound (module doc) at a point whose LoS path is index ``los``."""
    cfg = scene.system
    sigma2 = cfg.noise_variance_w
    f_eta = np.zeros((4, 4))
    dl_fim = los_equivalent_fim(float(dl.delay_s[los]), 0.0, 0.0, complex(dl.gain[los]), cfg, dl.link, sigma2)
    f_eta[0, 0] = dl_fim[0, 0]
    f_eta[1:, 1:] = los_equivalent_fim(
        float(ul.delay_s[los]), float(ul.azimuth_rad[los]), float(ul.elevation_rad[los]), complex(ul.gain[los]),
        cfg, ul.link, sigma2,
    )  # fmt: skip
    with np.errstate(invalid="ignore", divide="ignore"):  # straight below the RSU: no azimuth, no information
        t = los_channel_jacobian(position_m, scene.rsu_position, scene.rotation)[:, [0, 1, 3]]  # z known
    if not np.all(np.isfinite(t)):
        return np.zeros((2, 2))
    return schur(t.T @ f_eta @ t, 2)


def schur(fim: FloatArray, n_keep: int) -> FloatArray:
    """Equivalent information of the first ``n_keep`` parameters, the rest nuisance:
    A - B D^-1 B^T (a singular nuisance block gives no information: zeros)."""
    a, b, d = fim[:n_keep, :n_keep], fim[:n_keep, n_keep:], fim[n_keep:, n_keep:]
    if d.size == 0:
        return np.array(a, dtype=np.float64)
    try:
        out = a - b @ np.linalg.solve(d, b.T)
    except np.linalg.LinAlgError:
        return np.zeros((n_keep, n_keep))
    return np.asarray(0.5 * (out + out.T), dtype=np.float64)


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


def point_information(scene: Scene, position_m: FloatArray, geom: PointGeometry) -> FloatArray:
    """J of every bound in :data:`BOUNDS` [n_bounds, 2, 2]; NaN inside buildings, zeros where a
    bound has no information (no LoS)."""
    out = np.zeros((len(BOUNDS), 2, 2))
    if geom.inside:
        return np.full_like(out, np.nan)
    if not geom.los:
        return out
    dl, ul = path_sets(scene, geom.paths, 0)
    los = next(i for i, p in enumerate(geom.paths) if p.type == "los")
    out[0] = los_position_information(scene, position_m, dl, ul, los)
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


def map_chunk(scene: Scene, points_m: FloatArray) -> dict[str, Any]:
    """The map at ``points_m`` [N, 3]: ``inside`` [N], ``los`` [N], ``behind`` [N], ``n_paths`` [N],
    ``information`` [N, n_bounds, 2, 2] [1/m^2] and ``bound_m`` / ``lateral_m`` / ``along_m``
    [N, n_bounds] [m] (module doc)."""
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    n, nb = pts.shape[0], len(BOUNDS)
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
        info = point_information(scene, p, geom)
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
