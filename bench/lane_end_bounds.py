"""What the per-link path model can know about the LoS range along the lane, six models of the
ground bounces (docs/tracker.md, "The LoS range at the lane ends: the information limit").

``python bench/lane_end_bounds.py`` traces the default scene's lane (x = 1.6 m) and the same lane
at x = 3.2 m (the study's off-lane check) at every exchange position and evaluates, from the TRUE
ray-traced paths (both links, the simulator's gains, no clock bias), the CRB of the LoS delay on
each link and of the round-trip range r = c (tau_DL + tau_UL) / 2,
c / 2 sqrt(v_DL + v_UL), under six models of the same observation:

- ``one_path``: the LoS alone (what a fit that merged its in-cell paths into it claims; the
  estimator's merged LoS is biased instead, docs/estimator.md, "Known limitations");
- ``tied_images``: every path whose ground bounce is traced carries it as its image (the image
  method with the configured heights, ``v2x_estimator.core.glrt.ground_image``: on the UL its
  (tau, u_x, u_z) are a function of the path's own, on the DL its delay is the path's delay plus
  the known image offset), with a FREE complex gain; every other path free;
- ``free``: every path's delay, direction (UL) and gain unknown
  (``v2x_msgs_py.core.model.delay_variance_s2``);
- ``joint_tied``: the joint DL's model (docs/estimator.md, "Joint DL": the DL is the UL's paths
  moved by one offset s with one complex factor, so the DL carries no gain or delay of its own)
  with the UL's images tied: r - r_true = c (2 delta_U + delta_s) / 2, the bound
  c / 2 sqrt(4 v_U,tied + v_s), v_s the DL's one-path delay bound (the range test's MSE_J);
- ``joint_known_ratio`` / ``joint_known_magnitude``: the same with each image's gain ratio to its
  path, kappa = rho_image / rho_path, known (the ground's reflection coefficient, the patterns and
  the spreading, taken here from the simulator's gains and held constant: its dependence on the
  path's parameters is neglected) / with only |kappa| known and its phase unknown (the bounce's
  carrier phase 2 pi f_c dL / c moves by a radian for millimetres of path difference, so it
  cannot be known from the configured heights);
- ``kappa_error``: how well |kappa| must be known. The UL LoS delay's bias when the fitted
  two-ray model's |kappa| is (1 + eps) times the true one (eps = 5, 10, 20 %; phase unknown), to
  first order (``model.tied_delay_bias_s``: b = A^+ r, A the tied Jacobian, r the model's error
  -eps rho_image a_image for every image); with the joint
  DL the range's error is c b (r_J - r = c (2 delta_U + delta_s) / 2), reported beside the
  known-|kappa| bound as sqrt((c b)^2 + bound^2). Checked against a noise-free nonlinear fit of
  the two-ray model with every primary path (x = 1.6 m, eps = 10 %, started at the truth): at
  y = -56 / -47.6 / +47.6 m the fit's bias is 0.97 / 0.58 / 0.77 of the first-order one, so the
  figure errs on the large side where the bias is large.

The tied bounds are ``v2x_msgs_py.core.model.tied_delay_variance_s2``: the whitened Jacobian of
all paths with each image's tied columns chained into its path's, A_i <- A_i + A_image D_i, and
removed (inf where singular). D_i's geometric block is d image / d theta_i (here central
differences of the closed-form image map, step 1e-7 in u and 1e-12 s in tau; 1 on the DL); with a
known ratio its gain block is kappa's, and the unknown phase is one appended column. Writes
bench/results/lane_end_bounds.json (per position and the lane-end summary, |y| >= 30 m) and prints
the summary. Deterministic; a few seconds.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
from v2x_bringup.study.core.study import estimator_params
from v2x_bringup.study.study import load_params
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import Scene, default_scene
from v2x_channel_sim.core.simulate import path_sets
from v2x_estimator.core.glrt import GroundModel, ground_image
from v2x_estimator.core.separable import Geometry, from_azel
from v2x_msgs_py.core import model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.core.geometry import rotation_matrix
from v2x_msgs_py.types import Link, PathSet

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results" / "lane_end_bounds.json"
LANES_X_M = (1.6, 3.2)
LANE_END_M = 30.0
TARGET_M = 0.25  # the gated LoS-range p90 target
KAPPA_ERRORS = (0.05, 0.1, 0.2)


def _image_pairs(theta: npt.NDArray[np.float64], ground: GroundModel) -> list[tuple[int, int]]:
    """(path, its traced ground image) pairs: the image of path i is the path j whose
    (tau, u_x, u_z) equals ground_image(theta_i) (to 1e-15 s and 1e-6: the tracer's "X+ground")."""
    pairs = []
    for i, row in enumerate(theta):
        img = ground_image(row, ground)
        if img is None:
            continue
        err = np.abs(theta - img[None, :]) / np.array([1e-9, 1.0, 1.0])
        j = int(np.argmin(err.max(axis=1)))
        if j != i and err[j].max() < 1e-6:
            pairs.append((i, j))
    return pairs


def _image_derivative(row: npt.NDArray[np.float64], ground: GroundModel) -> npt.NDArray[np.float64]:
    """D = d ground_image / d (tau, u_x, u_z) [3, 3] by central differences."""
    steps = np.array([1e-12, 1e-7, 1e-7])
    d = np.empty((3, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = steps[k]
        hi, lo = ground_image(row + e, ground), ground_image(row - e, ground)
        if hi is None or lo is None:
            raise ValueError(f"path {row.tolist()} looks up: no ground image to differentiate")
        d[:, k] = (hi - lo) / (2.0 * steps[k])
    return d


def _ties(paths: PathSet, theta: npt.NDArray[np.float64], pairs: list[tuple[int, int]],
          ground: GroundModel, gain: str = "free") -> list[model.Tie]:
    """Ties for model.tied_delay_variance_s2: the geometry block the image map's derivative on the
    UL, 1 on the DL (the image's delay is the path's plus a known offset); ``gain`` "free" (the
    image's gain unknown), "known" (rho_j = kappa rho_i) or "magnitude" (kappa's phase unknown)."""
    n_geo = 3 if paths.link is Link.UL else 1
    per = model.params_per_path(paths.link)
    ties: list[model.Tie] = []
    for i, j in pairs:
        geo = _image_derivative(theta[i], ground) if paths.link is Link.UL else np.ones((1, 1))
        if gain == "free":
            ties.append((i, j, geo))
            continue
        k = complex(paths.gain[j] / paths.gain[i])
        d = np.zeros((per, per))
        d[:n_geo, :n_geo] = geo
        d[n_geo:, n_geo:] = [[k.real, -k.imag], [k.imag, k.real]]
        if gain == "known":
            ties.append((i, j, d))
        else:
            w = 1j * complex(paths.gain[j])
            e = np.zeros((per, 1))
            e[n_geo:, 0] = [w.real, w.imag]
            ties.append((i, j, d, e))
    return ties


def lane_bounds(scene: Scene, x_m: float, ground: GroundModel) -> dict[str, list[float]]:
    cfg = scene.system
    s2 = cfg.noise_variance_w
    geom = Geometry.from_config(cfg, Link.UL)
    positions = np.array(scene.build_trajectory().positions_m, dtype=np.float64)
    positions[:, 0] = x_m
    out: dict[str, list[float]] = {"y_m": [], "one_path_m": [], "tied_images_m": [], "free_m": [],
                                   "joint_tied_m": [], "joint_known_ratio_m": [], "joint_known_magnitude_m": [],
                                   "ul_tied_m": [], "dl_tied_m": [],
                                   **{f"kappa_error_{e:g}_m": [] for e in KAPPA_ERRORS}}
    c = SPEED_OF_LIGHT_MPS
    for position in positions:
        rays = trace(scene, scene.rsu_position, position, max_order=2)
        dl, ul = path_sets(scene, rays, 0, cru_rotation=rotation_matrix(0.0, 0.0, 0.0))
        theta = from_azel(np.asarray(ul.delay_s), np.asarray(ul.azimuth_rad), np.asarray(ul.elevation_rad), geom)
        pairs = _image_pairs(theta, ground)
        links = ((Link.UL, ul), (Link.DL, dl))
        v1 = {link: 1.0 / float(model.single_path_information(
            float(p.delay_s[0]), float(p.azimuth_rad[0]), float(p.elevation_rad[0]), complex(p.gain[0]), cfg, link,
            s2)[0, 0]) for link, p in links}
        vt = {link: model.tied_delay_variance_s2(p, 0, _ties(p, theta, pairs, ground), cfg, s2) for link, p in links}
        vf = {link: model.delay_variance_s2(p, 0, cfg, s2) for link, p in links}
        out["y_m"].append(float(position[1]))
        out["one_path_m"].append(c / 2.0 * math.sqrt(v1[Link.UL] + v1[Link.DL]))
        out["tied_images_m"].append(c / 2.0 * math.sqrt(vt[Link.UL] + vt[Link.DL]))
        out["free_m"].append(c / 2.0 * math.sqrt(vf[Link.UL] + vf[Link.DL]))
        out["joint_tied_m"].append(c / 2.0 * math.sqrt(4.0 * vt[Link.UL] + v1[Link.DL]))
        for key, gain in (("joint_known_ratio_m", "known"), ("joint_known_magnitude_m", "magnitude")):
            v_u = model.tied_delay_variance_s2(ul, 0, _ties(ul, theta, pairs, ground, gain), cfg, s2)
            out[key].append(c / 2.0 * math.sqrt(4.0 * v_u + v1[Link.DL]))
        for e in KAPPA_ERRORS:
            misfit = [(j, np.array([0.0, 0.0, 0.0, -e * ul.gain[j].real, -e * ul.gain[j].imag])) for _, j in pairs]
            b = c * model.tied_delay_bias_s(ul, 0, _ties(ul, theta, pairs, ground, "magnitude"), misfit, cfg, s2)
            out[f"kappa_error_{e:g}_m"].append(math.hypot(b, out["joint_known_magnitude_m"][-1]))
        out["ul_tied_m"].append(c * math.sqrt(vt[Link.UL]))
        out["dl_tied_m"].append(c * math.sqrt(vt[Link.DL]))
    return out


def _summary(b: dict[str, list[float]]) -> dict[str, object]:
    y = np.asarray(b["y_m"])
    ends = np.abs(y) >= LANE_END_M
    res: dict[str, object] = {"lane_end_positions": int(ends.sum())}  # above_target: of those positions
    for key in ("one_path_m", "tied_images_m", "free_m", "joint_tied_m", "joint_known_ratio_m",
                "joint_known_magnitude_m", *(f"kappa_error_{e:g}_m" for e in KAPPA_ERRORS)):
        v = np.asarray(b[key])[ends]
        fin = v[np.isfinite(v)]
        res[key] = {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                    "whole_lane_p90": float(np.percentile(np.asarray(b[key]), 90)),
                    "min": float(fin.min()) if fin.size else math.inf,
                    "above_target": int(np.sum(v > TARGET_M)), "infinite": int(np.sum(~np.isfinite(v)))}
    return res


def main() -> None:
    base = default_scene()
    cfg = base.system
    est = estimator_params(base, load_params(ROOT / "config" / "intersection.yaml").get("estimator", {}))
    ground = GroundModel(rotation_matrix(*cfg.rsu_rpy_rad), est.rsu_height_m, est.cru_height_m)
    result: dict[str, object] = {
        "what": "CRB of the round-trip LoS range c/2 sqrt(v_DL + v_UL) [m] from the true ray-traced paths, "
                "six models of the ground bounces (module doc); summary over |y| >= 30 m (and the whole lane's p90)",
        "target_m": TARGET_M,
    }
    lanes: dict[str, object] = {}
    for x in LANES_X_M:
        b = lane_bounds(base, x, ground)
        lanes[f"x={x}"] = {"summary": _summary(b), "along_lane": b}
        print(f"lane x = {x} m:", json.dumps(_summary(b), indent=1))
    result["lanes"] = lanes
    OUT.write_text(json.dumps(result, indent=1, allow_nan=True) + "\n")


if __name__ == "__main__":
    main()
