"""The observation model (docs/conventions.md, "Propagation and signals"), in one place.

Link l gives Y[n_z, n_x, k] = sum_i rho_i [a_z(el_i)]_{n_z} [a_x(az_i, el_i)]_{n_x}
[d(tau_i)]_k + noise, with the steering vectors (docs/conventions.md, "Frames and geometry")

    [a_x]_n = exp(+j 2 pi / lambda d_x n cos(el) sin(az)),
    [a_z]_n = exp(+j 2 pi / lambda d_z n sin(el)),
    [d(tau)]_k = exp(-j 2 pi k df tau),  k = 0..S-1.

The uplink (RSU array) has the shape [N_z, N_x, S]; the downlink (single CRU antenna,
no angles) [1, 1, S]. Jacobians are taken with respect to the real parameter vector
xi = [xi_0, xi_1, ...] stacked path by path, xi_i = (tau, az, el, Re rho, Im rho) on the UL
and (tau, Re rho, Im rho) on the DL. The Fisher information is
Xi = 2 / sigma^2 Re{J^H J}, J = d mu / d xi, with sigma^2 the per-entry noise variance [W]
(docs/conventions.md, "Position fix, EECLB and gating").

Flattening: the model functions return [N_z, N_x, S] arrays; Jacobian rows follow the C
order of that array (the FIM does not depend on the row order).

The Fisher information (:func:`fisher_information`) is the one every package uses (the EECLB,
the posterior CRB and the bound maps of v2x_tracker, the estimator's benchmark). It is built
from separable moments instead of the [N_z N_x S, n P] Jacobian: every Jacobian column of path
i is atom_i (x) (c0 + c_z n_z + c_x n_x + c_k k) with complex coefficients C_i (d/dtau:
c_k = -j 2 pi df rho; d/daz: c_x = j k0 d_x cos(el) cos(az) rho; d/del:
c_x = -j k0 d_x sin(el) sin(az) rho, c_z = j k0 d_z cos(el) rho; gains: c0 = 1, j), and the
atoms factorise over (n_z, n_x, k), so

    [J^H J]_(i a),(j b) = sum_pq conj(C_i[a, p]) G_ij[p, q] C_j[b, q],
    G_ij[p, q] = prod over axes of sum_n n^(o_axis(p, q)) conj(atom_i[n]) atom_j[n],

with o_axis(p, q) in {0, 1, 2} the power of that axis' index in v_p v_q, v = [1, n_z, n_x, k].
Cost O(P^2 (N_z + N_x + S)). The Jacobian form Xi = 2 / sigma^2 Re{J^H J} with J =
:func:`mu_jacobian` is the test oracle (test/support/fisher_oracle.py). Where a Schur complement
of that information is ill-conditioned, :func:`whitened_jacobian` gives a factor A with
A^T A = Xi on N_z N_x 2P rows (the subcarrier factors compressed onto an orthonormal basis), so
that the complement can be taken from a QR factorisation without squaring the condition number.

Direction cosines are periodic: the phase step pi u per element (d = lambda / 2) makes u and
u + 2 the same steering vector. Distances between direction cosines are therefore taken modulo
that period (:func:`wrap_direction_cosine`); near endfire a direction u and its mirror -u are
2 - 2 |u| apart, not 2 |u| (:func:`mirror_alias_threshold`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from ..types import Link, PathSet, SystemConfig

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

PARAMS_UL: tuple[str, ...] = ("delay_s", "azimuth_rad", "elevation_rad", "gain_re", "gain_im")
PARAMS_DL: tuple[str, ...] = ("delay_s", "gain_re", "gain_im")


def mirror_alias_threshold(n_elements: int, kd_rad: float = np.pi) -> float:
    """|u| beyond which a direction cosine u and its mirror -u are within one Rayleigh cell on
    an axis of ``n_elements`` elements with phase step ``kd_rad`` per unit cosine (2 pi d /
    lambda; pi at lambda/2). With the grating period P = 2 pi / kd the mirror lies P - 2|u|
    away modulo P and a Rayleigh cell is P / N, so the threshold is P/2 (1 - 1/N): 1 - 1/N at
    lambda/2. inf when it falls outside the visible range |u| < 1 (no near-alias).
    """
    if n_elements < 2:
        return float("inf")  # one element: no phase, no direction, nothing to alias
    period = 2.0 * np.pi / kd_rad
    thr = 0.5 * period * (1.0 - 1.0 / n_elements)
    return float(thr) if thr < 1.0 else float("inf")


def wrap_direction_cosine(difference: npt.ArrayLike, kd_rad: float = np.pi) -> npt.NDArray[np.float64]:
    """A difference of direction cosines reduced to [-P/2, P/2) modulo the grating period
    P = 2 pi / kd (2 at lambda/2): the distance the array sees between two directions."""
    period = 2.0 * np.pi / kd_rad
    d = np.asarray(difference, dtype=np.float64)
    return np.asarray((d + 0.5 * period) % period - 0.5 * period)


def params_per_path(link: Link) -> int:
    return len(PARAMS_UL) if Link(link) is Link.UL else len(PARAMS_DL)


def steering_x(azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike, cfg: SystemConfig) -> ComplexArray:
    """a_x [P, N_x], [a_x]_n = exp(j 2 pi / lambda d_x n cos(el) sin(az))."""
    az = np.atleast_1d(np.asarray(azimuth_rad, dtype=np.float64))
    el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
    n = np.arange(cfg.n_x)
    phase = (2 * np.pi / cfg.wavelength_m) * cfg.d_x_m * np.cos(el) * np.sin(az)
    return np.exp(1j * phase[:, None] * n[None, :])


def steering_z(elevation_rad: npt.ArrayLike, cfg: SystemConfig) -> ComplexArray:
    """a_z [P, N_z], [a_z]_n = exp(j 2 pi / lambda d_z n sin(el))."""
    el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
    n = np.arange(cfg.n_z)
    phase = (2 * np.pi / cfg.wavelength_m) * cfg.d_z_m * np.sin(el)
    return np.exp(1j * phase[:, None] * n[None, :])


def steering_vector(azimuth_rad: float, elevation_rad: float, cfg: SystemConfig) -> ComplexArray:
    """a = a_x kron a_z [N_x N_z], antenna index n_x N_z + n_z (n_z fastest)."""
    return np.kron(steering_x(azimuth_rad, elevation_rad, cfg)[0], steering_z(elevation_rad, cfg)[0])


def delay_response(delay_s: npt.ArrayLike, cfg: SystemConfig) -> ComplexArray:
    """d(tau) [P, S], [d]_k = exp(-j 2 pi k df tau)."""
    tau = np.atleast_1d(np.asarray(delay_s, dtype=np.float64))
    k = np.arange(cfg.n_subcarriers)
    return np.exp(-2j * np.pi * cfg.subcarrier_spacing_hz * tau[:, None] * k[None, :])


def path_factors(
    delay_s: npt.ArrayLike, azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike, cfg: SystemConfig, link: Link
) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
    """The separable factors of each path's atom: a_z [P, N_z], a_x [P, N_x], d [P, S] (DL: ones
    [P, 1] for both array factors); path_atoms = a_z (x) a_x (x) d."""
    tau = np.atleast_1d(np.asarray(delay_s, dtype=np.float64))
    d = delay_response(tau, cfg)
    if Link(link) is Link.DL:
        ones = np.ones((tau.shape[0], 1), dtype=np.complex128)
        return ones, ones, d
    return steering_z(elevation_rad, cfg), steering_x(azimuth_rad, elevation_rad, cfg), d


def path_atoms(
    delay_s: npt.ArrayLike, azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike, cfg: SystemConfig, link: Link
) -> ComplexArray:
    """Unit-gain responses of each path [P, N_z, N_x, S]."""
    a_z, a_x, d = path_factors(delay_s, azimuth_rad, elevation_rad, cfg, link)
    return a_z[:, :, None, None] * a_x[:, None, :, None] * d[:, None, None, :]


def mu(
    delay_s: npt.ArrayLike,
    azimuth_rad: npt.ArrayLike,
    elevation_rad: npt.ArrayLike,
    gain: npt.ArrayLike,
    cfg: SystemConfig,
    link: Link,
) -> ComplexArray:
    """Noise-free observation mu(xi) [N_z, N_x, S] (or [1, 1, S] on the DL):
    mu[z, x, k] = sum_p g_p a_z[p, z] a_x[p, x] d[p, k], one [N_z N_x, P] x [P, S] product
    (an einsum with optimize=True searched its contraction path on every call)."""
    g = np.atleast_1d(np.asarray(gain, dtype=np.complex128))
    a_z, a_x, d = path_factors(delay_s, azimuth_rad, elevation_rad, cfg, link)
    spatial = (a_z[:, :, None] * a_x[:, None, :]).reshape(a_z.shape[0], -1) * g[:, None]
    return np.asarray((spatial.T @ d).reshape(a_z.shape[1], a_x.shape[1], d.shape[1]), dtype=np.complex128)


def mu_jacobian(
    delay_s: npt.ArrayLike,
    azimuth_rad: npt.ArrayLike,
    elevation_rad: npt.ArrayLike,
    gain: npt.ArrayLike,
    cfg: SystemConfig,
    link: Link,
) -> ComplexArray:
    """J = d vec(mu) / d xi [N_z N_x S, n P] (n = 5 on the UL, 3 on the DL; module doc)."""
    link = Link(link)
    g = np.atleast_1d(np.asarray(gain, dtype=np.complex128))
    tau = np.atleast_1d(np.asarray(delay_s, dtype=np.float64))
    n_paths = tau.shape[0]
    atoms = path_atoms(tau, azimuth_rad, elevation_rad, cfg, link)  # [P, Z, X, S]
    k = np.arange(cfg.n_subcarriers)
    d_tau = (-2j * np.pi * cfg.subcarrier_spacing_hz) * k
    cols: list[ComplexArray]
    if link is Link.DL:
        cols = [g[:, None, None, None] * atoms * d_tau[None, None, None, :], atoms, 1j * atoms]
    else:
        az = np.atleast_1d(np.asarray(azimuth_rad, dtype=np.float64))
        el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
        kw = 2 * np.pi / cfg.wavelength_m
        n_x = np.arange(cfg.n_x)[None, :]
        n_z = np.arange(cfg.n_z)[None, :]
        d_az = 1j * kw * cfg.d_x_m * (np.cos(el) * np.cos(az))[:, None] * n_x  # [P, X]
        d_el_x = -1j * kw * cfg.d_x_m * (np.sin(el) * np.sin(az))[:, None] * n_x  # [P, X]
        d_el_z = 1j * kw * cfg.d_z_m * np.cos(el)[:, None] * n_z  # [P, Z]
        ga = g[:, None, None, None] * atoms
        cols = [
            ga * d_tau[None, None, None, :],
            ga * d_az[:, None, :, None],
            ga * (d_el_x[:, None, :, None] + d_el_z[:, :, None, None]),
            atoms,
            1j * atoms,
        ]
    stacked = np.stack(cols, axis=1)  # [P, n, Z, X, S]
    return stacked.reshape(n_paths * len(cols), -1).T


# Power of (n_z, n_x, k) in v_p v_q for v = [1, n_z, n_x, k] (module docstring).
_AXIS_OF_V = np.array([-1, 0, 1, 2])
_ORDER = np.zeros((3, 4, 4), dtype=np.int64)
for _p in range(4):
    for _q in range(4):
        for _ax in range(3):
            _ORDER[_ax, _p, _q] = int(_AXIS_OF_V[_p] == _ax) + int(_AXIS_OF_V[_q] == _ax)


@lru_cache(maxsize=64)
def _powers(n_len: int) -> FloatArray:
    """[n^0, n^1, n^2] for n = 0..N-1 [N, 3] and their sums [3] (read-only, cached)."""
    n = np.arange(n_len, dtype=np.float64)
    out = np.stack([np.ones_like(n), n, n * n], axis=1)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def _index_sums(n_len: int) -> FloatArray:
    out = _powers(n_len).sum(axis=0)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _pair_indices(n_paths: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Upper-triangle (rows, columns) index arrays (cached)."""
    iu, ju = np.triu_indices(n_paths, 1)
    return iu, ju


