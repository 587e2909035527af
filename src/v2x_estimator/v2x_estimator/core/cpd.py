"""Spatially augmented tensor CPD of the paper for the uplink observation Y [N_z, N_x, S].

The augmented tensor Yt = sum_i rho_i a~_z(theta_i, tau_i) o a~_x(theta_i, tau_i) o d~(tau_i)
+ noise, with a~_z = a_z kron [d]_{1:n_z'+1}, a~_x = a_x kron [d]_{1:n_x'+1}, d~ = [d]_{1:V}
(the paper writes [d]_{1:n_z+1} in a~_x too, a typo), is decomposed by the CPD
min ||Yh - Yt||_F^2 s.t. Yh = sum_i a_z,i o a_x,i o d_i. Augmentation:

    Yt[n_z (n_z' + 1) + m_z, n_x (n_x' + 1) + m_x, v] = Y[n_z, n_x, v + m_z + m_x],
    m_z = 0..n_z', m_x = 0..n_x', v = 0..V-1, V = S - n_z' - n_x',

so that a path contributes rho (a_z kron d[0:n_z'+1]) o (a_x kron d[0:n_x'+1]) o d[0:V].

The CPD is alternating least squares started from a GEVD of the HOSVD core (exact for a
noise-free tensor of rank R <= min(I, J)), with Bro's extrapolation line search, an iteration
cap and a relative tolerance. Per component: the delay from the lag-1 phase of the
frequency factor, tau = -angle((J_1 d_i)^H (J_2 d_i)) / (2 pi df) (J_1, J_2 select the first
and the last V - 1 entries), then the elevation and the azimuth by 1-D maximisation,
el = argmax |a_z,i^H a~_z(el, tau)|^2, az = argmax |a_x,i^H a~_x(az, el, tau)|^2 (grid, then a
bounded Brent refinement), and finally the gains by least squares on the original tensor,
rho = A^+ y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from .separable import Geometry

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

#: Grid of the 1-D angle searches [rad] before the Brent refinement.
_ANGLE_GRID = np.linspace(-math.pi / 2, math.pi / 2, 181)


@lru_cache(maxsize=16)
def _augment_index(
    n_z: int, n_x: int, n_sub: int, n_z_aug: int, n_x_aug: int
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    v = n_sub - n_z_aug - n_x_aug
    zi = np.repeat(np.arange(n_z), n_z_aug + 1)
    mz = np.tile(np.arange(n_z_aug + 1), n_z)
    xi = np.repeat(np.arange(n_x), n_x_aug + 1)
    mx = np.tile(np.arange(n_x_aug + 1), n_x)
    kk = mz[:, None, None] + mx[None, :, None] + np.arange(v)[None, None, :]
    return zi[:, None, None], xi[None, :, None], kk


def augment(data: ComplexArray, n_z_aug: int, n_x_aug: int) -> ComplexArray:
    """Spatially augmented tensor [N_z (n_z'+1), N_x (n_x'+1), S - n_z' - n_x'] (module doc)."""
    n_z, n_x, n_sub = data.shape
    zi, xi, kk = _augment_index(n_z, n_x, n_sub, n_z_aug, n_x_aug)
    return np.asarray(data[zi, xi, kk], dtype=np.complex128)


def frequency_eig(tensor: ComplexArray) -> tuple[FloatArray, ComplexArray]:
    """Eigenvalues (ascending) and eigenvectors of F F^H, F = tensor.reshape(I J, K) the
    frequency unfolding: its eigenvalues are the squared singular values that
    :func:`noise_rank` counts, and its eigenvectors give :func:`gevd_init` the frequency
    factor's subspace (computed once for both)."""
    i, j, k = tensor.shape
    unfold = tensor.reshape(i * j, k)
    vals, vecs = np.linalg.eigh(unfold @ unfold.conj().T)
    return np.asarray(vals, dtype=np.float64), np.asarray(vecs, dtype=np.complex128)


