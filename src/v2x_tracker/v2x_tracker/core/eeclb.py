"""Estimated error covariance lower bounds EECLB-LOS and EECLB-NLOS (paper Sec. III-B,
SPEC section 5): the measurement covariance R_k of the position fix.

Chain, per exchange:

1. Per link l, the Fisher information of the observation (paper eq. FIM_compute),
   Xi_l = 2 / sigma^2 Re{J_l^H J_l}, evaluated at the ESTIMATED path parameters (the set
   G_k in place of the unknown truth). Parameters per path: (tau, az, el, Re rho, Im rho)
   on the UL, (tau, Re rho, Im rho) on the DL (v2x_msgs_py.core.model ordering).
2. Nuisance removal by Schur complement: the gains (and, in ``nlos`` mode, every parameter
   of the other paths in the LoS resolution cell) are nuisance; what is kept is the
   equivalent FIM of the LoS (tau_UL, az, el) on the UL and of tau_DL on the DL.
3. The links are independent, so the FIM of eta = [tau_DL, tau_UL, az, el] is
   block-diagonal: F_eta = diag(J_DL, J_UL).
4. Map to the position: with T = d eta / d[x, y, z, b] (geometry.los_channel_jacobian at
   the PREDICTED position m_{k|k-1}, antenna height as z), the position FIM is
   T^T F_eta T [4, 4] in (x, y, z, b).
5. R_k = [(T^T F_eta T)^{-1}]_{0:2, 0:2}: the clock bias b AND the height z are
   marginalised (full 4 x 4 inverse, then the x-y block), the paper's ECLB of a block of
   the inverse. Why not treat z as known: the fix of :mod:`.fix` does not use the known
   height (it is x_RSU + r R u from (r, az, el) alone), and T is square and invertible, so
   this inverse is exactly the first-order covariance of the horizontal part of the fix
   that the filter receives, T^{-1} F_eta^{-1} T^{-T}. Conditioning on z would describe a
   different (height-constrained) estimator and understate the fix's error.

LoS resolution cell (``nlos`` mode): an estimated path j of the same link lies in the cell
of the LoS path 0 when |tau_j - tau_0| < 1 / W (W = S df) and, on the UL, it is not
resolvable in angle by the array: with the normalised spatial frequencies
u_x = (2 d_x / lambda) cos(el) sin(az) and u_z = (2 d_z / lambda) sin(el),
|u_x,j - u_x,0| < 2 / N_x AND |u_z,j - u_z,0| < 2 / N_z (half the null-to-null width of
the array's beam, the Rayleigh resolution in u-space, per axis). The DL has no array:
the delay condition alone. Paths outside the cell are omitted (paper).

Ill-conditioned information (near the array's endfire). With the array's horizontal axis
along the lane, a CRU far down the lane arrives close to |az| = 90 deg, where the lateral
position has almost no first-order information while the range is excellent. R_k is then
(near-)singular in one direction; instead of discarding the fix, :func:`eeclb_detail` computes
the position information Y = R_k^-1 in information form (:func:`position_information`, Schur
complements of the well-conditioned z and b pivots, no ill-conditioned inverse) and flags
``information_form``: the filter updates with Y (exact where Y is singular), the published R_k
has the unobserved variance capped at SINGULAR_COVARIANCE_M2. An azimuth estimate exactly on the
model's boundary |az| = pi/2 has its angular derivatives evaluated at the predicted angles
(``angles_from_prediction``); the criterion and the reasons are in :func:`eeclb_detail`.

Speed: the FIM is built from separable moments instead of an [N_z N_x S, n P] Jacobian.
Every Jacobian column of path i is atom_i (x) (c0 + c_z n_z + c_x n_x + c_k k) with complex
coefficients C_i (d/dtau: c_k = -j 2 pi df rho; d/daz: c_x = j k0 d_x cos(el) cos(az) rho;
d/del: c_x = -j k0 d_x sin(el) sin(az) rho, c_z = j k0 d_z cos(el) rho; gains: c0 = 1, j),
and the atoms factorise over (n_z, n_x, k), so

    [J^H J]_(i a),(j b) = sum_pq conj(C_i[a, p]) G_ij[p, q] C_j[b, q],
    G_ij[p, q] = prod over axes of sum_n n^(o_axis(p, q)) conj(atom_i[n]) atom_j[n],

with o_axis(p, q) in {0, 1, 2} the power of that axis' index in v_p v_q,
v = [1, n_z, n_x, k]. Cost O(P^2 (N_z + N_x + S)); tested against
v2x_msgs_py.core.model.fisher_information.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import geometry, model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.types import Link, PathSet, SystemConfig

from ..errors import TrackerError
from ._trusted import trusted
from .fix import rsu_rotation

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

EeclbMode = Literal["los", "nlos"]

#: [m^2] (1 km)^2: the variance cap of an unobserved direction in the published R_k
#: (information form), the largest variance R_k may have to be used in covariance form, and the
#: covariance (per axis) returned when the information is unusable (ill-posed).
SINGULAR_COVARIANCE_M2 = 1.0e6
#: Largest condition number of R_k kept in covariance form (eeclb_detail: the switch criterion).
CONDITION_MAX = 1.0e8
#: An UL azimuth within this of +-pi/2 is on the endfire boundary of the model [rad] (eeclb_detail).
AZIMUTH_BOUNDARY_TOL_RAD = 1.0e-9

# Power of (n_z, n_x, k) in v_p v_q for v = [1, n_z, n_x, k].
_AXIS_OF_V = np.array([-1, 0, 1, 2])
_ORDER = np.zeros((3, 4, 4), dtype=np.int64)
for _p in range(4):
    for _q in range(4):
        for _ax in range(3):
            _ORDER[_ax, _p, _q] = int(_AXIS_OF_V[_p] == _ax) + int(_AXIS_OF_V[_q] == _ax)


@lru_cache(maxsize=64)
def _powers(n_len: int) -> FloatArray:
    """[n^0, n^1, n^2] for n = 0..N-1 [N, 3] (read-only, cached)."""
    n = np.arange(n_len, dtype=np.float64)
    out = np.stack([np.ones_like(n), n, n * n], axis=1)
    out.setflags(write=False)
    return out


def _axis_moments(phase: FloatArray, n_len: int) -> ComplexArray:
    """M[i, j, o] = sum_n n^o conj(f_i[n]) f_j[n], o = 0, 1, 2, for the axis factors
    f_i[n] = exp(j phase_i n) (steering vectors, delay response). conj(f_i) f_j =
    exp(j (phase_j - phase_i) n): the diagonal is the plain index sums, and only the upper
    triangle needs exponentials (the lower one is its conjugate)."""
    n_paths = phase.shape[0]
    powers, sums, index = _powers(n_len), _index_sums(n_len), _index_range(n_len)
    out = np.empty((n_paths, n_paths, 3), dtype=np.complex128)
    diag, iu, ju = _pair_indices(n_paths)
    out[diag, diag, :] = sums
    if n_paths > 1:
        m = np.exp(1j * np.outer(phase[ju] - phase[iu], index)) @ powers
        out[iu, ju, :] = m
        out[ju, iu, :] = m.conj()
    return out


@lru_cache(maxsize=64)
def _index_sums(n_len: int) -> FloatArray:
    out = _powers(n_len).sum(axis=0)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def _index_range(n_len: int) -> FloatArray:
    out = np.arange(n_len, dtype=np.float64)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _dl_array_moments(n_paths: int) -> ComplexArray:
    """The z and x moments of the DL, which has no array (one element, index 0): 1 for the
    power 0, 0 otherwise, for every pair; exactly _axis_moments(zeros(P), 1) (read-only, cached)."""
    out = np.zeros((n_paths, n_paths, 3), dtype=np.complex128)
    out[:, :, 0] = 1.0
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _pair_indices(n_paths: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """(diagonal, upper-triangle rows, upper-triangle columns) index arrays (cached)."""
    iu, ju = np.triu_indices(n_paths, 1)
    return np.arange(n_paths), iu, ju


def angle_jacobian_at(azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike) -> FloatArray:
    """G [P, 3] = (d u_x / d az, d u_x / d el, d u_z / d el) = (cos el cos az, -sin el sin az,
    cos el) per path: the Jacobian of the array's spatial frequencies u_x = cos(el) sin(az),
    u_z = sin(el) (SPEC section 2) with respect to the angles (d u_z / d az = 0)."""
    az = np.atleast_1d(np.asarray(azimuth_rad, dtype=np.float64))
    el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
    return np.stack([np.cos(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)], axis=1)


def _coefficients(
    delay_s: FloatArray, azimuth_rad: FloatArray, elevation_rad: FloatArray, gain: ComplexArray, cfg: SystemConfig,
    link: Link, angle_jacobian: FloatArray | None = None,
) -> ComplexArray:
    """C [P, n, 4]: Jacobian columns as atom (x) (C . [1, n_z, n_x, k]) (module docstring).

    The angle columns are k0 d_x (d u_x / d theta) n_x + k0 d_z (d u_z / d theta) n_z with the
    factors G = ``angle_jacobian`` [P, 3] (:func:`angle_jacobian_at` of the paths' own angles
    when None)."""
    n_paths = delay_s.shape[0]
    d_tau = -2j * np.pi * cfg.subcarrier_spacing_hz * gain
    if link is Link.DL:
        c = np.zeros((n_paths, 3, 4), dtype=np.complex128)
        c[:, 0, 3] = d_tau
        c[:, 1, 0] = 1.0
        c[:, 2, 0] = 1j
        return c
    k0 = 2.0 * np.pi / cfg.wavelength_m
    g = angle_jacobian_at(azimuth_rad, elevation_rad) if angle_jacobian is None else angle_jacobian
    c = np.zeros((n_paths, 5, 4), dtype=np.complex128)
    c[:, 0, 3] = d_tau
    c[:, 1, 2] = 1j * k0 * cfg.d_x_m * g[:, 0] * gain
    c[:, 2, 1] = 1j * k0 * cfg.d_z_m * g[:, 2] * gain
    c[:, 2, 2] = 1j * k0 * cfg.d_x_m * g[:, 1] * gain
    c[:, 3, 0] = 1.0
    c[:, 4, 0] = 1j
    return c


def fisher_information(
    delay_s: npt.ArrayLike,
    azimuth_rad: npt.ArrayLike,
    elevation_rad: npt.ArrayLike,
    gain: npt.ArrayLike,
    cfg: SystemConfig,
    link: Link,
    noise_variance_w: float,
    *,
    angle_jacobian: npt.ArrayLike | None = None,
) -> FloatArray:
    """Xi = 2 / sigma^2 Re{J^H J} [n P, n P] by separable moments (module docstring).

    Same value and parameter order as v2x_msgs_py.core.model.fisher_information (paper eq.
    FIM_compute), without building the Jacobian.

    angle_jacobian [P, 3] (UL only): the factors (d u_x/d az, d u_x/d el, d u_z/d el) of the
    angle columns (:func:`angle_jacobian_at`). None: at the paths' own angles (the model's
    (az, el) parametrisation). A row (1, 0, 1) makes that path's two angle parameters the
    spatial frequencies (u_x, u_z) themselves, whose information does not degenerate at endfire;
    a row at other angles evaluates d u / d(az, el) there (see :func:`eeclb_detail`). The
    atoms (the phases) always use the paths' own angles.
    """
    if not noise_variance_w > 0:
        raise TrackerError(f"noise_variance_w={noise_variance_w!r} must be positive")
    link = Link(link)
    tau = np.atleast_1d(np.asarray(delay_s, dtype=np.float64))
    az = np.atleast_1d(np.asarray(azimuth_rad, dtype=np.float64))
    el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
    g = np.atleast_1d(np.asarray(gain, dtype=np.complex128))
    # Phases per unit index of the model's factors (v2x_msgs_py.core.model: steering_z,
    # steering_x, delay_response); the tests compare the result with model.fisher_information.
    mk = _axis_moments(-2.0 * np.pi * cfg.subcarrier_spacing_hz * tau, cfg.n_subcarriers)
    if link is Link.DL:
        mz = mx = _dl_array_moments(tau.shape[0])
    else:
        k0 = 2.0 * np.pi / cfg.wavelength_m
        mz = _axis_moments(k0 * cfg.d_z_m * np.sin(el), cfg.n_z)
        mx = _axis_moments(k0 * cfg.d_x_m * np.cos(el) * np.sin(az), cfg.n_x)
    gram = mz[:, :, _ORDER[0]] * mx[:, :, _ORDER[1]] * mk[:, :, _ORDER[2]]  # [P, P, 4, 4]
    grad: FloatArray | None = None
    if angle_jacobian is not None and link is Link.UL:
        grad = np.asarray(angle_jacobian, dtype=np.float64)
        if grad.shape != (tau.shape[0], 3) or not np.all(np.isfinite(grad)):
            raise TrackerError(f"angle_jacobian has shape {grad.shape} or non-finite values, "
                               f"expected [{tau.shape[0]}, 3] finite")
    c = _coefficients(tau, az, el, g, cfg, link, grad)
    jhj = np.einsum("iap,ijpq,jbq->iajb", c.conj(), gram, c)
    n_par = c.shape[1]
    size = tau.shape[0] * n_par
    return (2.0 / noise_variance_w) * np.real(jhj).reshape(size, size)


def _los_fim_scalars(
    delay_s: float, azimuth_rad: float, elevation_rad: float, gain: complex, cfg: SystemConfig, link: Link,
    noise_variance_w: float,
) -> tuple[float, float, float, float]:
    """(J_tau, J_az,az, J_az,el, J_el,el) of :func:`los_equivalent_fim` (angles 0 on the DL)."""
    s = cfg.n_subcarriers
    w0 = 2.0 * math.pi * cfg.subcarrier_spacing_hz
    var_k = (s * s - 1) / 12.0
    power = float(gain.real * gain.real + gain.imag * gain.imag)
    if link is Link.DL or link == "dl":
        return (2.0 * s * power / noise_variance_w) * w0 * w0 * var_k, 0.0, 0.0, 0.0
    nz, nx = cfg.n_z, cfg.n_x
    scale = 2.0 * nz * nx * s * power / noise_variance_w
    var_x = (nx * nx - 1) / 12.0
    var_z = (nz * nz - 1) / 12.0
    k0 = 2.0 * math.pi / cfg.wavelength_m
    ce, se = math.cos(elevation_rad), math.sin(elevation_rad)
    ca, sa = math.cos(azimuth_rad), math.sin(azimuth_rad)
    alpha = k0 * cfg.d_x_m * ce * ca
    beta = -k0 * cfg.d_x_m * se * sa
    gamma = k0 * cfg.d_z_m * ce
    return (scale * w0 * w0 * var_k, scale * alpha * alpha * var_x, scale * alpha * beta * var_x,
            scale * (beta * beta * var_x + gamma * gamma * var_z))


def los_equivalent_fim(
    delay_s: float, azimuth_rad: float, elevation_rad: float, gain: complex, cfg: SystemConfig, link: Link,
    noise_variance_w: float,
) -> FloatArray:
    """Equivalent FIM of one path's (tau, az, el) on the UL [3, 3], of tau on the DL [1, 1],
    with the complex gain removed by Schur complement, in closed form.

    Derivation: the gain columns span the complex multiples of the atom, so the Schur
    complement is 2/sigma^2 Re{J_t^H (I - a a^H / N) J_t}. Every column of J_t is
    atom (x) j rho L(n_z, n_x, k) with L real and linear (L_tau = -2 pi df k,
    L_az = k0 d_x cos(el) cos(az) n_x, L_el = -k0 d_x sin(el) sin(az) n_x + k0 d_z cos(el) n_z),
    and |atom| = 1, so the complement is (2 N |rho|^2 / sigma^2) Cov(L_a, L_b) over the uniform
    grid of N = N_z N_x S entries, where the indices are independent with
    Var(n) = (N_axis^2 - 1) / 12. The delay is therefore decoupled from the angles.
    Tested against the Schur complement of v2x_msgs_py.core.model.fisher_information.
    """
    link = Link(link)
    j_t, j_aa, j_ae, j_ee = _los_fim_scalars(delay_s, azimuth_rad, elevation_rad, gain, cfg, link, noise_variance_w)
    if link is Link.DL:
        return np.array([[j_t]])
    return np.array([[j_t, 0.0, 0.0], [0.0, j_aa, j_ae], [0.0, j_ae, j_ee]])


def resolution_cell(paths: PathSet, index: int, cfg: SystemConfig) -> npt.NDArray[np.intp]:
    """Indices of the paths of ``paths`` inside the LoS resolution cell of path ``index``
    (module docstring), ``index`` first."""
    dtau = np.abs(paths.delay_s - paths.delay_s[index])
    inside = dtau < 1.0 / cfg.bandwidth_hz
    if paths.link is Link.UL:
        ux = (2.0 * cfg.d_x_m / cfg.wavelength_m) * np.cos(paths.elevation_rad) * np.sin(paths.azimuth_rad)
        uz = (2.0 * cfg.d_z_m / cfg.wavelength_m) * np.sin(paths.elevation_rad)
        inside &= np.abs(ux - ux[index]) < 2.0 / cfg.n_x
        inside &= np.abs(uz - uz[index]) < 2.0 / cfg.n_z
    inside[index] = False
    return np.concatenate((np.array([index], dtype=np.intp), np.flatnonzero(inside)))


def _schur(fim: FloatArray, n_keep: int) -> FloatArray:
    """Equivalent FIM of the first n_keep parameters: A - B D^{-1} B^T."""
    a = fim[:n_keep, :n_keep]
    b = fim[:n_keep, n_keep:]
    dmat = fim[n_keep:, n_keep:]
    return a - b @ np.linalg.solve(dmat, b.T)


#: Largest condition number of the (diagonally scaled) nuisance block for which the Schur
#: complement is taken from the FIM itself; above it :func:`_schur_from_jacobian` is used.
NUISANCE_CONDITION_MAX = 1.0e8


def _scaled_condition(dmat: FloatArray) -> float:
    """cond(S D S), S = diag(D)^-1/2 (inf when D is not positive definite)."""
    d = np.diag(dmat)
    if not np.all(d > 0.0) or not np.all(np.isfinite(dmat)):
        return math.inf
    inv = 1.0 / np.sqrt(d)
    lam = np.linalg.eigvalsh(dmat * np.outer(inv, inv))
    return math.inf if lam[0] <= 0.0 else float(lam[-1] / lam[0])


def _schur_from_jacobian(
    delay_s: FloatArray, azimuth_rad: FloatArray, elevation_rad: FloatArray, gain: ComplexArray,
    cfg: SystemConfig, link: Link, noise_variance_w: float, n_keep: int, angle_jacobian: FloatArray | None,
) -> FloatArray:
    """Equivalent FIM of the first n_keep parameters from a QR factorisation of the whitened
    Jacobian (numerically stable where the nuisance block is near singular).

    Xi = A^T A with A = sqrt(2 / sigma^2) [Re J; Im J]; with the nuisance columns first,
    A = Q R and the Schur complement of the nuisance in Xi is exactly R_kk^T R_kk (R_kk the
    trailing n_keep x n_keep block of R). Forming Xi squares the condition number, so the
    Schur complement taken from Xi loses about log10 cond(D) digits: with two in-cell paths
    that nearly coincide (a ground bounce at the endfire lane end, cond(D) > 1e12) it came out
    wrong by up to 50 % or indefinite, against 1e-6 for this route (both checked against a
    60-digit evaluation of the same Jacobian).

    Columns as :func:`fisher_information`: atom (x) (C . [1, n_z, n_x, k]), atom =
    a_z (x) a_x (x) d. Every column's subcarrier factor is d_i or d_i * k for some path i, so
    with Q_k an orthonormal basis of those 2P vectors (Householder QR of [d, d * k], exact to
    rounding however close the delays are) J = (I (x) Q_k) J~ with J~ = (I (x) Q_k^H) J of only
    N_z N_x 2P rows: the factorisation runs on J~ (same R up to signs), a few microseconds
    instead of a 2 N_z N_x S-row QR. Columns are scaled to unit norm before the factorisation.
    """
    n_paths = delay_s.shape[0]
    a_z, a_x, d = model.path_factors(delay_s, azimuth_rad, elevation_rad, cfg, link)  # [P, Z], [P, X], [P, S]
    n_z, n_x = a_z.shape[1], a_x.shape[1]
    k = np.arange(cfg.n_subcarriers, dtype=np.float64)
    q_k = np.linalg.qr(np.concatenate([d, d * k], axis=0).T, mode="reduced")[0]  # [S, m], m <= 2P
    dq = d @ q_k.conj()  # [P, m]: Q_k^H d_i
    dkq = (d * k) @ q_k.conj()  # [P, m]: Q_k^H (d_i * k)
    zz = a_z * np.arange(n_z)
    xx = a_x * np.arange(n_x)

    def kron3(az: ComplexArray, ax: ComplexArray, dd: ComplexArray) -> ComplexArray:
        return (az[:, :, None, None] * ax[:, None, :, None] * dd[:, None, None, :]).reshape(n_paths, -1)

    # Compressed atoms of the four terms [1, n_z, n_x, k] per path: [P, 4, N_z N_x m].
    basis = np.stack([kron3(a_z, a_x, dq), kron3(zz, a_x, dq), kron3(a_z, xx, dq), kron3(a_z, a_x, dkq)], axis=1)
    c = _coefficients(delay_s, azimuth_rad, elevation_rad, gain, cfg, link, angle_jacobian)  # [P, n, 4]
    n_par = c.shape[1]
    cols = np.einsum("iap,ipr->iar", c, basis).reshape(n_paths * n_par, -1)  # [P n, rows]
    order = np.concatenate([np.arange(n_keep, n_paths * n_par), np.arange(n_keep)])
    a = math.sqrt(2.0 / noise_variance_w) * np.concatenate([cols[order].real, cols[order].imag], axis=1).T
    norms = np.linalg.norm(a, axis=0)
    if not np.all(norms > 0.0) or not np.all(np.isfinite(norms)):
        raise np.linalg.LinAlgError(f"Jacobian column norms {norms.tolist()} not positive and finite")
    r = np.asarray(np.linalg.qr(a / norms, mode="r"), dtype=np.float64)
    n_nuis = order.shape[0] - n_keep
    r_kk = r[n_nuis:, n_nuis:] * norms[n_nuis:]
    out = r_kk.T @ r_kk
    return np.asarray(0.5 * (out + out.T), dtype=np.float64)


@dataclass(frozen=True)
class EeclbResult:
    """R_k, the position information and the intermediate quantities.

    covariance_m2 [2, 2]: R_k (x-y block) [m^2]; when ``information_form`` it is the capped
    covariance V diag(min(1 / lambda_i, SINGULAR_COVARIANCE_M2)) V^T of the information
    Y = V diag(lambda) V^T (finite, for the published fix), and SINGULAR_COVARIANCE_M2 I when
    not ``well_posed``. fix_covariance_m2 [3, 3]: the bound on the 3-D fix (x, y, z), capped the
    same way in information form (NaN when not well posed); channel_fim [4, 4]: the channel
    information of [L_DL, L_UL, az, el] with the delays as path lengths L = c tau [m]
    (F_eta of eta = [tau_DL, tau_UL, az, el] scaled by d tau / d L = 1/c; block diagonal;
    :func:`channel_fim_in_length_units`); well_posed: the information is usable by
    the filter (False: zero gain / no delay information, a predicted position straight below the
    RSU, a singular nuisance block, non-finite or indefinite information, or no direction with
    variance below the cap; ``reason`` says why and the tracker skips the update);
    n_dl_in_cell / n_ul_in_cell: paths used per link (1 in ``los`` mode);
    information_m2inv [2, 2] [1/m^2]: Y, the Fisher information of the horizontal position with
    z and b marginalised (R_k^-1 when R_k is well conditioned; zeros when not well posed);
    information_form: R_k is ill-conditioned (criterion in :func:`eeclb_detail`): the filter must
    use Y (information-form update), not R_k; angles_from_prediction: the UL azimuth estimate was
    on the endfire boundary and the angular derivatives were evaluated at the predicted angles
    (:func:`eeclb_detail`). ``reason`` also carries a note in these two cases ("" otherwise).
    fix_information_m2inv [3, 3] [1/m^2]: in information form the information Y_3 of the 3-D fix
    (b marginalised; :func:`position_information`), the quantity the capped
    ``fix_covariance_m2`` is made from; None in covariance form (it is fix_covariance_m2^-1).
    """

    covariance_m2: FloatArray
    fix_covariance_m2: FloatArray
    channel_fim: FloatArray
    well_posed: bool
    reason: str
    n_dl_in_cell: int
    n_ul_in_cell: int
    information_m2inv: FloatArray = field(default_factory=lambda: np.zeros((2, 2)))
    information_form: bool = False
    angles_from_prediction: bool = False
    fix_information_m2inv: FloatArray | None = None


def _equivalent_fim(paths: PathSet, idx: npt.NDArray[np.intp], cfg: SystemConfig, noise_variance_w: float,
                    n_keep: int, los_angles_rad: tuple[float, float] | None = None) -> FloatArray:
    """Equivalent FIM of the LoS path idx[0] (n_keep parameters), all else nuisance.

    los_angles_rad: (az, el) at which the LoS path's angular derivatives are evaluated (None: its
    own estimate). The angles of the other (nuisance) paths are parametrised by their spatial
    frequencies (u_x, u_z): the Schur complement does not depend on an invertible
    reparametrisation of the nuisance, and (u_x, u_z) stays regular at endfire where (az, el)
    does not (a nuisance path estimated on the boundary would otherwise make the block singular).
    The Schur complement is taken from the FIM when the scaled nuisance block has a condition
    number <= NUISANCE_CONDITION_MAX (rounding error below 1e-8 relative, measured on the lane),
    else from the QR factorisation of the Jacobian (:func:`_schur_from_jacobian`).
    """
    i0 = int(idx[0])
    if los_angles_rad is None:
        los_angles_rad = (float(paths.azimuth_rad[i0]), float(paths.elevation_rad[i0]))
    if idx.shape[0] == 1:
        # the angles enter the one-path FIM only through d u / d(az, el) (los_equivalent_fim)
        return los_equivalent_fim(float(paths.delay_s[i0]), los_angles_rad[0], los_angles_rad[1],
                                  complex(paths.gain[i0]), cfg, paths.link, noise_variance_w)
    grad = None
    if paths.link is Link.UL:
        grad = np.tile(np.array([1.0, 0.0, 1.0]), (idx.shape[0], 1))
        grad[0] = angle_jacobian_at(los_angles_rad[0], los_angles_rad[1])[0]
    fim = fisher_information(paths.delay_s[idx], paths.azimuth_rad[idx], paths.elevation_rad[idx], paths.gain[idx],
                             cfg, paths.link, noise_variance_w, angle_jacobian=grad)
    if _scaled_condition(fim[n_keep:, n_keep:]) <= NUISANCE_CONDITION_MAX:
        return _schur(fim, n_keep)
    return _schur_from_jacobian(paths.delay_s[idx], paths.azimuth_rad[idx], paths.elevation_rad[idx],
                                paths.gain[idx], cfg, paths.link, noise_variance_w, n_keep, grad)


#: d tau / d L of eta = [tau_DL, tau_UL, az, el] against [L_DL, L_UL, az, el] (L = c tau).
_TAU_PER_LENGTH = np.array([1.0 / SPEED_OF_LIGHT_MPS, 1.0 / SPEED_OF_LIGHT_MPS, 1.0, 1.0])
_TAU_PER_LENGTH.setflags(write=False)


def channel_fim_in_length_units(f_eta_s: FloatArray) -> FloatArray:
    """F of [L_DL, L_UL, az, el] [4, 4] (L = c tau [m]) from F_eta of [tau_DL, tau_UL, az, el]
    (delays in s): F_L = D F_eta D, D = diag(1/c, 1/c, 1, 1). Path lengths keep the entries
    O(1..1e6) (a delay information is O(1e18..1e20) s^-2)."""
    return np.asarray(f_eta_s * np.outer(_TAU_PER_LENGTH, _TAU_PER_LENGTH))


def _ill_posed(reason: str, n_dl: int, n_ul: int, f_eta: FloatArray | None = None) -> EeclbResult:
    cov = SINGULAR_COVARIANCE_M2 * np.eye(2)
    fim = np.full((4, 4), np.nan) if f_eta is None else channel_fim_in_length_units(f_eta)
    return EeclbResult(cov, np.full((3, 3), np.nan), fim, False, reason, n_dl, n_ul)


def _eig2(a: float, b: float, d: float) -> tuple[float, float]:
    """(lambda_min, lambda_max) of the symmetric [[a, b], [b, d]] (closed form)."""
    half_tr = 0.5 * (a + d)
    rad = math.hypot(0.5 * (a - d), b)
    return half_tr - rad, half_tr + rad


def r_well_conditioned(cov_m2: FloatArray) -> bool:
    """The switch criterion of :func:`eeclb_detail`: R = ``cov_m2`` [2, 2] is finite, positive
    definite, lambda_max(R) <= SINGULAR_COVARIANCE_M2 and cond(R) = lambda_max / lambda_min
    <= CONDITION_MAX."""
    (a, b), (_, d) = np.asarray(cov_m2, dtype=np.float64).tolist()
    return _well_conditioned(a, b, d)


def _well_conditioned(a: float, b: float, d: float) -> bool:
    """:func:`r_well_conditioned` of [[a, b], [b, d]] (scalars)."""
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(d)):
        return False
    lo, hi = _eig2(a, b, d)
    return lo > 0.0 and hi <= SINGULAR_COVARIANCE_M2 and hi <= CONDITION_MAX * lo


def capped_covariance(information: FloatArray, cap_m2: float = SINGULAR_COVARIANCE_M2) -> FloatArray:
    """V diag(min(1 / lambda_i, cap)) V^T for the PSD information V diag(lambda) V^T [n, n]:
    the covariance with every direction of variance above ``cap_m2`` (or of no information)
    capped at ``cap_m2`` [m^2]. Finite, symmetric positive definite."""
    lam, vec = np.linalg.eigh(0.5 * (information + information.T))
    var = np.full_like(lam, cap_m2)
    seen = lam > 1.0 / cap_m2
    var[seen] = 1.0 / lam[seen]
    out = (vec * var) @ vec.T
    return np.asarray(0.5 * (out + out.T))


def position_information(channel_fim: FloatArray, predicted_position_m: FloatArray, cfg: SystemConfig
                         ) -> tuple[FloatArray, FloatArray]:
    """(Y [2, 2], Y_3 [3, 3]) [1/m^2]: the Fisher information of the horizontal position (z and
    b marginalised) and of the 3-D position (b marginalised), in information form.

    ``channel_fim`` is the channel information of [L_DL, L_UL, az, el] in path-length units
    (:func:`channel_fim_in_length_units`, as in ``EeclbResult.channel_fim``).
    F = T^T F_L T [4, 4] in (x, y, z, b) with T = d[L_DL, L_UL, az, el] / d[x, y, z, b]
    (geometry.los_channel_jacobian at the predicted position, delay rows times c);
    Y_3 = F_xyz - F_xyz,b F_bb^-1 F_b,xyz and Y = Y_3,xy - Y_3,xy,z Y_3,zz^-1 Y_3,z,xy (Schur
    complements). Only the scalars F_bb = J_DL + J_UL,tau (the clock
    bias is seen with opposite signs on the two links) and Y_3,zz (the height, seen by the range
    and the elevation) are divided by; neither degenerates when the azimuth information does, so
    Y is accurate even when it is (near-)singular, which R_k = Y^-1 cannot be. Y = R_k^-1
    whenever R_k exists (module docstring, step 5; tested). Raises TrackerError when F_bb or
    Y_3,zz is not positive.
    """
    t = geometry.los_channel_jacobian(predicted_position_m, cfg.rsu_position, rsu_rotation(cfg))
    t = t / _TAU_PER_LENGTH[:, None]  # d[L_DL, L_UL, az, el] / d[x, y, z, b]
    f = t.T @ channel_fim @ t
    f = 0.5 * (f + f.T)
    f_bb = float(f[3, 3])
    if not (f_bb > 0.0 and math.isfinite(f_bb)):
        raise TrackerError(f"no clock-bias information (F_bb = {f_bb!r})")
    y3 = f[:3, :3] - np.outer(f[:3, 3], f[3, :3]) / f_bb
    y3 = 0.5 * (y3 + y3.T)
    f_zz = float(y3[2, 2])
    if not (f_zz > 1e-12 * float(np.max(np.abs(y3))) and math.isfinite(f_zz)):
        raise TrackerError(f"no height information to marginalise (Y_zz = {f_zz!r})")
    y2 = y3[:2, :2] - np.outer(y3[:2, 2], y3[2, :2]) / f_zz
    return np.asarray(0.5 * (y2 + y2.T)), np.asarray(y3)


def fix_jacobian(predicted_position_m: FloatArray, cfg: SystemConfig) -> FloatArray:
    """D = d x / d[r, az, el] [3, 3] of the fix x = x_RSU + r R u(az, el) at the predicted
    position: D = R [u, r du/daz, r du/del]. D = M^{-1} with M = geometry.range_azel_jacobian,
    so D Sigma_q D^T equals the x-y-z block of (T^T F_eta T)^{-1} (T = los_channel_jacobian)
    when b is marginalised (module docstring, step 5)."""
    rot = rsu_rotation(cfg)
    # geometry.range_azel, unrolled: v = R^T (x - x_RSU), u = v / r.
    vx, vy, vz = (rot.T @ (np.asarray(predicted_position_m, dtype=np.float64) - cfg.rsu_position)).tolist()
    rho = math.hypot(vx, vy)
    r = math.hypot(rho, vz)
    ce, se = rho / r, vz / r
    sa, ca = (vx / rho, vy / rho) if rho > 0.0 else (0.0, 1.0)
    local = np.array([[ce * sa, r * ce * ca, -r * se * sa], [ce * ca, -r * ce * sa, -r * se * ca], [se, 0.0, r * ce]])
    return rot @ local


def eeclb_detail(
    dl: PathSet,
    ul: PathSet,
    dl_index: int,
    ul_index: int,
    predicted_position_m: npt.ArrayLike,
    cfg: SystemConfig,
    *,
    mode: EeclbMode = "los",
    noise_variance_w: float | None = None,
) -> EeclbResult:
    """EECLB with diagnostics (module docstring); see :func:`eeclb`.

    Covariance route (the common case): R_k = [D Sigma_q D^T]_{0:2, 0:2}, Sigma_q = L F_eta^{-1}
    L^T the bound on q = [r, az, el] (L = d q / d eta, r = c (tau_DL + tau_UL) / 2) and
    D = :func:`fix_jacobian`: the same number as the x-y block of (T^T F_eta T)^{-1} with T from
    geometry.los_channel_jacobian (tested, see :func:`eeclb_reference`), at a fraction of the cost.

    Ill-conditioned R_k, the switch criterion. R_k is used as is (``information_form`` False,
    Joseph update) iff it is finite, positive definite, lambda_max(R_k) <= SINGULAR_COVARIANCE_M2
    (1e6 m^2) and cond(R_k) = lambda_max / lambda_min <= CONDITION_MAX (1e8), i.e. iff the
    information Y = R_k^-1 has lambda_min(Y) >= 1e-6 m^-2 and cond(Y) <= 1e8
    (:func:`r_well_conditioned`). Otherwise (typically the CRU near the array's endfire, where
    the lateral position has almost no first-order information) Y is computed in information form
    (:func:`position_information`, no inversion of an ill-conditioned matrix); if Y is finite and
    positive semidefinite (eigenvalues >= -1e-10 lambda_max, then clipped at 0) with at least one
    direction of variance <= the cap, the result is well posed with ``information_form`` True,
    ``information_m2inv`` = Y and ``covariance_m2`` = :func:`capped_covariance` of Y (the
    unobserved direction's variance capped at SINGULAR_COVARIANCE_M2). The filter then updates in
    information form with Y (:func:`v2x_tracker.core.kalman.update_information`), which is exact
    where Y is singular.

    Azimuth estimate on the endfire boundary (``angles_from_prediction``). The model's direction
    u_x = cos(el) sin(az) cannot exceed cos(el), so an ML estimate of a CRU near endfire often sits
    exactly at |az| = pi/2 (here: within AZIMUTH_BOUNDARY_TOL_RAD = 1e-9 rad). The array measures
    the spatial frequencies (u_x, u_z); their information does not depend on the angles (the
    one-path FIM is G^T J_u G with J_u constant and G = d(u_x, u_z)/d(az, el) =
    :func:`angle_jacobian_at`), and all the angular degeneracy at |az| = pi/2 sits in G
    (d u_x / d az = cos(el) cos(az) = 0). That zero is a property of the constrained
    parametrisation at the boundary point, not of the data: the plug-in at the boundary claims zero
    lateral information for a CRU whose true azimuth (e.g. 88.5 deg at y = -60 m) carries plenty.
    The EECLB already evaluates the geometry (T) at the predicted position m_{k|k-1}; on the
    boundary we evaluate G there too, i.e. the FIM's angular derivatives at the angles predicted
    from m_{k|k-1} (the gains, the delays and the phases of the atoms stay the estimates), which
    makes the chain "information of u at the estimate, mapped to the position at the prediction"
    consistent. When the prediction is itself on the array axis (or is the fix, as in snapshot
    mode and for a first-fix start), G stays singular and the information form takes over. Off
    the boundary (even 1e-6 rad below it) the plug-in is kept, as the paper defines the EECLB; a
    near-singular plug-in then goes through the information form. The alternative, the plug-in at
    the boundary (zero lateral information, handled exactly by the information form; it is
    continuous in the estimate, which this choice is not at |az| = pi/2), was measured and
    rejected (bench/tracker.py ``endfire_lane``, CRB-distributed errors in (u_x, u_z), azimuth
    clipped, gated EECLB-LOS, 40 runs): at 0.5 m lateral offset (16 % of the estimates on the
    boundary) it gives RMSE_x 0.28 m and mean NEES 3.2 against 0.17 m and 2.4 here (2 is
    consistent). Dropping the lateral information of exactly the clipped estimates leaves the
    filter the others, whose u_x errors mostly point away from the boundary: a truncated sample,
    biased laterally. Keeping them with the information of the predicted geometry treats a
    clipped estimate like a winsorised one. In ``nlos`` mode the other in-cell (nuisance) paths are parametrised
    by (u_x, u_z) anyway (:func:`_equivalent_fim`), so a bounce on the boundary cannot make the
    nuisance block singular.
    """
    if mode not in ("los", "nlos"):
        raise TrackerError(f"mode={mode!r} must be 'los' or 'nlos'")
    if dl.link is not Link.DL or ul.link is not Link.UL:
        raise TrackerError(f"dl.link={dl.link.value!r}, ul.link={ul.link.value!r}: expected 'dl' and 'ul'")
    if not 0 <= dl_index < len(dl):
        raise TrackerError(f"dl_index={dl_index!r} outside the {len(dl)} paths of the DL")
    if not 0 <= ul_index < len(ul):
        raise TrackerError(f"ul_index={ul_index!r} outside the {len(ul)} paths of the UL")
    pos = np.asarray(predicted_position_m, dtype=np.float64)
    if pos.shape != (3,) or not (math.isfinite(pos[0]) and math.isfinite(pos[1]) and math.isfinite(pos[2])):
        raise TrackerError(f"predicted_position_m={pos!r} must be 3 finite numbers")
    sigma2 = cfg.noise_variance_w if noise_variance_w is None else float(noise_variance_w)
    if not (sigma2 > 0 and math.isfinite(sigma2)):
        raise TrackerError(f"noise_variance_w={noise_variance_w!r} must be positive and finite")
    if not (math.isfinite(dl.delay_s[dl_index]) and math.isfinite(ul.delay_s[ul_index])
            and math.isfinite(ul.azimuth_rad[ul_index]) and math.isfinite(ul.elevation_rad[ul_index])
            and cmath.isfinite(dl.gain[dl_index]) and cmath.isfinite(ul.gain[ul_index])):
        raise TrackerError(f"non-finite parameters in the LoS pair (dl_index={dl_index}, ul_index={ul_index})")

    if mode == "los":
        idx_dl = idx_ul = None
        n_dl = n_ul = 1
    else:
        idx_dl = resolution_cell(dl, dl_index, cfg)
        idx_ul = resolution_cell(ul, ul_index, cfg)
        n_dl, n_ul = int(idx_dl.shape[0]), int(idx_ul.shape[0])
    rsu = cfg.rsu_position
    if math.hypot(float(pos[0] - rsu[0]), float(pos[1] - rsu[1])) < 1e-6:
        return _ill_posed("predicted position straight below the RSU (azimuth undefined)", n_dl, n_ul)
    az_hat, el_hat = float(ul.azimuth_rad[ul_index]), float(ul.elevation_rad[ul_index])
    on_boundary = abs(abs(az_hat) - 0.5 * math.pi) <= AZIMUTH_BOUNDARY_TOL_RAD
    note = ""
    if on_boundary:
        _, az_g, el_g = geometry.range_azel(pos, rsu, rsu_rotation(cfg)).tolist()
        note = (f"azimuth estimate {az_hat:.6f} rad on the endfire boundary: angular derivatives at the predicted "
                f"angles (az {az_g:.6f}, el {el_g:.6f} rad)")
    else:
        az_g, el_g = az_hat, el_hat
    scalar = n_dl == 1 and n_ul == 1
    if scalar:
        # LoS alone: scalars, the delay decoupled from the angles (los_equivalent_fim).
        f_dl = _los_fim_scalars(0.0, 0.0, 0.0, complex(dl.gain[dl_index]), cfg, Link.DL, sigma2)[0]
        f_tau, a_, b_, c_ = _los_fim_scalars(float(ul.delay_s[ul_index]), az_g, el_g, complex(ul.gain[ul_index]),
                                             cfg, Link.UL, sigma2)
        j_ul = np.array([[f_tau, 0.0, 0.0], [0.0, a_, b_], [0.0, b_, c_]])
    else:
        assert idx_dl is not None and idx_ul is not None
        try:
            j_dl = _equivalent_fim(dl, idx_dl, cfg, sigma2, 1)
            j_ul = _equivalent_fim(ul, idx_ul, cfg, sigma2, 3, (az_g, el_g))
        except np.linalg.LinAlgError as exc:
            return _ill_posed(f"singular nuisance information ({exc})", n_dl, n_ul)
        f_dl = float(j_dl[0, 0])
        j_ul = 0.5 * (j_ul + j_ul.T)
        f_tau = float(j_ul[0, 0])
    if not (f_dl > 0.0 and f_tau > 0.0 and math.isfinite(f_dl) and math.isfinite(f_tau)):
        return _ill_posed(f"no delay information (DL {f_dl!r}, UL {f_tau!r})", n_dl, n_ul)
    f_eta = np.zeros((4, 4))
    f_eta[0, 0] = f_dl
    f_eta[1:, 1:] = j_ul
    if not (math.isfinite(a_) and math.isfinite(b_) and math.isfinite(c_) if scalar else np.all(np.isfinite(j_ul))):
        return _ill_posed(f"non-finite UL information {j_ul.tolist()}", n_dl, n_ul, f_eta)

    # Covariance route; kept only when R_k is well conditioned (docstring).
    half_c = 0.5 * SPEED_OF_LIGHT_MPS
    cov_q: FloatArray | None = None
    if scalar:
        det2 = a_ * c_ - b_ * b_
        if det2 > 0.0 and math.isfinite(det2):
            var_r = half_c * half_c * (1.0 / f_dl + 1.0 / f_tau)
            cov_q = np.array([[var_r, 0.0, 0.0], [0.0, c_ / det2, -b_ / det2], [0.0, -b_ / det2, a_ / det2]])
    else:
        det_ul = float(np.linalg.det(j_ul))
        if math.isfinite(det_ul) and det_ul > 1e-12 * f_tau * abs(j_ul[1, 1] * j_ul[2, 2]) and det_ul > 0.0:
            cov_ul = np.linalg.inv(j_ul)
            cov_q = np.empty((3, 3))
            cov_q[0, 0] = half_c * half_c * (1.0 / f_dl + cov_ul[0, 0])
            cov_q[0, 1:] = cov_q[1:, 0] = half_c * cov_ul[0, 1:]
            cov_q[1:, 1:] = cov_ul[1:, 1:]
    if cov_q is not None:
        d = fix_jacobian(pos, cfg)
        cov3 = d @ cov_q @ d.T
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = cov3.tolist()
        r01 = 0.5 * (r01 + r10)
        cov3 = np.array([[r00, r01, 0.5 * (r02 + r20)], [r01, r11, 0.5 * (r12 + r21)],
                         [0.5 * (r02 + r20), 0.5 * (r12 + r21), r22]])
        if _well_conditioned(r00, r01, r11):
            cov = np.array([[r00, r01], [r01, r11]])
            det = r00 * r11 - r01 * r01
            info = np.array([[r11 / det, -r01 / det], [-r01 / det, r00 / det]])
            return trusted(EeclbResult, covariance_m2=cov, fix_covariance_m2=cov3,
                           channel_fim=channel_fim_in_length_units(f_eta), well_posed=True,
                           reason=note, n_dl_in_cell=n_dl, n_ul_in_cell=n_ul, information_m2inv=info,
                           information_form=False, angles_from_prediction=on_boundary,
                           fix_information_m2inv=None)

    # Information route (docstring): Y without inverting an ill-conditioned matrix.
    f_len = channel_fim_in_length_units(f_eta)
    try:
        y2, y3 = position_information(f_len, pos, cfg)
    except TrackerError as exc:
        return _ill_posed(f"ill-conditioned position information: {exc}", n_dl, n_ul, f_eta)
    if not (np.all(np.isfinite(y2)) and np.all(np.isfinite(y3))):
        return _ill_posed(f"non-finite position information (Y = {y2.tolist()})", n_dl, n_ul, f_eta)
    lo, hi = _eig2(float(y2[0, 0]), float(y2[0, 1]), float(y2[1, 1]))
    if lo < -1e-10 * max(hi, 0.0) or hi <= 0.0:
        return _ill_posed(f"position information is not positive semidefinite (eigenvalues {lo!r}, {hi!r})",
                          n_dl, n_ul, f_eta)
    if hi <= 1.0 / SINGULAR_COVARIANCE_M2:
        return _ill_posed(f"no position information (largest eigenvalue of Y {hi!r} m^-2 <= "
                          f"1 / {SINGULAR_COVARIANCE_M2:g} m^2)", n_dl, n_ul, f_eta)
    if lo < 0.0:  # rounding below zero: clip the eigenvalue (Y = V diag(max(lambda, 0)) V^T)
        lam, vec = np.linalg.eigh(y2)
        y2 = (vec * np.maximum(lam, 0.0)) @ vec.T
        y2 = 0.5 * (y2 + y2.T)
        lo = 0.0
    cond = hi / lo if lo > 0.0 else math.inf
    why = (f"ill-conditioned R_k (cond(Y) = {cond:.3g}, largest variance {1.0 / lo if lo > 0 else math.inf:.3g} m^2): "
           f"information form, unobserved variance capped at {SINGULAR_COVARIANCE_M2:g} m^2")
    reason = f"{note}; {why}" if note else why
    return EeclbResult(capped_covariance(y2), capped_covariance(y3), f_len, True, reason, n_dl, n_ul, y2, True,
                       on_boundary, y3)


def eeclb_reference(
    dl: PathSet,
    ul: PathSet,
    dl_index: int,
    ul_index: int,
    predicted_position_m: npt.ArrayLike,
    cfg: SystemConfig,
    *,
    mode: EeclbMode = "los",
    noise_variance_w: float | None = None,
) -> FloatArray:
    """The literal chain of SPEC section 5, for tests: Jacobian-based FIM of each link
    (v2x_msgs_py.core.model.fisher_information), Schur complement, F_eta, T =
    geometry.los_channel_jacobian, [(T^T F_eta T)^{-1}]_{0:2, 0:2}. Slow; no singular handling."""
    sigma2 = cfg.noise_variance_w if noise_variance_w is None else float(noise_variance_w)
    if mode == "los":
        idx_dl = np.array([dl_index], dtype=np.intp)
        idx_ul = np.array([ul_index], dtype=np.intp)
    else:
        idx_dl = resolution_cell(dl, dl_index, cfg)
        idx_ul = resolution_cell(ul, ul_index, cfg)
    fims = []
    for paths, idx, n_keep in ((dl, idx_dl, 1), (ul, idx_ul, 3)):
        fim = model.fisher_information(paths.delay_s[idx], paths.azimuth_rad[idx], paths.elevation_rad[idx],
                                       paths.gain[idx], cfg, paths.link, sigma2)
        fims.append(_schur(fim, n_keep))
    f_eta = np.zeros((4, 4))
    f_eta[0, 0] = fims[0][0, 0]
    f_eta[1:, 1:] = fims[1]
    t = geometry.los_channel_jacobian(np.asarray(predicted_position_m, dtype=np.float64), cfg.rsu_position,
                                      rsu_rotation(cfg))
    crb = np.linalg.inv(t.T @ f_eta @ t)
    return np.asarray(crb[:2, :2])


def eeclb(
    dl: PathSet,
    ul: PathSet,
    dl_index: int,
    ul_index: int,
    predicted_position_m: npt.ArrayLike,
    cfg: SystemConfig,
    *,
    mode: EeclbMode = "los",
    noise_variance_w: float | None = None,
) -> FloatArray:
    """R_k [2, 2] [m^2]: EECLB-LOS (``mode="los"``) or EECLB-NLOS (``"nlos"``).

    dl, ul: estimated paths of the two links; dl_index, ul_index: the identified LoS pair;
    predicted_position_m [3]: m_{k|k-1} (x, y, antenna height) [m]; noise_variance_w: the
    per-entry noise variance [W] (default cfg.noise_variance_w). A singular information
    returns SINGULAR_COVARIANCE_M2 I (see :func:`eeclb_detail` for the flag).
    """
    return eeclb_detail(dl, ul, dl_index, ul_index, predicted_position_m, cfg, mode=mode,
                        noise_variance_w=noise_variance_w).covariance_m2