def _axis_moments(phase: FloatArray, n_len: int) -> ComplexArray:
    """M[i, j, o] = sum_n n^o conj(f_i[n]) f_j[n], o = 0, 1, 2, for the axis factors
    f_i[n] = exp(j phase_i n) (steering vectors, delay response). conj(f_i) f_j =
    exp(j (phase_j - phase_i) n): the diagonal is the plain index sums, and only the upper
    triangle needs exponentials (the lower one is its conjugate)."""
    n_paths = phase.shape[0]
    out = np.empty((n_paths, n_paths, 3), dtype=np.complex128)
    diag = np.arange(n_paths)
    out[diag, diag, :] = _index_sums(n_len)
    if n_paths > 1:
        iu, ju = _pair_indices(n_paths)
        m = np.exp(1j * np.outer(phase[ju] - phase[iu], np.arange(n_len, dtype=np.float64))) @ _powers(n_len)
        out[iu, ju, :] = m
        out[ju, iu, :] = m.conj()
    return out


def _single_element_moments(n_paths: int) -> ComplexArray:
    """The z and x moments of the DL, which has no array (one element, index 0): 1 for the
    power 0, 0 otherwise, for every pair (= _axis_moments(zeros(P), 1))."""
    out = np.zeros((n_paths, n_paths, 3), dtype=np.complex128)
    out[:, :, 0] = 1.0
    return out