def noise_rank(
    tensor: ComplexArray,
    noise_variance_w: float,
    *,
    factor: float = 2.0,
    eig: tuple[FloatArray, ComplexArray] | None = None,
) -> int:
    """Number of singular values of the frequency unfolding above ``factor`` times the
    Marchenko-Pastur edge sigma (sqrt(m) + sqrt(n)) of white noise (a starting rank; the
    GLRT decides the final order). ``eig``: :func:`frequency_eig` of ``tensor`` if known."""
    i, j, k = tensor.shape
    vals = (frequency_eig(tensor) if eig is None else eig)[0]
    sv = np.sqrt(np.maximum(vals, 0.0))
    edge = factor * math.sqrt(noise_variance_w) * (math.sqrt(i * j) + math.sqrt(k))
    return int(np.count_nonzero(sv > edge))


@dataclass(frozen=True)
class CpdResult:
    """Factors A [I, R], B [J, R], C [K, R] of Yt ~ sum_r A_r o B_r o C_r, ALS counts."""

    a: ComplexArray
    b: ComplexArray
    c: ComplexArray
    n_iterations: int
    converged: bool
    relative_error: float


def _khatri_rao(a: ComplexArray, b: ComplexArray) -> ComplexArray:
    """Column-wise Kronecker product [I J, R], row index i J + j."""
    return np.asarray((a[:, None, :] * b[None, :, :]).reshape(a.shape[0] * b.shape[0], a.shape[1]))


def _mode_products(t: ComplexArray, b: ComplexArray, c: ComplexArray, mode: int) -> ComplexArray:
    """M = T_(mode) conj(KR of the other two factors) (right-hand side of one ALS update).

    mode 0: sum_jk T_ijk conj(b_jr c_kr); mode 1: sum_ik T_ijk conj(b_ir c_kr);
    mode 2: sum_ij T_ijk conj(b_ir c_jr).
    """
    i, j, k = t.shape
    if mode == 2:
        return np.asarray(t.reshape(i * j, k).T @ _khatri_rao(b, c).conj(), dtype=np.complex128)
    x = (t.reshape(i * j, k) @ c.conj()).reshape(i, j, -1)
    if mode == 0:
        return np.asarray(np.einsum("ijr,jr->ir", x, b.conj()), dtype=np.complex128)
    return np.asarray(np.einsum("ijr,ir->jr", x, b.conj()), dtype=np.complex128)


def _ls_factor(m: ComplexArray, g1: ComplexArray, g2: ComplexArray) -> ComplexArray:
    """X with X (G1 o G2)^T = M (the ALS normal equations of one factor)."""
    gram = g1 * g2
    rank = gram.shape[0]
    gram = gram + 1e-13 * float(np.real(np.trace(gram))) / rank * np.eye(rank)
    return np.asarray(np.linalg.solve(gram, m.T).T, dtype=np.complex128)


def _error2(t_norm2: float, t: ComplexArray, a: ComplexArray, b: ComplexArray, c: ComplexArray) -> float:
    inner = np.sum(_mode_products(t, a, b, 2) * c.conj())
    model2 = np.sum((a.conj().T @ a) * (b.conj().T @ b) * (c.conj().T @ c)).real
    return float(max(t_norm2 - 2.0 * inner.real + model2, 0.0))


def _leading_left(m: ComplexArray, rank: int) -> ComplexArray:
    """Leading ``rank`` left singular vectors of m [r, c] (an orthonormal basis of its dominant
    column space) from the eigenvectors of the smaller Gram matrix, m m^H or m^H m: the
    unfoldings here are 6 x 2280, 8 x 1710 and 285 x 48, and the Gram route is several times
    cheaper than an SVD. The basis differs from the SVD's by a unitary factor, to which the
    GEVD start is invariant; singular values below 1e-8 of the largest (none for the signal
    subspace of a rank chosen above the noise edge) would lose accuracy by the squaring."""
    r, c = m.shape
    if r <= c:
        _, vecs = np.linalg.eigh(m @ m.conj().T)
        return np.asarray(vecs[:, ::-1][:, :rank], dtype=np.complex128)
    vals, vecs = np.linalg.eigh(m.conj().T @ m)
    top = vecs[:, ::-1][:, :rank]
    sv = np.sqrt(np.maximum(vals[::-1][:rank], 1e-300))
    return np.asarray((m @ top) / sv[None, :], dtype=np.complex128)


