"""The posterior Cramer-Rao bound (PCRB) of a pass, and the per-position Fisher information of
both links from the propagation paths (docs/tracker.md, "Posterior CRB"; docs/conventions.md,
"Position fix, EECLB and gating").

**Per-position information** (:func:`position_information`). Every propagation path i of the
scene (the LoS and each specular reflection sequence) is a straight line from the RSU to the
CRU's image x_i' = A_i x + c_i in its faces (image method; :class:`PathGeometry`), so its length
L_i = |x_i' - x_RSU| and its direction of arrival at the array u_i = R^T (x_i' - x_RSU) / L_i
follow from the CRU position x. With the clock bias b (docs/conventions.md, "Propagation and signals": tau_DL = L/c + b,
tau_UL = L/c - b) the channel parameters of both links are functions of theta = (x, y, [z],
beta = c b) and of the complex gains of every path on every link. The Fisher information of
theta is the sum over the links of T_l^T Xi_l T_l, Xi_l the Fisher information of link l at the
true path parameters (v2x_msgs_py.core.model.fisher_information, angles as the direction
cosines (u_x, u_z)) and T_l = d xi_l / d theta; the 2x2 position information is its Schur
complement on (x, y) (v2x_tracker.core.nuisance.schur_complement; QR route when the nuisance
block is ill-conditioned). Three variants:

- ``los``: the LoS path alone in the model (the other paths absent);
- ``scene``: every path, its delay and direction following from x through the scene (the scene
  is known); gains and the clock bias are nuisance;
- ``free``: every path, the LoS following from x, every other path's delay and gain on each
  link, and its direction on the UL, free nuisance on each link separately (nothing known about
  the scene; the EECLB-NLOS at the true parameters, with every path in the cell). Wherever the
  DL's paths share one delay cell (the endfire lane ends) this bound is vacuous (hundreds of
  metres).

The antenna height is known by default (the 2-D tracking problem: the tracker's state is (x, y)
at a known height); ``height_known=False`` makes z a nuisance parameter, the model of the EECLB's
height-free fix.

**PCRB** (:func:`pcrb`). For the tracker's motion model s_k = F s_{k-1} + w_k, w_k ~ N(0, Q_k)
(v2x_tracker.core.kalman: constant velocity, piecewise-constant white acceleration, steps of at
most T), measurements with Fisher information Y_k of the position (H = [I_2 0]) and the prior
N(m_0, P_0) at the first stamp, the posterior information obeys (Tichavsky, Muravchik, Nehorai,
IEEE Trans. SP 46(5), 1998, for linear Gaussian dynamics)

    J_0 = P_0^-1 + H^T Y_0 H,    J_k = (F J_{k-1}^-1 F^T + Q_k)^-1 + H^T Y_k H,

evaluated on the true trajectory. It is computed in covariance form, P_k = J_k^-1, with the
information-form update of v2x_tracker.core.kalman (exact where Y_k is singular: no information
across the array axis at endfire). With Y = 0 it is dead reckoning, P_k = F P_0 F^T + Q over the
whole span. sqrt(trace of the position block) is the bound on the position RMSE of any unbiased
tracker with that model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.core.geometry import azel_from_local as geometry_azel
from v2x_msgs_py.types import Link, SystemConfig

from ..errors import TrackerError
from . import kalman
from .fix import rsu_rotation
from .nuisance import schur_complement

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

BoundVariant = Literal["los", "scene", "free"]
BOUND_VARIANTS: tuple[str, ...] = ("los", "scene", "free")


@dataclass(frozen=True, eq=False)
class PathGeometry:
    """A propagation path as an image of the CRU: x' = A x + c [m] (A orthogonal: the product
    of the reflections in the path's faces, c the offsets). The LoS is A = I, c = 0."""

    image_matrix: FloatArray
    image_offset_m: FloatArray

    def __post_init__(self) -> None:
        a = np.array(self.image_matrix, dtype=np.float64)
        c = np.array(self.image_offset_m, dtype=np.float64)
        if a.shape != (3, 3) or c.shape != (3,) or not (np.all(np.isfinite(a)) and np.all(np.isfinite(c))):
            raise TrackerError(f"PathGeometry needs a finite [3, 3] image_matrix and [3] image_offset_m, got "
                               f"shapes {a.shape} and {c.shape}")
        if not np.allclose(a @ a.T, np.eye(3), atol=1e-9):
            raise TrackerError(f"image_matrix={a.tolist()} is not orthogonal (a product of reflections)")
        a.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "image_matrix", a)
        object.__setattr__(self, "image_offset_m", c)

    @classmethod
    def los(cls) -> PathGeometry:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_reflections(cls, normals: npt.ArrayLike, offsets: npt.ArrayLike) -> PathGeometry:
        """The path reflected in the planes n_j . p = o_j, in propagation order from the CRU
        (unit normals [n, 3], offsets [n] [m]): p -> p - 2 (n . p - o) n per plane."""
        nrm = np.atleast_2d(np.asarray(normals, dtype=np.float64))
        off = np.atleast_1d(np.asarray(offsets, dtype=np.float64))
        if nrm.size == 0:
            return cls.los()
        if nrm.shape[1:] != (3,) or off.shape != (nrm.shape[0],):
            raise TrackerError(f"normals {nrm.shape} and offsets {off.shape} must be [n, 3] and [n]")
        a, c = np.eye(3), np.zeros(3)
        for n, o in zip(nrm, off, strict=True):
            n = n / np.linalg.norm(n)
            refl = np.eye(3) - 2.0 * np.outer(n, n)
            a, c = refl @ a, refl @ c + 2.0 * o * n
        return cls(a, c)

    def image(self, position_m: npt.ArrayLike) -> FloatArray:
        return np.asarray(self.image_matrix @ np.asarray(position_m, dtype=np.float64) + self.image_offset_m)