def angle_jacobian_at(azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike) -> FloatArray:
    """G [P, 3] = (d u_x / d az, d u_x / d el, d u_z / d el) = (cos el cos az, -sin el sin az,
    cos el) per path: the Jacobian of the direction cosines u_x = cos(el) sin(az),
    u_z = sin(el) with respect to the angles (d u_z / d az = 0)."""
    az = np.atleast_1d(np.asarray(azimuth_rad, dtype=np.float64))
    el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
    return np.stack([np.cos(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)], axis=1)


def _coefficients(
    delay_s: FloatArray, azimuth_rad: FloatArray, elevation_rad: FloatArray, gain: ComplexArray, cfg: SystemConfig,
    link: Link, angle_jacobian: FloatArray | None,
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


def _path_arrays(
    delay_s: npt.ArrayLike, azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike, gain: npt.ArrayLike,
    link: Link, noise_variance_w: float, angle_jacobian: npt.ArrayLike | None,
) -> tuple[FloatArray, FloatArray, FloatArray, ComplexArray, Link, FloatArray | None]:
    if not (noise_variance_w > 0 and math.isfinite(noise_variance_w)):
        raise ValueError(f"noise_variance_w={noise_variance_w!r} must be positive and finite")
    link = Link(link)
    tau = np.atleast_1d(np.asarray(delay_s, dtype=np.float64))
    n = tau.shape[0]
    az = np.broadcast_to(np.atleast_1d(np.asarray(azimuth_rad, dtype=np.float64)), (n,))
    el = np.broadcast_to(np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64)), (n,))
    g = np.atleast_1d(np.asarray(gain, dtype=np.complex128))
    if g.shape != (n,):
        raise ValueError(f"gain has shape {g.shape}, expected ({n},) like delay_s")
    grad: FloatArray | None = None
    if angle_jacobian is not None and link is Link.UL:
        grad = np.asarray(angle_jacobian, dtype=np.float64)
        if grad.shape != (n, 3) or not np.all(np.isfinite(grad)):
            raise ValueError(f"angle_jacobian has shape {grad.shape} or non-finite values, expected [{n}, 3] finite")
    return tau, az, el, g, link, grad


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
    """Xi(xi) = 2 / sigma^2 Re{J^H J} [n P, n P] (paper Sec. III-B: the FIM of the per-link
    observation), parameters per path (tau, az, el, Re rho, Im rho) on the UL and
    (tau, Re rho, Im rho) on the DL, by separable moments (module docstring).

    angle_jacobian [P, 3] (UL only): the factors (d u_x/d az, d u_x/d el, d u_z/d el) of the
    angle columns (:func:`angle_jacobian_at`). None: at the paths' own angles (the (az, el)
    parametrisation). A row (1, 0, 1) makes that path's two angle parameters the direction
    cosines (u_x, u_z) themselves, whose information does not degenerate at endfire; a row at
    other angles evaluates d u / d(az, el) there. The atoms (the phases) always use the paths'
    own angles.
    """
    tau, az, el, g, link, grad = _path_arrays(delay_s, azimuth_rad, elevation_rad, gain, link, noise_variance_w,
                                              angle_jacobian)
    mk = _axis_moments(-2.0 * np.pi * cfg.subcarrier_spacing_hz * tau, cfg.n_subcarriers)
    if link is Link.DL:
        mz = mx = _single_element_moments(tau.shape[0])
    else:
        k0 = 2.0 * np.pi / cfg.wavelength_m
        mz = _axis_moments(k0 * cfg.d_z_m * np.sin(el), cfg.n_z)
        mx = _axis_moments(k0 * cfg.d_x_m * np.cos(el) * np.sin(az), cfg.n_x)
    gram = mz[:, :, _ORDER[0]] * mx[:, :, _ORDER[1]] * mk[:, :, _ORDER[2]]  # [P, P, 4, 4]
    c = _coefficients(tau, az, el, g, cfg, link, grad)
    jhj = np.einsum("iap,ijpq,jbq->iajb", c.conj(), gram, c)
    size = tau.shape[0] * c.shape[1]
    fim = (2.0 / noise_variance_w) * np.real(jhj).reshape(size, size)
    return np.asarray(0.5 * (fim + fim.T))


