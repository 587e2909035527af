"""The posterior CRB of a pass through a scene: the yardstick of the score and the study.

The ray-traced paths of the scene at each CRU position give each path's image map (its
reflecting faces) and complex gain; v2x_tracker.core.pcrb turns them into the position
information Y_k [2, 2] of both links and runs the information recursion of the tracker's motion
model from the prior covariance P_0 (docs/tracker.md, "Posterior CRB"). ``v2x-score`` draws it
beside a recorded run, ``v2x-study`` and ``v2x-sweep`` tabulate RMSE / PCRB, ``v2x-map`` maps
the per-position bound.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from v2x_channel_sim.core.raytrace import RayPath, scene_faces, trace
from v2x_channel_sim.core.scene import Scene
from v2x_channel_sim.core.simulate import path_sets
from v2x_msgs_py.core.geometry import rotation_matrix
from v2x_tracker.core import pcrb

from ...errors import StudyError

FloatArray = npt.NDArray[np.float64]

#: P_0 of the studies' prior, diag(1 m^2, 1 m^2, 1 (m/s)^2, 1 (m/s)^2) (docs/conventions.md,
#: "Tracking filter"): the Monte Carlo runs draw their prior from it and the PCRB starts from it.
PRIOR_COVARIANCE = np.diag([1.0, 1.0, 1.0, 1.0])

#: The PCRB variants drawn and tabulated (v2x_tracker.core.pcrb): LoS only, every path with its
#: parameters following from the position through the scene, every other path a free nuisance.
BOUND_VARIANTS: tuple[str, ...] = pcrb.BOUND_VARIANTS


def bound_paths(scene: Scene, ray_paths: list[RayPath], *, cru_heading_rad: float = math.pi / 2
                ) -> tuple[tuple[pcrb.PathGeometry, ...], npt.NDArray[np.complex128]]:
    """(geometry, gain [P]) of ray-traced paths (RSU -> CRU, v2x_channel_sim.core.raytrace.trace)
    for v2x_tracker.core.pcrb.position_information: each path's image map from its faces (in
    propagation order from the CRU, the reverse of the tracer's) and its complex gain as the
    simulator forms it, rho = sqrt(P_T / S) g sqrt(G_RSU G_CRU) (the same on both links; the RSU
    pattern at the departure direction in the array frame, the CRU pattern at the arrival
    direction in the CRU frame, heading ``cru_heading_rad`` from map x)."""
    faces = scene_faces(scene)
    geometry = tuple(pcrb.PathGeometry.from_reflections(faces.normal[list(p.faces[::-1])],
                                                         faces.offset[list(p.faces[::-1])])
                     if p.faces else pcrb.PathGeometry.los() for p in ray_paths)
    _, ul = path_sets(scene, ray_paths, 0, cru_rotation=rotation_matrix(0.0, 0.0, cru_heading_rad - math.pi / 2))
    return geometry, np.asarray(ul.gain, dtype=np.complex128)


def position_bound_information(scene: Scene, position_m: npt.ArrayLike, *, variant: str = "scene",
                               ray_paths: list[RayPath] | None = None, max_order: int = 2,
                               cru_heading_rad: float = math.pi / 2, height_known: bool = True) -> FloatArray:
    """Y [2, 2] [1/m^2]: the position information of both links at one CRU position from the
    scene's ray-traced paths (traced here unless given), v2x_tracker.core.pcrb.position_information
    with ``variant`` ``los`` | ``scene`` | ``free``. Raises StudyError where there is no LoS."""
    paths = trace(scene, scene.rsu_position, position_m, max_order=max_order) if ray_paths is None else ray_paths
    if not paths or paths[0].faces:
        raise StudyError(f"no line of sight at {np.asarray(position_m).tolist()}: the bounds need the LoS path")
    geometry, rho = bound_paths(scene, paths, cru_heading_rad=cru_heading_rad)
    return pcrb.position_information(position_m, geometry, rho, rho, scene.system,
                                       variant=variant, height_known=height_known)  # type: ignore[arg-type]


def trajectory_pcrb(scene: Scene, positions_m: npt.ArrayLike, stamps_ns: npt.ArrayLike, *, variant: str,
                    traced: list[list[RayPath]] | None = None, headings_rad: npt.ArrayLike | None = None,
                    sigma_a_mps2: float = 0.1, predict_step_s: float = 0.01,
                    prior_covariance: npt.ArrayLike | None = None) -> FloatArray:
    """sqrt(trace) of the position block of the PCRB [K] [m] along CRU positions [K, 3] at
    ``stamps_ns`` [K] (v2x_tracker.core.pcrb.pcrb, the study's prior covariance P_0 at the first
    stamp unless given): the ray-traced paths at each position (``traced``, or traced here), the
    per-position information of both links (:func:`position_bound_information`); a position
    without a LoS path adds no information."""
    pos = np.asarray(positions_m, dtype=np.float64)
    heading = np.full(pos.shape[0], math.pi / 2) if headings_rad is None else np.asarray(headings_rad, float)
    info = np.zeros((pos.shape[0], 2, 2))
    for k in range(pos.shape[0]):
        paths = trace(scene, scene.rsu_position, pos[k]) if traced is None else traced[k]
        if paths and not paths[0].faces:
            info[k] = position_bound_information(scene, pos[k], variant=variant, ray_paths=paths,
                                                 cru_heading_rad=float(heading[k]))
    p0 = PRIOR_COVARIANCE if prior_covariance is None else np.asarray(prior_covariance, dtype=np.float64)
    p = pcrb.pcrb(info, stamps_ns, p0, sigma_a_mps2=sigma_a_mps2, predict_step_s=predict_step_s)
    return np.sqrt(np.trace(p[:, :2, :2], axis1=1, axis2=2))


def lane_pcrb(scene: Scene, traced: list[list[RayPath]], *, variant: str, sigma_a_mps2: float = 0.1,
              predict_step_s: float = 0.01, prior_covariance: npt.ArrayLike | None = None) -> FloatArray:
    """:func:`trajectory_pcrb` along the scene's own trajectory (``traced``: its ray-traced paths)."""
    traj = scene.build_trajectory()
    vel = traj.velocities_mps
    heading = np.where(np.hypot(vel[:, 0], vel[:, 1]) > 0, np.arctan2(vel[:, 1], vel[:, 0]), math.pi / 2)
    stamps = np.array([traj.stamp_offset_ns(k) for k in range(traj.n_exchanges)], dtype=np.int64)
    return trajectory_pcrb(scene, traj.positions_m, stamps, variant=variant, traced=traced, headings_rad=heading,
                           sigma_a_mps2=sigma_a_mps2, predict_step_s=predict_step_s,
                           prior_covariance=prior_covariance)