def path_parameters(position_m: npt.ArrayLike, geometry: Sequence[PathGeometry], cfg: SystemConfig
                    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(L [P] [m], u [P, 3] direction cosines in the array frame, dL/dx [P, 3], du/dx [P, 3, 3]) of
    every path at the CRU position x [3] (module docstring)."""
    rot = rsu_rotation(cfg)
    x = np.asarray(position_m, dtype=np.float64)
    n = len(geometry)
    length, u = np.empty(n), np.empty((n, 3))
    d_len, d_u = np.empty((n, 3)), np.empty((n, 3, 3))
    for i, g in enumerate(geometry):
        v = rot.T @ (g.image(x) - cfg.rsu_position)
        r = float(np.linalg.norm(v))
        if not r > 0.0:
            raise TrackerError(f"path {i}: the image of {x.tolist()} coincides with the RSU")
        ui = v / r
        dv_dx = rot.T @ g.image_matrix  # d v / d x
        length[i], u[i] = r, ui
        d_len[i] = ui @ dv_dx
        d_u[i] = ((np.eye(3) - np.outer(ui, ui)) / r) @ dv_dx
    return length, u, d_len, d_u


def position_information(
    position_m: npt.ArrayLike,
    geometry: Sequence[PathGeometry],
    dl_gain: npt.ArrayLike,
    ul_gain: npt.ArrayLike,
    cfg: SystemConfig,
    *,
    variant: BoundVariant = "scene",
    noise_variance_w: float | None = None,
    height_known: bool = True,
) -> FloatArray:
    """Y [2, 2] [1/m^2]: the Fisher information of the horizontal CRU position from both links
    (module docstring). geometry: the paths (index 0 the LoS, :meth:`PathGeometry.los`);
    dl_gain, ul_gain [P]: their complex gains on each link (the amplitudes of the observation
    model, sqrt(W)); variant: ``los`` | ``scene`` | ``free``."""
    if variant not in BOUND_VARIANTS:
        raise TrackerError(f"variant={variant!r} must be one of {list(BOUND_VARIANTS)}")
    sigma2 = cfg.noise_variance_w if noise_variance_w is None else float(noise_variance_w)
    if not (sigma2 > 0 and math.isfinite(sigma2)):
        raise TrackerError(f"noise_variance_w={noise_variance_w!r} must be positive and finite")
    x = np.asarray(position_m, dtype=np.float64)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise TrackerError(f"position_m={position_m!r} must be 3 finite numbers")
    g_dl = np.atleast_1d(np.asarray(dl_gain, dtype=np.complex128))
    g_ul = np.atleast_1d(np.asarray(ul_gain, dtype=np.complex128))
    if len(geometry) == 0 or g_dl.shape != (len(geometry),) or g_ul.shape != (len(geometry),):
        raise TrackerError(f"{len(geometry)} paths need dl_gain and ul_gain of that length, got {g_dl.shape} "
                           f"and {g_ul.shape}")
    if variant == "los":
        geometry, g_dl, g_ul = geometry[:1], g_dl[:1], g_ul[:1]
    n_paths = len(geometry)
    length, u, d_len, d_u = path_parameters(x, geometry, cfg)
    n_pos = 2 if height_known else 3
    n_theta = n_pos + 1  # + beta = c b
    # Free nuisance columns: per link the gains of every path (2 each), and in "free" the delay
    # (DL) or delay and direction (UL) of every path but the LoS.
    following = np.ones(n_paths, dtype=bool) if variant != "free" else np.arange(n_paths) == 0
    links = []
    col = n_theta
    for link, gains in ((Link.DL, g_dl), (Link.UL, g_ul)):
        per = 3 if link is Link.DL else 5
        blocks: list[FloatArray] = []
        sign = 1.0 if link is Link.DL else -1.0
        for i in range(n_paths):
            rows = np.zeros((per, n_theta))
            if following[i]:
                rows[0, :n_pos] = d_len[i, :n_pos] / SPEED_OF_LIGHT_MPS
                rows[0, n_pos] = sign / SPEED_OF_LIGHT_MPS
                if link is Link.UL:
                    rows[1, :n_pos] = d_u[i, 0, :n_pos]
                    rows[2, :n_pos] = d_u[i, 2, :n_pos]
            blocks.append(rows)
        t = np.concatenate(blocks, axis=0)
        free_rows = []
        for i in range(n_paths):
            free_rows += [per * i + per - 2, per * i + per - 1]  # Re, Im of the gain
            if not following[i]:
                free_rows += [per * i] if link is Link.DL else [per * i, per * i + 1, per * i + 2]
        nuis = np.zeros((per * n_paths, len(free_rows)))
        nuis[free_rows, np.arange(len(free_rows))] = 1.0
        # the delays without the clock bias (the information does not depend on a common shift)
        delay = length / SPEED_OF_LIGHT_MPS
        az, el = geometry_azel(u) if link is Link.UL else (np.zeros(n_paths), np.zeros(n_paths))
        args = (delay, az, el, gains, cfg, link, sigma2)
        grad = None if link is Link.DL else np.tile([1.0, 0.0, 1.0], (n_paths, 1))
        links.append((args, grad, t, nuis, col))
        col += len(free_rows)
    size = col
    information = np.zeros((size, size))
    for args, grad, t, nuis, start in links:
        full = np.zeros((t.shape[0], size))
        full[:, :n_theta] = t
        full[:, start:start + nuis.shape[1]] = nuis
        xi = model.fisher_information(*args, angle_jacobian=grad)
        information += full.T @ xi @ full

    def factor() -> FloatArray:
        parts = []
        for args, grad, t, nuis, start in links:
            full = np.zeros((t.shape[0], size))
            full[:, :n_theta] = t
            full[:, start:start + nuis.shape[1]] = nuis
            parts.append(model.whitened_jacobian(*args, angle_jacobian=grad) @ full)
        return np.concatenate(parts, axis=0)

    y = schur_complement(0.5 * (information + information.T), 2, factor=factor)
    return np.asarray(0.5 * (y + y.T))


def pcrb(
    information_m2inv: npt.ArrayLike,
    stamps_ns: npt.ArrayLike,
    prior_covariance: npt.ArrayLike,
    *,
    sigma_a_mps2: float = 0.1,
    predict_step_s: float = kalman.DEFAULT_STEP_S,
) -> FloatArray:
    """P_k [K, 4, 4]: the PCRB of the state [x, y, vx, vy] at every stamp (module docstring).

    information_m2inv [K, 2, 2]: Y_k of the position at stamp k (PSD, may be singular);
    stamps_ns [K] increasing [ns]; prior_covariance [4, 4]: P_0 at the first stamp."""
    y = np.asarray(information_m2inv, dtype=np.float64)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    p = np.array(prior_covariance, dtype=np.float64)
    if y.ndim != 3 or y.shape[1:] != (2, 2) or stamps.shape != (y.shape[0],) or p.shape != (4, 4):
        raise TrackerError(f"information_m2inv {y.shape}, stamps_ns {stamps.shape}, prior_covariance {p.shape}: "
                           "expected [K, 2, 2], [K] and [4, 4]")
    if np.any(np.diff(stamps) <= 0):
        raise TrackerError("stamps_ns must increase")
    out = np.empty((y.shape[0], 4, 4))
    zero4, zero2 = np.zeros(4), np.zeros(2)
    for k in range(y.shape[0]):
        if k > 0:
            _, p = kalman.predict(zero4, p, (int(stamps[k]) - int(stamps[k - 1])) * 1e-9, sigma_a_mps2, predict_step_s)
        if np.any(y[k]):
            _, p, _, _, _ = kalman.update_information(zero4, p, zero2, y[k])
        out[k] = p
    return out