def whitened_jacobian(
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
    """A [2 N_z N_x m, n P] real, m <= 2P, with A^T A = :func:`fisher_information` (same
    parameters and order): the whitened Jacobian sqrt(2 / sigma^2) [Re J; Im J] compressed along
    the subcarriers. Every column's subcarrier factor is d_i or d_i * k for some path i, so with
    Q_k an orthonormal basis of those 2P vectors (Householder QR of [d, d * k], exact to rounding
    however close the delays are) J = (I (x) Q_k) (I (x) Q_k^H) J, and the compressed rows carry
    the whole information. For Schur complements that the FIM would take with an ill-conditioned
    pivot: a QR factorisation of A (nuisance columns first) gives them without squaring the
    condition number."""
    tau, az, el, g, link, grad = _path_arrays(delay_s, azimuth_rad, elevation_rad, gain, link, noise_variance_w,
                                              angle_jacobian)
    n_paths = tau.shape[0]
    a_z, a_x, d = path_factors(tau, az, el, cfg, link)  # [P, Z], [P, X], [P, S]
    n_z, n_x = a_z.shape[1], a_x.shape[1]
    k = np.arange(cfg.n_subcarriers, dtype=np.float64)
    q_k = np.linalg.qr(np.concatenate([d, d * k], axis=0).T, mode="reduced")[0]  # [S, m]
    dq = d @ q_k.conj()  # [P, m]: Q_k^H d_i
    dkq = (d * k) @ q_k.conj()  # [P, m]: Q_k^H (d_i * k)
    zz = a_z * np.arange(n_z)
    xx = a_x * np.arange(n_x)

    def kron3(fz: ComplexArray, fx: ComplexArray, fk: ComplexArray) -> ComplexArray:
        return (fz[:, :, None, None] * fx[:, None, :, None] * fk[:, None, None, :]).reshape(n_paths, -1)

    # Compressed atoms of the four terms [1, n_z, n_x, k] per path: [P, 4, N_z N_x m].
    basis = np.stack([kron3(a_z, a_x, dq), kron3(zz, a_x, dq), kron3(a_z, xx, dq), kron3(a_z, a_x, dkq)], axis=1)
    c = _coefficients(tau, az, el, g, cfg, link, grad)  # [P, n, 4]
    cols = np.einsum("iap,ipr->iar", c, basis).reshape(n_paths * c.shape[1], -1)  # [P n, rows]
    return np.asarray(math.sqrt(2.0 / noise_variance_w) * np.concatenate([cols.real, cols.imag], axis=1).T)


def single_path_information(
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
    Var(n) = (N_axis^2 - 1) / 12: the delay is decoupled from the angles.
    """
    if not (noise_variance_w > 0 and math.isfinite(noise_variance_w)):
        raise ValueError(f"noise_variance_w={noise_variance_w!r} must be positive and finite")
    s = cfg.n_subcarriers
    w0 = 2.0 * math.pi * cfg.subcarrier_spacing_hz
    var_k = (s * s - 1) / 12.0
    power = float(abs(complex(gain))) ** 2
    if Link(link) is Link.DL:
        return np.array([[(2.0 * s * power / noise_variance_w) * w0 * w0 * var_k]])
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
    j_aa, j_ae, j_ee = scale * alpha * alpha * var_x, scale * alpha * beta * var_x, \
        scale * (beta * beta * var_x + gamma * gamma * var_z)
    return np.array([[scale * w0 * w0 * var_k, 0.0, 0.0], [0.0, j_aa, j_ae], [0.0, j_ae, j_ee]])


def crb(
    delay_s: npt.ArrayLike,
    azimuth_rad: npt.ArrayLike,
    elevation_rad: npt.ArrayLike,
    gain: npt.ArrayLike,
    cfg: SystemConfig,
    link: Link,
    noise_variance_w: float,
) -> FloatArray:
    """Cramer-Rao bound Xi^{-1} [n P, n P] of all path parameters (gains included)."""
    fim = fisher_information(delay_s, azimuth_rad, elevation_rad, gain, cfg, link, noise_variance_w)
    return np.asarray(np.linalg.inv(fim), dtype=np.float64)


def resolution_cell(paths: PathSet, index: int, cfg: SystemConfig) -> npt.NDArray[np.intp]:
    """Indices of the paths of ``paths`` inside the LoS resolution cell of path ``index``,
    ``index`` first (docs/tracker.md, "Lock"): an estimated path j lies in it when
    |tau_j - tau_0| < 1 / W (W = S df) and, on the UL, the array cannot resolve it in angle:
    with the normalised direction cosines u_x = (2 d_x / lambda) cos(el) sin(az) and
    u_z = (2 d_z / lambda) sin(el), |u_x,j - u_x,0|_2 < 2 / N_x AND |u_z,j - u_z,0|_2 < 2 / N_z,
    |.|_2 the distance modulo the grating period 2 (:func:`wrap_direction_cosine`: near endfire
    a mirror component at -u_x is 2 - 2 |u_x| from u_x, an alias the array cannot resolve). The
    DL has no array: the delay condition alone."""
    inside = np.abs(paths.delay_s - paths.delay_s[index]) < 1.0 / cfg.bandwidth_hz
    if paths.link is Link.UL:
        kd_x = 2.0 * math.pi * cfg.d_x_m / cfg.wavelength_m
        kd_z = 2.0 * math.pi * cfg.d_z_m / cfg.wavelength_m
        ux = np.cos(paths.elevation_rad) * np.sin(paths.azimuth_rad)
        uz = np.sin(paths.elevation_rad)
        # in units of the Rayleigh cell 2 / N of the normalised cosine (kd u / pi)
        inside &= np.abs(wrap_direction_cosine(ux - ux[index], kd_x)) * (kd_x / math.pi) < 2.0 / cfg.n_x
        inside &= np.abs(wrap_direction_cosine(uz - uz[index], kd_z)) * (kd_z / math.pi) < 2.0 / cfg.n_z
    inside[index] = False
    return np.concatenate((np.array([index], dtype=np.intp), np.flatnonzero(inside)))


def delay_variance_s2(paths: PathSet, index: int, cfg: SystemConfig, noise_variance_w: float) -> float:
    """[Xi^-1] of path ``index``'s delay [s^2]: its CRB with every other parameter of ``paths``
    unknown (its gain, the other paths' delays, gains and, on the UL, direction cosines (u_x, u_z),
    which stay regular at endfire). From the QR factorisation A = Q R of the whitened Jacobian
    (:func:`whitened_jacobian`, A^T A = Xi): [Xi^-1]_ii = ||R^-T e_i||^2, without forming Xi
    (which squares the condition number of two near-coincident paths). inf when R is singular to
    rounding (a pair the model cannot tell apart: no information on the delay)."""
    n_paths = len(paths)
    if not 0 <= index < n_paths:
        raise ValueError(f"index={index} is not a path of a set of {n_paths}")
    return _variance_of_column(_u_jacobian(paths, cfg, noise_variance_w), index * params_per_path(paths.link))


Tie = tuple[int, int, npt.ArrayLike] | tuple[int, int, npt.ArrayLike, npt.ArrayLike]


def tied_delay_variance_s2(paths: PathSet, index: int, ties: Sequence[Tie], cfg: SystemConfig,
                           noise_variance_w: float) -> float:
    """:func:`delay_variance_s2` with some paths' parameters following other paths' (e.g. j the
    ground image of i: docs/tracker.md, "The LoS range at the lane ends: the information limit").
    A tie (i, j, D[, E]) with n_p = n (tau, u_x, u_z, Re rho, Im rho on the UL, tau, Re rho, Im rho
    on the DL) and n_g = 3 (UL) or 1 (DL) geometric parameters:

    - D [n_g, n_g]: path j's geometry a function of path i's, d g_j = D d g_i; j's gain unknown;
    - D [n_p, n_p]: all of path j's parameters a function of path i's, d p_j = D d p_i (a known
      complex gain ratio rho_j = kappa rho_i is the gain block [[Re k, -Im k], [Im k, Re k]]);
    - E [n_p, m] (optional): m new unknowns that move path j, d p_j = E d e (e.g. an unknown
      phase of that ratio, E = (0, .., 0, Re(j rho_j), Im(j rho_j))^T).

    The whitened Jacobian's columns become A_i <- A_i + A_j D, the columns A_j E are appended and
    j's tied columns removed (the chain rule, A T); the bound is [(T^T Xi T)^-1] of path
    ``index``'s delay from the QR factorisation, as :func:`delay_variance_s2`. ``index`` must not
    be a tied path j."""
    reduced, column, _ = _tied_jacobian(paths, index, ties, cfg, noise_variance_w)
    return _variance_of_column(reduced, column)


def tied_delay_bias_s(paths: PathSet, index: int, ties: Sequence[Tie], misfit: Sequence[tuple[int, npt.ArrayLike]],
                      cfg: SystemConfig, noise_variance_w: float) -> float:
    """First-order bias [s] of path ``index``'s delay in the tied model of
    :func:`tied_delay_variance_s2` when the observation differs from that model by
    r = sum_j A_j v_j (``misfit``: pairs (j, v_j), v_j [n_p] a direction in path j's parameters
    at the true values; e.g. a fitted gain ratio (1 + eps) times too large is
    v_j = -eps (0, .., 0, Re rho_j, Im rho_j)): the least-squares step b = (A_t^T A_t)^-1 A_t^T r
    of the reduced Jacobian A_t, by QR of its normalised columns (docs/tracker.md, "The LoS range
    at the lane ends: the information limit")."""
    reduced, column, full = _tied_jacobian(paths, index, ties, cfg, noise_variance_w)
    per = params_per_path(paths.link)
    r = np.zeros(full.shape[0])
    for j, v in misfit:
        if not 0 <= j < len(paths):
            raise ValueError(f"misfit path {j} is not a path of a set of {len(paths)}")
        vm = np.asarray(v, dtype=np.float64)
        if vm.shape != (per,) or not np.all(np.isfinite(vm)):
            raise ValueError(f"misfit of path {j}: v has shape {vm.shape} (expected ({per},)) or is not finite")
        r += full[:, j * per : (j + 1) * per] @ vm
    norms = np.linalg.norm(reduced, axis=0)
    q, rr = np.linalg.qr(reduced / norms)
    return float(np.linalg.solve(rr, q.T @ r)[column] / norms[column])


def _tied_jacobian(paths: PathSet, index: int, ties: Sequence[Tie], cfg: SystemConfig, noise_variance_w: float
                   ) -> tuple[FloatArray, int, FloatArray]:
    """(A T, the column of path ``index``'s delay in it, A) for :func:`tied_delay_variance_s2`."""
    n_paths = len(paths)
    if not 0 <= index < n_paths:
        raise ValueError(f"index={index} is not a path of a set of {n_paths}")
    per = params_per_path(paths.link)
    n_geo = 3 if paths.link is Link.UL else 1
    full = _u_jacobian(paths, cfg, noise_variance_w)
    a = full.copy()
    extra: list[FloatArray] = []
    gone: set[int] = set()
    dependent: set[int] = set()
    for tie in ties:
        i, j, d = tie[0], tie[1], tie[2]
        if not (0 <= i < n_paths and 0 <= j < n_paths) or i == j:
            raise ValueError(f"tie ({i}, {j}) is not a pair of distinct paths of a set of {n_paths}")
        if j in dependent or j == index:
            raise ValueError(f"path {j} is tied twice or is the path whose delay is bounded ({index})")
        dm = np.asarray(d, dtype=np.float64)
        if dm.shape not in ((n_geo, n_geo), (per, per)) or not np.all(np.isfinite(dm)):
            raise ValueError(f"tie ({i}, {j}): D has shape {dm.shape} (expected {(n_geo, n_geo)} or {(per, per)}) "
                             "or is not finite")
        n_t = dm.shape[0]
        a_j = a[:, j * per : (j + 1) * per].copy()
        a[:, i * per : i * per + n_t] += a_j[:, :n_t] @ dm
        if len(tie) == 4:
            em = np.asarray(tie[3], dtype=np.float64)
            if em.ndim != 2 or em.shape[0] != per or not np.all(np.isfinite(em)):
                raise ValueError(f"tie ({i}, {j}): E has shape {em.shape} (expected ({per}, m)) or is not finite")
            extra.append(a_j @ em)
        dependent.add(j)
        gone.update(range(j * per, j * per + n_t))
    keep = [c for c in range(a.shape[1]) if c not in gone]
    return np.concatenate([a[:, keep], *extra], axis=1), keep.index(index * per), full


def _u_jacobian(paths: PathSet, cfg: SystemConfig, noise_variance_w: float) -> FloatArray:
    """:func:`whitened_jacobian` of a path set with the direction cosines (u_x, u_z) as the UL's
    angle parameters."""
    grad = np.tile(np.array([1.0, 0.0, 1.0]), (len(paths), 1)) if paths.link is Link.UL else None
    return whitened_jacobian(paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain, cfg, paths.link,
                             noise_variance_w, angle_jacobian=grad)


def _variance_of_column(a: FloatArray, column: int) -> float:
    """[(A^T A)^-1]_cc = ||R^-T e_c||^2 from A = Q R; inf when R is singular to rounding."""
    r: FloatArray = np.asarray(np.linalg.qr(a, mode="r"), dtype=np.float64)
    diag = np.abs(np.diag(r))
    if r.shape[0] < r.shape[1] or not np.all(np.isfinite(diag)) or diag.min() <= 1e-13 * diag.max():
        return math.inf
    e = np.zeros(r.shape[1])
    e[column] = 1.0
    x = _solve_upper_transposed(r, e)
    v = float(x @ x)
    return v if math.isfinite(v) and v > 0.0 else math.inf


def _solve_upper_transposed(r: FloatArray, b: FloatArray) -> FloatArray:
    """x with R^T x = b for upper-triangular R (forward substitution)."""
    n = r.shape[1]
    x = np.zeros(n)
    for i in range(n):
        x[i] = (b[i] - r[:i, i] @ x[:i]) / r[i, i]
    return x
