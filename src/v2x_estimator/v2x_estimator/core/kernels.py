"""Compiled kernels of the ML polish (numba), the numpy code of :mod:`.separable` their oracle.

The ML polish spends its time in many small array operations on a 2 x 4 x 288 model (the
atoms, the least-squares gains, the residual, the variable-projection normal equations, a few
damped Levenberg-Marquardt steps per iteration; docs/estimator.md, "Speed (issue 11): where the
time went, what changed"; the model itself: docs/conventions.md, "Channel-parameter estimation").
These kernels compute the same quantities with the same Levenberg-Marquardt loop (same
steps, damping and decisions) in compiled loops, so that the per-call overhead of numpy
disappears. Inside the polish the residual matrix is not formed: the cost is
||Y||^2 - 2 Re g^H r + g^H G g and the gradient comes from the projections of Y on the delay
atoms (:func:`_eval_proj`, :func:`_normal_equations_proj`), algebraically equal to the numpy
code's residual-based formulas. They agree with the numpy functions to rounding (tests:
1e-10 relative).

``AVAILABLE`` is False when numba cannot be imported or ``NUMBA_DISABLE_JIT`` is set: the
callers (:func:`.separable.evaluate`, :func:`.separable.polish`) then run the numpy code (the
kernels are never run as interpreted Python, which would be far slower than numpy). Compiled
code is cached on disk (``cache=True``: ``__pycache__`` beside this file, or
``NUMBA_CACHE_DIR``).

Conventions of the arguments: ``theta`` [P, n] (n = 3 on the UL: delay [s], u_x, u_z; n = 1 on
the DL), ``ymat`` [N_z N_x, S] complex, ``z_of_sp`` / ``x_of_sp`` the element indices of the
flattened spatial axis, ``df`` the subcarrier spacing [Hz], ``kd_x`` / ``kd_z`` [rad]; the
spatial factor of the DL is 1 (``n_spatial`` = 1).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

__all__ = ["AVAILABLE", "atoms", "evaluate", "normalise", "polish", "removal_rises", "warm_up"]

_ENV_DISABLED = os.environ.get("NUMBA_DISABLE_JIT", "0").strip() not in ("", "0")


def _not_compiled(*args: Any, **kwargs: Any) -> Any:
    """Stand-in for numba.njit where numba is absent or disabled: leaves the function as it is
    (it is then never called: AVAILABLE is False)."""

    def wrap(func: Any) -> Any:
        return func

    return wrap


njit: Any = _not_compiled
AVAILABLE = False
if not _ENV_DISABLED:
    try:
        import numba

        njit = numba.njit
        AVAILABLE = True
    except ImportError:  # numba absent: the numpy code of .separable runs instead
        pass

#: Block length of the delay atoms (as in .separable: exp(-j 2 pi df tau (B m + l)) =
#: exp(-j 2 pi df tau B m) exp(-j 2 pi df tau l)).
_BLOCK = 16
#: Relative Tikhonov floor of the gain normal matrix (as in .separable).
_GAIN_REG = 1e-15


@njit(cache=True)
def _cexp(x: float) -> complex:
    return complex(math.cos(x), math.sin(x))


@njit(cache=True, fastmath={"reassoc", "contract"})
def _atoms(theta, geo_i, geo_f, z_of_sp, x_of_sp):  # type: ignore[no-untyped-def]
    """Spatial atoms s0 [P, N_sp] and delay atoms d0 [P, S]."""
    p = theta.shape[0]
    n_sp, n_sc, ul = geo_i[0], geo_i[1], geo_i[2]
    df, kd_x, kd_z = geo_f[0], geo_f[1], geo_f[2]
    s0 = np.empty((p, n_sp), dtype=np.complex128)
    d0 = np.empty((p, n_sc), dtype=np.complex128)
    n_blocks = (n_sc + _BLOCK - 1) // _BLOCK
    low = np.empty(_BLOCK, dtype=np.complex128)
    for i in range(p):
        if ul == 1:
            for e in range(n_sp):
                s0[i, e] = _cexp(kd_z * theta[i, 2] * z_of_sp[e] + kd_x * theta[i, 1] * x_of_sp[e])
        else:
            s0[i, 0] = 1.0
        rate = (-2.0 * math.pi * df) * theta[i, 0]
        # low[l] = z^l by repeated products of z = exp(j rate) (16 steps: a few ulp), the
        # block heads exp(j rate 16 m) from their own exponentials
        step = _cexp(rate)
        low[0] = 1.0
        for ll in range(1, _BLOCK):
            low[ll] = low[ll - 1] * step
        for m in range(n_blocks):
            high = _cexp(rate * float(_BLOCK * m))
            base = _BLOCK * m
            for ll in range(_BLOCK):
                k = base + ll
                if k < n_sc:
                    d0[i, k] = high * low[ll]
    return s0, d0


@njit(cache=True)
def _cholesky_solve(a, b):  # type: ignore[no-untyped-def]
    """x = a^-1 b for Hermitian / symmetric positive definite a (upper Cholesky, as LAPACK
    ?posv); ok False when a is not numerically positive definite."""
    n = a.shape[0]
    u = np.zeros_like(a)
    for j in range(n):
        s = a[j, j].real
        for k in range(j):
            s -= (u[k, j].conjugate() * u[k, j]).real
        if not s > 0.0:
            return b.copy(), False
        ujj = math.sqrt(s)
        u[j, j] = ujj
        for i in range(j + 1, n):
            t = a[j, i]
            for k in range(j):
                t -= u[k, j].conjugate() * u[k, i]
            u[j, i] = t / ujj
    x = b.copy()
    m = x.shape[1]
    for c in range(m):  # u^H y = b, then u x = y
        for i in range(n):
            t = x[i, c]
            for k in range(i):
                t -= u[k, i].conjugate() * x[k, c]
            x[i, c] = t / u[i, i]
        for i in range(n - 1, -1, -1):
            t = x[i, c]
            for k in range(i + 1, n):
                t -= u[i, k] * x[k, c]
            x[i, c] = t / u[i, i]
    return x, True


@njit(cache=True)
def _lu_solve(a, b):  # type: ignore[no-untyped-def]
    """x = a^-1 b by Gaussian elimination with partial pivoting (numpy.linalg.solve's role);
    ok False when a is exactly singular."""
    n = a.shape[0]
    lu = a.copy()
    x = b.copy()
    for j in range(n):
        piv = j
        best = abs(lu[j, j])
        for i in range(j + 1, n):
            if abs(lu[i, j]) > best:
                best = abs(lu[i, j])
                piv = i
        if best == 0.0:
            return x, False
        if piv != j:
            for k in range(n):
                tmp = lu[j, k]
                lu[j, k] = lu[piv, k]
                lu[piv, k] = tmp
            for k in range(x.shape[1]):
                tmp = x[j, k]
                x[j, k] = x[piv, k]
                x[piv, k] = tmp
        for i in range(j + 1, n):
            f = lu[i, j] / lu[j, j]
            for k in range(j, n):
                lu[i, k] -= f * lu[j, k]
            for k in range(x.shape[1]):
                x[i, k] -= f * x[j, k]
    for c in range(x.shape[1]):
        for i in range(n - 1, -1, -1):
            t = x[i, c]
            for k in range(i + 1, n):
                t -= lu[i, k] * x[k, c]
            x[i, c] = t / lu[i, i]
    return x, True


_FM = {"reassoc", "contract"}


@njit(cache=True, fastmath=_FM)
def _split(z):  # type: ignore[no-untyped-def]
    """(real, imaginary) parts of a complex matrix as contiguous float arrays (the loops over
    subcarriers below then vectorise)."""
    re = np.empty(z.shape)
    im = np.empty(z.shape)
    for i in range(z.shape[0]):
        for k in range(z.shape[1]):
            re[i, k] = z[i, k].real
            im[i, k] = z[i, k].imag
    return re, im


@njit(cache=True, fastmath=_FM)
def _proj(ar, ai, br, bi):  # type: ignore[no-untyped-def]
    """out[e, i] = sum_k a[e, k] conj(b[i, k]) from split parts."""
    out = np.empty((ar.shape[0], br.shape[0]), dtype=np.complex128)
    n = ar.shape[1]
    for e in range(ar.shape[0]):
        for i in range(br.shape[0]):
            sr = 0.0
            si = 0.0
            for k in range(n):
                sr += ar[e, k] * br[i, k] + ai[e, k] * bi[i, k]
                si += ai[e, k] * br[i, k] - ar[e, k] * bi[i, k]
            out[e, i] = complex(sr, si)
    return out


@njit(cache=True, fastmath=_FM)
def _gram(br, bi):  # type: ignore[no-untyped-def]
    """g[i, j] = sum_k conj(b[i, k]) b[j, k] (Hermitian) from split parts."""
    m = br.shape[0]
    g = np.empty((m, m), dtype=np.complex128)
    n = br.shape[1]
    for i in range(m):
        for j in range(i, m):
            sr = 0.0
            si = 0.0
            for k in range(n):
                sr += br[i, k] * br[j, k] + bi[i, k] * bi[j, k]
                si += br[i, k] * bi[j, k] - bi[i, k] * br[j, k]
            g[i, j] = complex(sr, si)
            g[j, i] = complex(sr, -si)
    return g


@njit(cache=True)
def _gains(s0, yd, gd):  # type: ignore[no-untyped-def]
    """Least-squares gains from the projections yd = Y conj(D)^T [N_sp, P] and the delay Gram
    gd [P, P]: rhs_i = s_i^H yd[:, i], G_ij = (s_i^H s_j) gd_ij, (G + reg I) g = rhs (reg as
    .separable.solve_gains). Returns (gains, G without the regularisation, rhs)."""
    p = s0.shape[0]
    n_sp = s0.shape[1]
    gains = np.zeros(p, dtype=np.complex128)
    gram = np.empty((p, p), dtype=np.complex128)
    rhs = np.empty((p, 1), dtype=np.complex128)
    for i in range(p):
        acc = 0j
        for e in range(n_sp):
            acc += s0[i, e].conjugate() * yd[e, i]
        rhs[i, 0] = acc
        for j in range(p):
            gs = 0j
            for e in range(n_sp):
                gs += s0[i, e].conjugate() * s0[j, e]
            gram[i, j] = gs * gd[i, j]
    if p == 0:
        return gains, gram, rhs
    reg = gram.copy()
    tr = 0.0
    for i in range(p):
        tr += gram[i, i].real
    for i in range(p):
        reg[i, i] += _GAIN_REG * tr / p
    x, ok = _cholesky_solve(reg, rhs)
    if not ok:
        x, ok = _lu_solve(reg, rhs)
    for i in range(p):
        gains[i] = x[i, 0]
    return gains, gram, rhs


@njit(cache=True)
def _eval_split(yr, yi, theta, geo_i, geo_f, z_of_sp, x_of_sp):  # type: ignore[no-untyped-def]
    """(gains, residual re, im, ||Y - mu||^2 [W], s0, d0 re, im) at theta."""
    p = theta.shape[0]
    n_sp = yr.shape[0]
    s0, d0 = _atoms(theta, geo_i, geo_f, z_of_sp, x_of_sp)
    dr, di = _split(d0)
    gains = np.zeros(p, dtype=np.complex128)
    if p > 0:
        gains = _gains(s0, _proj(yr, yi, dr, di), _gram(dr, di))[0]
    rr, ri = _residual(yr, yi, s0, gains, dr, di)
    cost = 0.0
    for e in range(n_sp):
        for k in range(yr.shape[1]):
            cost += rr[e, k] * rr[e, k] + ri[e, k] * ri[e, k]
    return gains, rr, ri, cost, s0, dr, di


@njit(cache=True)
def _evaluate(ymat, theta, geo_i, geo_f, z_of_sp, x_of_sp):  # type: ignore[no-untyped-def]
    """(gains, residual, cost ||Y - mu||^2 [W, not divided by sigma^2], s0, d0) at theta."""
    yr, yi = _split(ymat)
    gains, rr, ri, cost, s0, dr, di = _eval_split(yr, yi, theta, geo_i, geo_f, z_of_sp, x_of_sp)
    return gains, rr + 1j * ri, cost, s0, dr + 1j * di


@njit(cache=True)
def _reduced_system(theta, gains, s0, gd, rd, geo_i, geo_f, z_of_sp, x_of_sp):  # type: ignore[no-untyped-def]
    """Schur complement and gradient from the delay Gram gd [2P, 2P] of [d; d'] and
    rd = R conj([d; d'])^T [N_sp, 2P] (the spatial side is small and formed here)."""
    p = theta.shape[0]
    n_sp, ul = geo_i[0], geo_i[2]
    kd_x, kd_z = geo_f[1], geo_f[2]
    n_t = 3 if ul == 1 else 1
    n_s = 3 * p if ul == 1 else p
    sv = np.empty((n_s, n_sp), dtype=np.complex128)
    for i in range(p):
        for e in range(n_sp):
            sv[i, e] = s0[i, e]
            if ul == 1:
                sv[p + i, e] = s0[i, e] * complex(0.0, kd_x * x_of_sp[e])
                sv[2 * p + i, e] = s0[i, e] * complex(0.0, kd_z * z_of_sp[e])
    gs = np.empty((n_s, n_s), dtype=np.complex128)
    for a in range(n_s):
        for b in range(n_s):
            acc = 0j
            for e in range(n_sp):
                acc += sv[a, e].conjugate() * sv[b, e]
            gs[a, b] = acc
    # column index (path, spatial row, delay row) of each theta column (.separable._column_index)
    m = n_t * p
    path_t = np.empty(m, dtype=np.int64)
    si = np.empty(m, dtype=np.int64)
    dcol = np.empty(m, dtype=np.int64)
    for i in range(p):
        if ul == 1:
            path_t[3 * i : 3 * i + 3] = i
            si[3 * i], si[3 * i + 1], si[3 * i + 2] = i, p + i, 2 * p + i
            dcol[3 * i], dcol[3 * i + 1], dcol[3 * i + 2] = p + i, i, i
        else:
            path_t[i], si[i], dcol[i] = i, i, p + i
    g_tt = np.empty((m, m), dtype=np.complex128)
    g_ta = np.empty((m, p), dtype=np.complex128)
    grad = np.empty(m)
    for a in range(m):
        wa = gains[path_t[a]]
        for b in range(m):
            g_tt[a, b] = (wa.conjugate() * gains[path_t[b]]) * gs[si[a], si[b]] * gd[dcol[a], dcol[b]]
        for b in range(p):
            g_ta[a, b] = wa.conjugate() * gs[si[a], b] * gd[dcol[a], b]
        acc = 0j
        for e in range(n_sp):
            acc += sv[si[a], e].conjugate() * rd[e, dcol[a]]
        grad[a] = (wa.conjugate() * acc).real
    g_aa = np.empty((p, p), dtype=np.complex128)
    tr = 0.0
    for a in range(p):
        for b in range(p):
            g_aa[a, b] = gs[a, b] * gd[a, b]
        tr += g_aa[a, a].real
    for a in range(p):
        g_aa[a, a] += _GAIN_REG * tr / p
    g_at = np.empty((p, m), dtype=np.complex128)
    for a in range(p):
        for b in range(m):
            g_at[a, b] = g_ta[b, a].conjugate()
    x, ok = _cholesky_solve(g_aa, g_at)
    if not ok:
        x, ok = _lu_solve(g_aa, g_at)
    schur = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            acc = 0j
            for c in range(p):
                acc += g_ta[a, c] * x[c, b]
            schur[a, b] = (g_tt[a, b] - acc).real
    out = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            out[a, b] = 0.5 * (schur[a, b] + schur[b, a])
    return out, grad


@njit(cache=True)
def _eval_proj(yr, yi, y_norm2, theta, geo_i, geo_f, z_of_sp, x_of_sp):  # type: ignore[no-untyped-def]
    """Like :func:`_eval_split` without forming the residual: (gains, ||Y - mu||^2 [W], s0,
    d0 re, im, yd = Y conj(D)^T [N_sp, P], gd = conj(D) D^T [P, P]). The cost is
    ||Y||^2 - 2 Re(g^H rhs) + g^H G g (exact for any g), which loses about
    eps ||Y||^2 / cost of relative accuracy: when the cost is below 1e-6 ||Y||^2 (a
    near noise-free fit) it is recomputed from the explicit residual."""
    p = theta.shape[0]
    s0, d0 = _atoms(theta, geo_i, geo_f, z_of_sp, x_of_sp)
    dr, di = _split(d0)
    yd = _proj(yr, yi, dr, di)
    gd = _gram(dr, di)
    gains, gram, rhs = _gains(s0, yd, gd)
    if p == 0:
        return gains, y_norm2, s0, dr, di, yd, gd
    lin = 0.0
    quad = 0.0
    for i in range(p):
        lin += (gains[i].conjugate() * rhs[i, 0]).real
        acc = 0j
        for j in range(p):
            acc += gram[i, j] * gains[j]
        quad += (gains[i].conjugate() * acc).real
    cost = y_norm2 - 2.0 * lin + quad
    if not cost > 1e-6 * y_norm2:
        rr, ri = _residual(yr, yi, s0, gains, dr, di)
        cost = 0.0
        for e in range(yr.shape[0]):
            for k in range(yr.shape[1]):
                cost += rr[e, k] * rr[e, k] + ri[e, k] * ri[e, k]
    return gains, cost, s0, dr, di, yd, gd


@njit(cache=True, fastmath=_FM)
def _residual(yr, yi, s0, gains, dr, di):  # type: ignore[no-untyped-def]
    """R = Y - sum_i rho_i s_i d_i^T, split."""
    rr = yr.copy()
    ri = yi.copy()
    for e in range(yr.shape[0]):
        for i in range(s0.shape[0]):
            c = s0[i, e] * gains[i]
            cr, ci = c.real, c.imag
            for k in range(yr.shape[1]):
                rr[e, k] -= cr * dr[i, k] - ci * di[i, k]
                ri[e, k] -= cr * di[i, k] + ci * dr[i, k]
    return rr, ri


@njit(cache=True)
def _normal_equations_proj(theta, gains, yr, yi, s0, dr, di, yd, gdd, geo_i, geo_f, z_of_sp, x_of_sp):  # type: ignore[no-untyped-def]
    """The reduced normal matrix and gradient of .separable.normal_equations, from projections
    instead of the residual: with
    c_ie = s_ie rho_i, R conj(d_b)^T = Y conj(d_b)^T - sum_i c_i (d_i . conj(d_b)) and the same
    for the derivative rows d'_b, so that only Y conj(D')^T [N_sp, P] costs a pass over the
    subcarriers (the residual and its product with all 2P delay rows are not formed)."""
    p = theta.shape[0]
    n_sp, n_sc = yr.shape[0], yr.shape[1]
    df = geo_f[0]
    dpr = np.empty((p, n_sc))
    dpi = np.empty((p, n_sc))
    for i in range(p):
        for k in range(n_sc):
            w = -2.0 * math.pi * df * float(k)
            dpr[i, k] = -w * di[i, k]
            dpi[i, k] = w * dr[i, k]
    ydp = _proj(yr, yi, dpr, dpi)  # Y conj(D')^T
    cross = _proj(dr, di, dpr, dpi)  # [a, b] = d_a . conj(d'_b)
    gpp = _gram(dpr, dpi)  # [a, b] = conj(d'_a) . d'_b
    gd = np.empty((2 * p, 2 * p), dtype=np.complex128)
    for a in range(p):
        for b in range(p):
            gd[a, b] = gdd[a, b]
            gd[a, p + b] = cross[a, b].conjugate()
            gd[p + b, a] = cross[a, b]
            gd[p + a, p + b] = gpp[a, b]
    rd = np.empty((n_sp, 2 * p), dtype=np.complex128)
    for e in range(n_sp):
        for b in range(p):
            acc0 = yd[e, b]
            acc1 = ydp[e, b]
            for i in range(p):
                c = s0[i, e] * gains[i]
                acc0 -= c * gd[b, i]
                acc1 -= c * gd[p + b, i]
            rd[e, b] = acc0
            rd[e, p + b] = acc1
    return _reduced_system(theta, gains, s0, gd, rd, geo_i, geo_f, z_of_sp, x_of_sp)


@njit(cache=True)
def _solve_real(a, g):  # type: ignore[no-untyped-def]
    """Cholesky, else the general solver (as .separable.polish); ok False when singular."""
    b = np.empty((g.shape[0], 1))
    for i in range(g.shape[0]):
        b[i, 0] = g[i]
    x, ok = _cholesky_solve(a, b)
    return x[:, 0].copy(), ok


@njit(cache=True)
def _normalise(theta, geo_i, geo_f):  # type: ignore[no-untyped-def]
    """.separable.normalise_theta."""
    out = theta.copy()
    period = 1.0 / geo_f[0]
    for i in range(out.shape[0]):
        out[i, 0] = (out[i, 0] + 0.5 * period) % period - 0.5 * period
        if geo_i[2] == 1:
            for col, kd in ((1, geo_f[1]), (2, geo_f[2])):
                out[i, col] = ((out[i, col] * kd + math.pi) % (2.0 * math.pi) - math.pi) / kd
    return out


@njit(cache=True)
def _polish(  # type: ignore[no-untyped-def]
    ymat, theta0, geo_i, geo_f, z_of_sp, x_of_sp, s2, max_iterations, tolerance, abort_above, stall, stall_steps
):
    """.separable.polish (abort_above / stall: NaN = None)."""
    theta = theta0.copy()
    n_entries = ymat.shape[0] * ymat.shape[1]
    yr, yi = _split(ymat)
    y_norm2 = 0.0
    for e in range(yr.shape[0]):
        for k in range(yr.shape[1]):
            y_norm2 += yr[e, k] * yr[e, k] + yi[e, k] * yi[e, k]
    gains, cost_w, s0, dr, di, yd, gd = _eval_proj(yr, yi, y_norm2, theta, geo_i, geo_f, z_of_sp, x_of_sp)
    cost = cost_w / s2
    p = theta.shape[0]
    if p == 0:
        return theta, gains, cost, ymat.copy(), 0, True
    lam = 1e-5
    n_iter = 0
    converged = False
    recent = np.zeros(max_iterations + 1)
    n_recent = 0
    for it in range(1, max_iterations + 1):
        n_iter = it
        schur, grad = _normal_equations_proj(theta, gains, yr, yi, s0, dr, di, yd, gd, geo_i, geo_f, z_of_sp, x_of_sp)
        m = schur.shape[0]
        dmax = -np.inf
        for i in range(m):
            dmax = max(dmax, schur[i, i])
        floor = 1e-14 * max(dmax, 1e-300)
        scale = np.empty(m)
        for i in range(m):
            scale[i] = math.sqrt(max(schur[i, i], floor))
        sn = np.empty((m, m))
        gn = np.empty(m)
        for i in range(m):
            gn[i] = grad[i] / scale[i]
            for j in range(m):
                sn[i, j] = schur[i, j] / (scale[i] * scale[j])
        reg = sn.copy()
        for i in range(m):
            reg[i, i] += 1e-12
        z0, ok = _solve_real(reg, gn)
        if not ok:
            b = np.empty((m, 1))
            b[:, 0] = gn
            xz, ok = _lu_solve(reg, b)
            z0 = xz[:, 0].copy()
        pred0 = np.inf
        if ok:
            acc = 0.0
            for i in range(m):
                t = 2.0 * gn[i]
                for j in range(m):
                    t -= sn[i, j] * z0[j]
                acc += z0[i] * t
            pred0 = abs(acc) / s2
        if pred0 < tolerance * min(1.0, cost / n_entries):
            converged = True
            break
        if not math.isnan(abort_above) and cost - (3.0 if it >= 3 else 5.0) * pred0 > abort_above:
            break
        accepted = False
        damped = sn.copy()
        for _ in range(12):
            for i in range(m):
                damped[i, i] = sn[i, i] + lam
            z, ok = _solve_real(damped, gn)
            if not ok:
                lam *= 10.0
                continue
            cand = theta.copy()
            for i in range(p):
                for c in range(theta.shape[1]):
                    j = i * theta.shape[1] + c
                    cand[i, c] = theta[i, c] + z[j] / scale[j]
            c_gains, c_cost_w, c_s0, c_dr, c_di, c_yd, c_gd = _eval_proj(
                yr, yi, y_norm2, cand, geo_i, geo_f, z_of_sp, x_of_sp
            )
            c_cost = c_cost_w / s2
            if c_cost <= cost:
                recent[n_recent] = cost - c_cost
                n_recent += 1
                theta, gains, cost, s0, dr, di, yd, gd = cand, c_gains, c_cost, c_s0, c_dr, c_di, c_yd, c_gd
                lam = max(lam / 3.0, 1e-9)
                accepted = True
                break
            lam *= 4.0
        if accepted and not math.isnan(stall) and n_recent >= stall_steps:
            tot = 0.0
            for i in range(n_recent - stall_steps, n_recent):
                tot += recent[i]
            if tot < stall * min(1.0, cost / n_entries):
                converged = True
                break
        if not accepted:
            converged = pred0 < 1.0
            break
    # the reported cost and residual from the explicit residual (as the numpy polish)
    rr, ri = _residual(yr, yi, s0, gains, dr, di)
    cost_w = 0.0
    for e in range(yr.shape[0]):
        for k in range(yr.shape[1]):
            cost_w += rr[e, k] * rr[e, k] + ri[e, k] * ri[e, k]
    return _normalise(theta, geo_i, geo_f), gains, cost_w / s2, rr + 1j * ri, n_iter, converged


@njit(cache=True)
def _removal_rises(theta, gains, geo_i, geo_f, z_of_sp, x_of_sp):  # type: ignore[no-untyped-def]
    """.glrt.removal_rises times sigma^2: |rho_i|^2 / [G^-1]_ii, G the gain normal matrix (no
    regularisation); zeros when G is singular."""
    p = theta.shape[0]
    s0, d0 = _atoms(theta, geo_i, geo_f, z_of_sp, x_of_sp)
    dr, di = _split(d0)
    gd = _gram(dr, di)
    gram = np.empty((p, p), dtype=np.complex128)
    for i in range(p):
        for j in range(p):
            gs = 0j
            for e in range(s0.shape[1]):
                gs += s0[i, e].conjugate() * s0[j, e]
            gram[i, j] = gs * gd[i, j]
    eye = np.zeros((p, p), dtype=np.complex128)
    for i in range(p):
        eye[i, i] = 1.0
    inv, ok = _cholesky_solve(gram, eye)
    if not ok:
        inv, ok = _lu_solve(gram, eye)
    out = np.zeros(p)
    if not ok:
        return out
    for i in range(p):
        d = inv[i, i].real
        if d > 0.0:
            r = (gains[i].real ** 2 + gains[i].imag ** 2) / d
            if math.isfinite(r):
                out[i] = r
    return out


_WARM = False


def warm_up() -> float:
    """Load (or, the first time on a machine, compile) every kernel now, once per process, so
    that the first observation does not pay for it; returns the seconds it took (0 when
    already done or when numba is not used). ``ChannelEstimator`` calls it at construction."""
    global _WARM
    if _WARM or not AVAILABLE:
        return 0.0
    import time

    t0 = time.perf_counter()
    for ul in (1, 0):
        n_sp = 8 if ul else 1
        geo_i = np.array([n_sp, 32, ul], dtype=np.int64)
        geo_f = np.array([60e3, math.pi, math.pi])
        z = np.zeros(n_sp)
        theta = np.array([[1e-7, 0.1, -0.1]]) if ul else np.array([[1e-7]])
        ymat = np.ones((n_sp, 32), dtype=np.complex128)
        _evaluate(ymat, theta, geo_i, geo_f, z, z)
        _polish(ymat, theta, geo_i, geo_f, z, z, 1.0, 2, 1e-3, math.nan, math.nan, 3)
        _removal_rises(theta, np.ones(1, dtype=np.complex128), geo_i, geo_f, z, z)
        _normalise(theta, geo_i, geo_f)
    _WARM = True
    return time.perf_counter() - t0


def _arg(x: Any, dtype: Any) -> np.ndarray:
    """A C-contiguous, writeable array of ``dtype`` (copied only if needed): one compiled
    signature per kernel (numba types a read-only array, e.g. a frozen PathSet field,
    differently and would compile the kernel again for it)."""
    return np.require(x, dtype=dtype, requirements=["C", "W"])


def geometry_arrays(geom: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(geo_i, geo_f, z_of_sp, x_of_sp) of a :class:`.separable.Geometry` for the kernels."""
    ul = 1 if geom.n_theta == 3 else 0
    geo_i = np.array([geom.n_spatial, geom.n_subcarriers, ul], dtype=np.int64)
    geo_f = np.array([geom.subcarrier_spacing_hz, geom.kd_x, geom.kd_z], dtype=np.float64)
    return geo_i, geo_f, _arg(geom.z_of_sp, np.float64), _arg(geom.x_of_sp, np.float64)


def evaluate(ymat: np.ndarray, theta: np.ndarray, geom_arrays: tuple[Any, ...]) -> tuple[Any, ...]:
    """Compiled :func:`.separable.evaluate` core: (gains, residual, ||Y - mu||^2 [W], s0, d0)."""
    return _evaluate(_arg(ymat, np.complex128), _arg(theta, np.float64), *geom_arrays)


def atoms(theta: np.ndarray, geom_arrays: tuple[Any, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Compiled atoms (s0 [P, N_sp], d0 [P, S]) of theta."""
    return _atoms(_arg(theta, np.float64), *geom_arrays)


def normalise(theta: np.ndarray, geo_i: np.ndarray, geo_f: np.ndarray) -> np.ndarray:
    """Compiled :func:`.separable.normalise_theta`."""
    return _normalise(_arg(theta, np.float64), geo_i, geo_f)


def removal_rises(theta: np.ndarray, gains: np.ndarray, geom_arrays: tuple[Any, ...]) -> np.ndarray:
    """Compiled :func:`.glrt.removal_rises` core (not divided by sigma^2)."""
    return _removal_rises(_arg(theta, np.float64), _arg(gains, np.complex128), *geom_arrays)


def polish(
    ymat: np.ndarray,
    theta0: np.ndarray,
    geom_arrays: tuple[Any, ...],
    noise_variance_w: float,
    max_iterations: int,
    tolerance: float,
    abort_above: float | None,
    stall_tolerance: float | None,
    stall_steps: int,
) -> tuple[Any, ...]:
    """Compiled :func:`.separable.polish` core: (theta, gains, cost, residual, n_iterations, converged)."""
    return _polish(
        _arg(ymat, np.complex128),
        _arg(theta0, np.float64),
        *geom_arrays,
        float(noise_variance_w),
        int(max_iterations),
        float(tolerance),
        math.nan if abort_above is None else float(abort_above),
        math.nan if stall_tolerance is None else float(stall_tolerance),
        int(stall_steps),
    )