def gevd_init(
    t: ComplexArray, rank: int, *, freq_eig: tuple[FloatArray, ComplexArray] | None = None
) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
    """Initial factors from the GEVD of two mode-3 mixtures of the HOSVD core (deterministic:
    the mixing vectors come from a fixed-seed generator). ``freq_eig``: :func:`frequency_eig`
    of ``t`` if known (the mode-3 basis comes from it)."""
    i, j, k = t.shape
    u1 = _leading_left(t.reshape(i, j * k), rank)
    u2 = _leading_left(t.transpose(1, 0, 2).reshape(j, i * k), rank)
    # mode 3: T3 = F^T (F the frequency unfolding), T3^H T3 = conj(F F^H): eigenvectors conj
    vals, vecs = frequency_eig(t) if freq_eig is None else freq_eig
    top = vecs[:, ::-1][:, :rank].conj()
    sv3 = np.sqrt(np.maximum(vals[::-1][:rank], 1e-300))
    u3 = np.asarray((t.reshape(i * j, k).T @ top) / sv3[None, :], dtype=np.complex128)
    # core[a, b, c] = sum_ijk t_ijk conj(u1_ia u2_jb u3_kc), contracted one mode at a time
    x = (t.reshape(i * j, k) @ u3.conj()).reshape(i, j, rank)
    core = np.tensordot(np.tensordot(u1.conj(), x, axes=([0], [0])), u2.conj(), axes=([1], [0])).transpose(0, 2, 1)
    if rank == 1:
        a = u1
        b = u2
    else:
        rng = np.random.default_rng(20240611)
        w = rng.standard_normal((2, rank)) + 1j * rng.standard_normal((2, rank))
        s1 = core @ w[0]
        s2 = core @ w[1]
        # S1 = At diag(c1) Bt^T, S2 = At diag(c2) Bt^T  =>  S1 S2^-1 = At diag(c1/c2) At^-1.
        try:
            _, vecs = np.linalg.eig(np.linalg.solve(s2.T, s1.T).T)
            bt = np.linalg.solve(vecs, s2).T
        except np.linalg.LinAlgError:
            vecs = np.eye(rank, dtype=np.complex128)
            bt = np.eye(rank, dtype=np.complex128)
        a = u1 @ vecs
        b = u2 @ bt
    c = _ls_factor(_mode_products(t, a, b, 2), a.conj().T @ a, b.conj().T @ b)
    return a, b, c


def cpd_als(
    t: ComplexArray,
    rank: int,
    *,
    max_iterations: int,
    tolerance: float,
    freq_eig: tuple[FloatArray, ComplexArray] | None = None,
) -> CpdResult:
    """Complex CPD by ALS from :func:`gevd_init`, with Bro's extrapolation (step n^(1/3),
    kept only when it lowers the error). Stops when the relative change of the squared
    error is below ``tolerance`` or after ``max_iterations`` sweeps."""
    t_norm2 = float(np.vdot(t, t).real)
    a, b, c = gevd_init(t, rank, freq_eig=freq_eig)
    err = _error2(t_norm2, t, a, b, c)
    converged = err <= 1e-28 * t_norm2
    n_iter = 0
    while not converged and n_iter < max_iterations:
        n_iter += 1
        a_old, b_old, c_old = a, b, c
        a = _ls_factor(_mode_products(t, b, c, 0), b.conj().T @ b, c.conj().T @ c)
        b = _ls_factor(_mode_products(t, a, c, 1), a.conj().T @ a, c.conj().T @ c)
        c = _ls_factor(_mode_products(t, a, b, 2), a.conj().T @ a, b.conj().T @ b)
        new_err = _error2(t_norm2, t, a, b, c)
        if n_iter > 2:
            step = n_iter ** (1.0 / 3.0)
            ae, be, ce = a_old + step * (a - a_old), b_old + step * (b - b_old), c_old + step * (c - c_old)
            ext_err = _error2(t_norm2, t, ae, be, ce)
            if ext_err < new_err:
                a, b, c, new_err = ae, be, ce, ext_err
        change = abs(err - new_err) / max(err, 1e-300)
        err = new_err
        if change < tolerance or err <= 1e-28 * t_norm2:
            converged = True
    return CpdResult(a, b, c, n_iter, converged, math.sqrt(err / max(t_norm2, 1e-300)))


def _delay_head(delay_s: float, geom: Geometry, n_aug: int) -> ComplexArray:
    """d(tau)[0:n_aug + 1], the delay part of an augmented steering vector."""
    return np.asarray(np.exp(-2j * math.pi * geom.subcarrier_spacing_hz * delay_s * np.arange(n_aug + 1)))


