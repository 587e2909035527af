"""Nuisance removal: which paths are nuisance, and the equivalent Fisher information of what is
kept (docs/conventions.md, "Position fix, EECLB and gating").

The Fisher information of the observation model is v2x_msgs_py.core.model.fisher_information
(one for every package). This module takes Schur complements of it:

    J_keep = A - B D^-1 B^T   for   Xi = [[A, B], [B^T, D]]   (kept parameters first),

the information left for the kept parameters when the others are unknown (nuisance).

Numerics (:func:`schur_complement`). Forming Xi squares the condition number of the Jacobian, so a
complement taken from Xi loses about log10 cond(D) digits: with two nuisance paths that nearly
coincide (a ground bounce at the endfire lane end, cond(D) > 1e12) it came out wrong by up to
50 % or indefinite. When the diagonally scaled nuisance block has a condition number above
NUISANCE_CONDITION_MAX (1e8; below it the FIM route is accurate to 1e-8, measured on the lane)
the complement is taken from a QR factorisation of a factor A of Xi (A^T A = Xi,
v2x_msgs_py.core.model.whitened_jacobian), nuisance columns first: with A = Q R the complement
is exactly R_kk^T R_kk (R_kk the trailing block), PSD by construction and accurate to about
1e-6 where the FIM route was off by 50 % (both against a 60-digit evaluation).

The LoS resolution cell (:func:`resolution_cell`, v2x_msgs_py.core.model's, shared with the estimator's
joint-DL range test). An estimated path j of the same link lies in
the cell of the LoS path 0 when |tau_j - tau_0| < 1 / W (W = S df) and, on the UL, it is not
resolvable in angle by the array: with the normalised direction cosines
u_x = (2 d_x / lambda) cos(el) sin(az) and u_z = (2 d_z / lambda) sin(el),
|u_x,j - u_x,0|_2 < 2 / N_x AND |u_z,j - u_z,0|_2 < 2 / N_z, where |.|_2 is the distance modulo
the grating period 2 (v2x_msgs_py.core.model.wrap_direction_cosine): near endfire a mirror
component at -u_x is 2 - 2 |u_x| from u_x, an alias the array cannot resolve, not 2 |u_x| (half
the null-to-null beam width, the Rayleigh resolution in u-space, per axis). The DL has no array:
the delay condition alone.

The DL's in-cell paths from the UL (:func:`joint_dl_paths`). Both links see the same physical
paths; their delays differ by twice the clock bias (tau_DL = L/c + b, tau_UL = L/c - b), so the
DL delay of a path j is tau_DL,LoS + (tau_UL,j - tau_UL,LoS). The single DL antenna resolves
less than the array (the ground bounce merges with the LoS in 60 % of the DL estimates at 70 m,
docs/estimator.md), and the DL's single-path estimate is then biased while its one-path bound is
tight: on the lane, fixes whose DL had one in-cell path and whose UL had two had a fix NEES of 36
(2 expected). The joint nuisance set adds, for every UL in-cell path that no DL in-cell path
matches, a DL path at its DL delay with the UL gain scaled by the LoS gain ratio, so that the DL
bound carries the paths the DL estimate merged.

The joint model's information (:func:`joint_los_information`). When the DL paths are the joint
UL/DL estimate (v2x_estimator's joint DL: every UL path i tied to a DL path at tau_UL,i + s
with the gain c rho_UL,i, plus DL-only extras; recognised by
v2x_msgs_py.core.reciprocity.find_tie), the DL contributes one offset s and one complex factor c
for all tied paths instead of a free delay and gain per path. Both links are then one model:
parameters psi = (eta, nuisance) with eta = (tau_DL of the DL path of the pair, tau_UL, az, el
of the UL path of the pair) and the nuisance every UL path's delay, direction cosines and gain,
c, the extras' delays and gains (and s when the pair's DL path is an extra). Its information is
T_UL^T Xi_UL T_UL + T_DL^T Xi_DL T_DL, Xi_l the per-link Fisher information of the estimated
paths (v2x_msgs_py.core.model.fisher_information) and T_l = d xi_l / d psi (a tied DL path k of
UL path i: tau_DL,k = tau_UL,i + s with s = eta_0 - tau_UL,j for the pair's DL path tied to UL
path j; Re/Im of c rho_i linear in rho_i and in c); its Schur complement on eta is the full
[4, 4] F_eta (the links are no longer independent: the DL's delay depends on the UL's).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import model
from v2x_msgs_py.core.model import resolution_cell
from v2x_msgs_py.core.reciprocity import Tie
from v2x_msgs_py.types import Link, PathSet, SystemConfig

FloatArray = npt.NDArray[np.float64]

#: Largest condition number of the (diagonally scaled) nuisance block for which the Schur
#: complement is taken from the FIM itself; above it the QR route of :func:`schur_complement`.
NUISANCE_CONDITION_MAX = 1.0e8
#: Two delays closer than this fraction of the delay resolution 1/W are one path for the DL
#: (:func:`joint_dl_paths`): 0.01 / W = 0.17 m of path length, below the 0.3 m of the
#: shortest ground-bounce excess on the lane; an alias pair of UL components (same path, two
#: directions) is 1e-6 / W apart.
SAME_DELAY_FRACTION = 0.01
#: A DL in-cell path within this fraction of 1/W of a UL path's DL delay is that path (4.3 m).
MATCH_DELAY_FRACTION = 0.25


def joint_dl_paths(dl: PathSet, dl_index: int, ul: PathSet, ul_index: int, cfg: SystemConfig,
                   ul_cell: npt.NDArray[np.intp]) -> tuple[PathSet, int]:
    """(DL paths with the UL's unmatched in-cell paths appended, number appended) (module
    docstring). A UL in-cell path j maps to the DL delay tau_DL,LoS + (tau_UL,j - tau_UL,LoS) with
    the gain rho_UL,j rho_DL,LoS / rho_UL,LoS; it is dropped when it lies within
    SAME_DELAY_FRACTION / W of the DL LoS (a component of the LoS itself) or of a path already
    appended (the same delay: one DL path, gains summed), and when an unmatched DL in-cell path
    other than the LoS lies within MATCH_DELAY_FRACTION / W of it (the DL resolved it). Each DL
    path stands for one UL path (the strongest first): where the DL merged two paths the UL
    resolved, the weaker one is appended."""
    width = cfg.bandwidth_hz
    t_dl, t_ul = float(dl.delay_s[dl_index]), float(ul.delay_s[ul_index])
    g_ul0 = complex(ul.gain[ul_index])
    ratio = complex(dl.gain[dl_index]) / g_ul0 if g_ul0 != 0 else 0.0
    dl_cell = resolution_cell(dl, dl_index, cfg)
    free = [float(v) for v in dl.delay_s[dl_cell[1:]]]  # DL paths not matched yet (one UL path each)
    mapped = [(t_dl + (float(ul.delay_s[j]) - t_ul), int(j)) for j in ul_cell[1:]]
    # strongest UL paths first: a DL path that merged several takes the one that dominates it
    mapped.sort(key=lambda dj: -abs(complex(ul.gain[dj[1]])))
    delays: list[float] = []
    gains: list[complex] = []
    for d, j in mapped:
        if abs(d - t_dl) * width < SAME_DELAY_FRACTION:
            continue
        near = [n for n, v in enumerate(free) if abs(v - d) * width < MATCH_DELAY_FRACTION]
        if near:
            free.pop(min(near, key=lambda n: abs(free[n] - d)))
            continue
        same = [n for n, v in enumerate(delays) if abs(v - d) * width < SAME_DELAY_FRACTION]
        g = complex(ul.gain[j]) * ratio
        if same:
            gains[same[0]] += g
        else:
            delays.append(d)
            gains.append(g)
    if not delays:
        return dl, 0
    n = len(delays)
    zeros = np.zeros(len(dl) + n)
    return PathSet(dl.link, dl.stamp_ns, np.concatenate([dl.delay_s, delays]), zeros, zeros,
                   np.concatenate([dl.gain, np.array(gains, dtype=np.complex128)])), n


def scaled_condition(block: FloatArray) -> float:
    """cond(S D S), S = diag(D)^-1/2 (inf when D is not positive definite)."""
    d = np.diag(block)
    if not np.all(d > 0.0) or not np.all(np.isfinite(block)):
        return math.inf
    inv = 1.0 / np.sqrt(d)
    lam = np.linalg.eigvalsh(block * np.outer(inv, inv))
    return math.inf if lam[0] <= 0.0 else float(lam[-1] / lam[0])


def schur_complement(information: FloatArray, n_keep: int, *,
                     factor: Callable[[], FloatArray] | None = None) -> FloatArray:
    """Equivalent information [n_keep, n_keep] of the first n_keep parameters, the others
    nuisance (module docstring). ``factor()``: A with A^T A = ``information`` (same column
    order), used when the scaled nuisance block is ill-conditioned; without it the FIM route is
    always taken. Raises numpy.linalg.LinAlgError when the nuisance block is singular and no
    factor is given, or the factor has a zero or non-finite column."""
    a = information[:n_keep, :n_keep]
    if information.shape[0] == n_keep:
        return np.array(a)
    b = information[:n_keep, n_keep:]
    dmat = information[n_keep:, n_keep:]
    if factor is None or scaled_condition(dmat) <= NUISANCE_CONDITION_MAX:
        out = a - b @ np.linalg.solve(dmat, b.T)
        return np.asarray(0.5 * (out + out.T))
    mat = factor()
    size = mat.shape[1]
    order = np.concatenate([np.arange(n_keep, size), np.arange(n_keep)])
    cols = mat[:, order]
    norms = np.linalg.norm(cols, axis=0)
    if not np.all(norms > 0.0) or not np.all(np.isfinite(norms)):
        raise np.linalg.LinAlgError(f"Jacobian column norms {norms.tolist()} not positive and finite")
    r = np.asarray(np.linalg.qr(cols / norms, mode="r"), dtype=np.float64)
    r_kk = r[size - n_keep:, size - n_keep:] * norms[size - n_keep:]
    out = r_kk.T @ r_kk
    return np.asarray(0.5 * (out + out.T))


def los_information(paths: PathSet, idx: npt.NDArray[np.intp], cfg: SystemConfig, noise_variance_w: float,
                    los_angles_rad: tuple[float, float] | None = None, *, native: bool = False) -> FloatArray:
    """Equivalent FIM of the LoS path idx[0]'s (tau, az, el) [3, 3] on the UL, tau [1, 1] on the
    DL, with its gain and every parameter of the other paths idx[1:] as nuisance.

    los_angles_rad: (az, el) at which the LoS path's angular derivatives are evaluated (None: its
    own estimate; the EECLB evaluates them at the prediction when the estimate sits on the
    endfire boundary). The angles of the other (nuisance) paths are parametrised by their
    direction cosines (u_x, u_z): the Schur complement does not depend on an invertible
    reparametrisation of the nuisance, and (u_x, u_z) stays regular at endfire where (az, el)
    does not (a nuisance path estimated on the boundary would otherwise make the block singular).
    One path: the closed form v2x_msgs_py.core.model.single_path_information.

    ``native`` (UL, more than one path): the LoS's information in (tau, u_x, u_z) instead of
    (tau, az, el), i.e. without G. The Schur complement commutes with a reparametrisation of the
    kept parameters, so the (tau, az, el) information at any angles is M^T J_native M
    (v2x_tracker.core.eeclb, ``EeclbTerms``).
    """
    i0 = int(idx[0])
    if los_angles_rad is None:
        los_angles_rad = (float(paths.azimuth_rad[i0]), float(paths.elevation_rad[i0]))
    if native and (paths.link is not Link.UL or idx.shape[0] == 1):
        raise ValueError("native=True needs an UL path set with more than one path in the cell")
    if idx.shape[0] == 1:
        return model.single_path_information(float(paths.delay_s[i0]), los_angles_rad[0], los_angles_rad[1],
                                             complex(paths.gain[i0]), cfg, paths.link, noise_variance_w)
    n_keep = 3 if paths.link is Link.UL else 1
    grad = None
    if paths.link is Link.UL:
        grad = np.tile(np.array([1.0, 0.0, 1.0]), (idx.shape[0], 1))
        if not native:
            grad[0] = model.angle_jacobian_at(los_angles_rad[0], los_angles_rad[1])[0]
    args = (paths.delay_s[idx], paths.azimuth_rad[idx], paths.elevation_rad[idx], paths.gain[idx], cfg, paths.link,
            noise_variance_w)
    fim = model.fisher_information(*args, angle_jacobian=grad)
    return schur_complement(fim, n_keep, factor=lambda: model.whitened_jacobian(*args, angle_jacobian=grad))



def _complex_map(z: complex) -> FloatArray:
    """[[Re z, -Im z], [Im z, Re z]]: d(Re, Im)(z w) / d(Re, Im) w."""
    return np.array([[z.real, -z.imag], [z.imag, z.real]])


def joint_los_covariance(dl: PathSet, dl_index: int, ul: PathSet, ul_index: int, tie: Tie, cfg: SystemConfig,
                         noise_variance_w: float, los_angles_rad: tuple[float, float] | None = None, *,
                         two_step: bool = True) -> FloatArray:
    """Sigma_eta [4, 4]: the first-order covariance of eta = (tau_DL,dl_index, tau_UL,ul_index, az, el)
    in the joint UL/DL model (module docstring), every finite path of both links in the model.

    Parameters: theta, every UL path's (tau, az, el | u_x, u_z, Re rho, Im rho) (the pair's UL
    path in angles, at ``los_angles_rad`` as in :func:`los_information`, the others in direction
    cosines), and phi = (s, Re c, Im c, then (t, Re g, Im g) per extra). F_U is the UL's Fisher
    information of theta, D the DL's of (theta, phi) (v2x_msgs_py.core.model.fisher_information
    of the DL paths, mapped by T_DL: a tied DL path k of UL path i has tau_DL,k = tau_UL,i + s and
    the gain c rho_UL,i), and eta = M (theta, phi) (tau_DL of a tied pair = tau_UL,j + s).

    ``two_step`` (the estimator's, v2x_estimator.core.joint): theta from the UL alone, then phi
    from the DL with theta fixed at its estimate,

        phi_hat - phi = D_pp^-1 score_p - K (theta_hat - theta),   K = D_pp^-1 D_pt,
        Cov(theta) = F_U^-1,  Cov(phi) = D_pp^-1 + K F_U^-1 K^T,  Cov(phi, theta) = -K F_U^-1;

    the UL's errors reach the DL's delay through the template, so that the RTT range carries the
    UL LoS delay error once in each link. False: the joint model's bound M (F_U + D)^-1 M^T, what
    an estimator would reach that also refined the UL paths with the DL (smaller). Raises
    numpy.linalg.LinAlgError when an information block is not positive definite."""
    u_idx = np.flatnonzero(ul.finite_mask())
    d_idx = np.flatnonzero(dl.finite_mask())
    if ul_index not in u_idx or dl_index not in d_idx:
        raise np.linalg.LinAlgError(f"the pair (dl {dl_index}, ul {ul_index}) has a non-finite path")
    pos_of = {int(i): r for r, i in enumerate(u_idx)}
    ul_of_dl = {int(tie.dl_of_ul[i]): pos_of[int(i)] for i in u_idx if tie.dl_of_ul[i] >= 0}
    extras = [int(k) for k in d_idx if int(k) not in ul_of_dl]
    n_t = 5 * u_idx.shape[0]
    n = n_t + 3 + 3 * len(extras)
    c = complex(tie.scale)
    t_dl = np.zeros((3 * d_idx.shape[0], n))
    for r, k in enumerate(d_idx.tolist()):
        if k in ul_of_dl:
            i = ul_of_dl[k]
            t_dl[3 * r, 5 * i] = t_dl[3 * r, n_t] = 1.0
            t_dl[3 * r + 1:3 * r + 3, 5 * i + 3:5 * i + 5] = _complex_map(c)
            t_dl[3 * r + 1:3 * r + 3, n_t + 1:n_t + 3] = _complex_map(complex(ul.gain[u_idx[i]]))
        else:
            e = n_t + 3 + 3 * extras.index(k)
            t_dl[3 * r:3 * r + 3, e:e + 3] = np.eye(3)
    grad = np.tile(np.array([1.0, 0.0, 1.0]), (u_idx.shape[0], 1))
    lpos = pos_of[int(ul_index)]
    if los_angles_rad is None:
        los_angles_rad = (float(ul.azimuth_rad[ul_index]), float(ul.elevation_rad[ul_index]))
    grad[lpos] = model.angle_jacobian_at(los_angles_rad[0], los_angles_rad[1])[0]
    f_u = model.fisher_information(ul.delay_s[u_idx], ul.azimuth_rad[u_idx], ul.elevation_rad[u_idx],
                                   ul.gain[u_idx], cfg, Link.UL, noise_variance_w, angle_jacobian=grad)
    xi_dl = model.fisher_information(dl.delay_s[d_idx], dl.azimuth_rad[d_idx], dl.elevation_rad[d_idx],
                                     dl.gain[d_idx], cfg, Link.DL, noise_variance_w)
    d_info = t_dl.T @ xi_dl @ t_dl
    if two_step:
        cov_t = spd_inverse(f_u)
        d_pp_inv = spd_inverse(d_info[n_t:, n_t:])
        k_mat = d_pp_inv @ d_info[n_t:, :n_t]
        cov = np.zeros((n, n))
        cov[:n_t, :n_t] = cov_t
        cov[n_t:, :n_t] = -k_mat @ cov_t
        cov[:n_t, n_t:] = cov[n_t:, :n_t].T
        cov[n_t:, n_t:] = d_pp_inv + k_mat @ cov_t @ k_mat.T
    else:
        full = np.array(d_info)
        full[:n_t, :n_t] += f_u
        cov = spd_inverse(full)
    m = np.zeros((4, n))
    if int(dl_index) in ul_of_dl:
        m[0, 5 * ul_of_dl[int(dl_index)]] = m[0, n_t] = 1.0
    else:
        m[0, n_t + 3 + 3 * extras.index(int(dl_index))] = 1.0
    m[1:, 5 * lpos:5 * lpos + 3] = np.eye(3)
    out = m @ cov @ m.T
    return np.asarray(0.5 * (out + out.T))


def spd_inverse(info: FloatArray) -> FloatArray:
    """Inverse of a symmetric positive definite information matrix, diagonally scaled (the entries
    span 1e-20..1e20 in SI units) and by Cholesky; numpy.linalg.LinAlgError when it is not
    numerically positive definite."""
    d = np.diag(info)
    if not np.all(d > 0.0):
        raise np.linalg.LinAlgError("an information matrix with a zero or negative diagonal entry")
    sc = 1.0 / np.sqrt(d)
    chol = np.linalg.cholesky(info * np.outer(sc, sc))
    inv_l = np.linalg.solve(chol, np.eye(chol.shape[0]))
    return np.asarray((inv_l.T @ inv_l) * np.outer(sc, sc))