#: Zoom levels and points per level of the refinement between the neighbours of the grid maximum.
_ZOOM_LEVELS = 3
_ZOOM_POINTS = 21
_ZOOM_UNIT = np.linspace(0.0, 1.0, _ZOOM_POINTS)


def _maximise(objective: object, grid_values: FloatArray) -> float:
    """Grid maximum, refined between its neighbouring grid points by three vectorised zooms
    (21 points each, the bracket shrinking to the best point's neighbours: step
    2 x 1 deg / 20^3 = 4e-6 rad) and a final parabola through the best point and its two
    neighbours (vertex error of order step^3). Five calls of the vectorised objective instead
    of the ~25 scalar calls of a bounded Brent search, to the same maximiser within 1e-9 rad."""
    f = objective  # callable FloatArray -> FloatArray
    vals = f(grid_values)  # type: ignore[operator]
    i = int(np.argmax(vals))
    lo = float(grid_values[max(i - 1, 0)])
    hi = float(grid_values[min(i + 1, grid_values.shape[0] - 1)])
    best_x, best_v = float(grid_values[i]), float(vals[i])
    step = hi - lo
    for _ in range(_ZOOM_LEVELS):
        xs = lo + (hi - lo) * _ZOOM_UNIT
        v = f(xs)  # type: ignore[operator]
        j = int(np.argmax(v))
        if float(v[j]) >= best_v:
            best_x, best_v = float(xs[j]), float(v[j])
        step = float(xs[1] - xs[0])
        lo, hi = max(best_x - step, lo), min(best_x + step, hi)
    xs = np.array([best_x - step, best_x, best_x + step])
    v = f(xs)  # type: ignore[operator]
    curv = float(v[0] - 2.0 * v[1] + v[2])
    if curv < 0.0:
        x = best_x + 0.5 * step * float(v[0] - v[2]) / curv
        if abs(x - best_x) <= step:
            fx = float(f(np.array([x]))[0])  # type: ignore[operator]
            if fx >= best_v:
                return x
    return best_x


def component_parameters(cpd: CpdResult, geom: Geometry, n_z_aug: int, n_x_aug: int) -> FloatArray:
    """theta [R, 3] = (tau, az, el) of each CPD component: the lag-1 delay and the 1-D angle
    maximisations of the module docstring."""
    rank = cpd.c.shape[1]
    theta = np.zeros((rank, 3))
    nz_idx = np.arange(geom.n_z, dtype=np.float64)
    nx_idx = np.arange(geom.n_x, dtype=np.float64)
    for r in range(rank):
        cr = cpd.c[:, r]
        tau = -float(np.angle(np.vdot(cr[:-1], cr[1:]))) / (2 * math.pi * geom.subcarrier_spacing_hz)
        # (a_z(el) kron d[0:n_z'+1]) . conj(a_r) = sum_n exp(j kd_z sin(el) n) q_n with
        # q_n = sum_m d_m conj(a_r[n (n_z' + 1) + m]) (and likewise for the x factor)
        q = (_delay_head(tau, geom, n_z_aug)[None, :] * cpd.a[:, r].conj().reshape(geom.n_z, n_z_aug + 1)).sum(axis=1)
        w = (_delay_head(tau, geom, n_x_aug)[None, :] * cpd.b[:, r].conj().reshape(geom.n_x, n_x_aug + 1)).sum(axis=1)

        def f_el(el: FloatArray, q: ComplexArray = q) -> FloatArray:
            return np.asarray(np.abs(np.exp(1j * geom.kd_z * np.outer(np.sin(el), nz_idx)) @ q) ** 2, dtype=np.float64)

        el_hat = _maximise(f_el, _ANGLE_GRID)
        kx = geom.kd_x * math.cos(el_hat)

        def f_az(az: FloatArray, w: ComplexArray = w, kx: float = kx) -> FloatArray:
            return np.asarray(np.abs(np.exp(1j * kx * np.outer(np.sin(az), nx_idx)) @ w) ** 2, dtype=np.float64)

        az_hat = _maximise(f_az, _ANGLE_GRID)
        theta[r] = (tau, az_hat, el_hat)
    return theta


__all__ = ["CpdResult", "augment", "component_parameters", "cpd_als", "gevd_init", "noise_rank"]
