"""Separable (Kronecker) evaluation of the observation model.

Y = sum_i rho_i a_z(el_i) o a_x(az_i, el_i) o d(tau_i) + noise (docs/conventions.md,
"Propagation and signals"; o the outer product).

A path's unit-gain response is b_i = s_i kron d_i, with the spatial factor
s_i = a_z(el_i) kron a_x(az_i, el_i) [N_z N_x] (flattened in the [Z, X] C order of
``v2x_msgs_py.core.model``, n_x fastest) and the frequency factor d_i = d(tau_i) [S].

The array sees a direction only through its direction cosines u_x = cos(el) sin(az) and
u_z = sin(el) ([s]_{z,x} = exp(j (kd_z u_z z + kd_x u_x x))), so the estimator works with
``theta`` = (delay, u_x, u_z): the phases are linear in them and nothing degenerates at
endfire, where the lane of the default scene lies (az near +-87 deg, d u_x / d az ~ 0.05).
Azimuth and elevation are mapped in and out at the edges (:func:`from_azel`, :func:`to_azel`).

Every Jacobian column is again a single Kronecker product (d/dtau: s kron d', d/du_x:
s_ux kron d, d/du_z: s_uz kron d), so the Gram matrix J^H J of the whole Jacobian is the
Hadamard product of a small spatial Gram (3P x 3P, vectors of length N_z N_x) and a small delay
Gram (2P x 2P, vectors of length S), and J^H r is read off the [3P, 2P] matrix
conj(S) R conj(D)^T. The 2304 x 5P Jacobian is never formed. The Fisher information of the same
model is the shared ``v2x_msgs_py.core.model.fisher_information``; the tests check the reduced
normal matrix of :func:`normal_equations` against its Schur complement.

Parameters: ``theta`` [P, n] real, n = 3 on the UL (delay [s], u_x [1], u_z [1]) and n = 1 on
the DL (delay [s]); complex gains [P] in sqrt(W). Observations are handled as the
matrix ``ymat`` [N_z N_x, S] (= data.reshape(N_z N_x, S)).

The ML polish is variable projection (gains eliminated by least squares, Kaufman's
approximation of the projected Jacobian, i.e. the Schur complement of the full normal matrix)
with a Levenberg-Marquardt step on the delays and angles.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.linalg import lapack
from v2x_msgs_py.types import Link, SystemConfig

from . import kernels

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]
IntArray = npt.NDArray[np.intp]

#: Relative Tikhonov floor of the gain normal matrix (keeps coincident paths solvable).
_GAIN_REGULARISATION = 1e-15


def _solve_pd(a: npt.NDArray[Any], b: npt.NDArray[Any], *, complex_: bool = True) -> npt.NDArray[Any] | None:
    """x = a^-1 b for a Hermitian (``complex_``) or real symmetric positive definite ``a`` by
    Cholesky (LAPACK zposv / dposv, upper triangle); None when ``a`` is not numerically
    positive definite. The systems here are tiny (at most 3 max_paths unknowns), so
    numpy.linalg.solve's per-call overhead would dominate."""
    _, x, info = (lapack.zposv if complex_ else lapack.dposv)(a, b)
    return None if info != 0 else np.asarray(x)


@dataclass(frozen=True)
class Geometry:
    """Constants of one link's model: sizes, subcarrier index, wavenumber x spacing."""

    link: Link
    n_z: int
    n_x: int
    n_subcarriers: int
    subcarrier_spacing_hz: float
    kd_x: float  # 2 pi d_x / lambda [rad]
    kd_z: float  # 2 pi d_z / lambda [rad]
    k: FloatArray  # subcarrier index [S]
    z_of_sp: FloatArray  # n_z of the flattened spatial index [N_z N_x]
    x_of_sp: FloatArray  # n_x of the flattened spatial index [N_z N_x]

    @classmethod
    def from_config(cls, cfg: SystemConfig, link: Link) -> Geometry:
        link = Link(link)
        n_z, n_x = (cfg.n_z, cfg.n_x) if link is Link.UL else (1, 1)
        zz, xx = np.meshgrid(np.arange(n_z, dtype=np.float64), np.arange(n_x, dtype=np.float64), indexing="ij")
        return cls(
            link=link,
            n_z=n_z,
            n_x=n_x,
            n_subcarriers=cfg.n_subcarriers,
            subcarrier_spacing_hz=cfg.subcarrier_spacing_hz,
            kd_x=2 * math.pi * cfg.d_x_m / cfg.wavelength_m,
            kd_z=2 * math.pi * cfg.d_z_m / cfg.wavelength_m,
            k=np.arange(cfg.n_subcarriers, dtype=np.float64),
            z_of_sp=zz.reshape(-1),
            x_of_sp=xx.reshape(-1),
        )

    @property
    def n_theta(self) -> int:
        """Nonlinear parameters per path (3 on the UL, 1 on the DL)."""
        return 3 if self.link is Link.UL else 1

    @property
    def n_spatial(self) -> int:
        return self.n_z * self.n_x

    @property
    def delay_period_s(self) -> float:
        """1 / df: delays are identifiable modulo this period [s]."""
        return 1.0 / self.subcarrier_spacing_hz


def from_azel(delay_s: FloatArray, azimuth_rad: FloatArray, elevation_rad: FloatArray, geom: Geometry) -> FloatArray:
    """theta [P, n] from delays and angles (UL: (tau, cos el sin az, sin el); DL: (tau,))."""
    tau = np.asarray(delay_s, dtype=np.float64)
    if geom.link is Link.DL:
        return tau[:, None].copy()
    az = np.asarray(azimuth_rad, dtype=np.float64)
    el = np.asarray(elevation_rad, dtype=np.float64)
    return np.stack([tau, np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def to_azel(theta: FloatArray, geom: Geometry) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(delay [s], azimuth [rad], elevation [rad]) of theta; DL angles 0.0. Directions outside
    the visible region (u_x^2 + u_z^2 > 1, reachable by noise near endfire) are put on its
    edge (az = +-90 deg); az is in [-pi/2, pi/2] (front half-space, docs/conventions.md, "Frames and geometry")."""
    tau = theta[:, 0].copy()
    if geom.link is Link.DL:
        return tau, np.zeros_like(tau), np.zeros_like(tau)
    el = np.arcsin(np.clip(theta[:, 2], -1.0, 1.0))
    ce = np.cos(el)
    ratio = np.divide(theta[:, 1], ce, out=np.zeros_like(ce), where=ce > 1e-12)
    return tau, np.arcsin(np.clip(ratio, -1.0, 1.0)), el


def _spatial_atoms(theta: FloatArray, geom: Geometry) -> ComplexArray:
    """s [P, N_z N_x] alone (DL: 1)."""
    if geom.link is Link.DL:
        return np.ones((theta.shape[0], 1), dtype=np.complex128)
    phase = (geom.kd_z * theta[:, 2])[:, None] * geom.z_of_sp + (geom.kd_x * theta[:, 1])[:, None] * geom.x_of_sp
    return np.asarray(np.exp(1j * phase), dtype=np.complex128)


def atoms(theta: FloatArray, geom: Geometry) -> tuple[ComplexArray, ComplexArray]:
    """(s [P, N_z N_x], d [P, S]): the spatial and delay atoms of theta (compiled when numba is
    available, as in :func:`evaluate`)."""
    if kernels.AVAILABLE:
        geo = kernel_geometry(geom)
        return kernels.atoms(theta, geo)
    return _spatial_atoms(theta, geom), _delay_atoms(theta[:, 0], geom)


def spatial_factors(theta: FloatArray, geom: Geometry) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
    """s, ds/du_x, ds/du_z [P, N_z N_x]: s = a_z kron a_x, [a_x]_n = exp(j kd_x n u_x),
    [a_z]_n = exp(j kd_z n u_z) (DL: s = 1, derivatives 0)."""
    s0 = _spatial_atoms(theta, geom)
    if geom.link is Link.DL:
        zeros = np.zeros_like(s0)
        return s0, zeros, zeros.copy()
    return s0, s0 * (1j * geom.kd_x * geom.x_of_sp)[None, :], s0 * (1j * geom.kd_z * geom.z_of_sp)[None, :]


#: Block length of the delay atoms: exp(-j 2 pi df tau k) with k = B m + l is built as the
#: product of exp(-j 2 pi df tau B m) and exp(-j 2 pi df tau l) (two short exponentials
#: instead of one per subcarrier; the product is exact to a few ulp).
_DELAY_BLOCK = 16
_DELAY_GRIDS: dict[int, tuple[FloatArray, FloatArray]] = {}


def _delay_atoms(delay_s: FloatArray, geom: Geometry) -> ComplexArray:
    """d(tau) [P, S], [d]_k = exp(-j 2 pi k df tau), k = 0..S-1."""
    n_sc = geom.n_subcarriers
    grids = _DELAY_GRIDS.get(n_sc)
    if grids is None:
        n_blocks = -(-n_sc // _DELAY_BLOCK)
        grids = (np.arange(_DELAY_BLOCK, dtype=np.float64), _DELAY_BLOCK * np.arange(n_blocks, dtype=np.float64))
        _DELAY_GRIDS[n_sc] = grids
    tau = np.asarray(delay_s, dtype=np.float64)
    rate = (-2.0 * math.pi * geom.subcarrier_spacing_hz) * tau
    low = np.exp(1j * (rate[:, None] * grids[0]))
    high = np.exp(1j * (rate[:, None] * grids[1]))
    full = (high[:, :, None] * low[:, None, :]).reshape(tau.shape[0], high.shape[1] * _DELAY_BLOCK)
    return np.asarray(full[:, :n_sc] if full.shape[1] != n_sc else full, dtype=np.complex128)


def delay_factors(delay_s: FloatArray, geom: Geometry) -> tuple[ComplexArray, ComplexArray]:
    """d(tau) and dd/dtau [P, S], [d]_k = exp(-j 2 pi k df tau), [dd/dtau]_k = -j 2 pi k df [d]_k."""
    w = (-2j * math.pi * geom.subcarrier_spacing_hz) * geom.k
    d0 = _delay_atoms(delay_s, geom)
    return d0, d0 * w[None, :]


def synthesize(theta: FloatArray, gains: ComplexArray, geom: Geometry) -> ComplexArray:
    """mu [N_z N_x, S] = sum_i rho_i s_i d_i^T."""
    s0 = _spatial_atoms(theta, geom)
    d0 = _delay_atoms(theta[:, 0], geom)
    return np.asarray((s0.T * gains[None, :]) @ d0, dtype=np.complex128)


def solve_gains(ymat: ComplexArray, s0: ComplexArray, d0: ComplexArray) -> ComplexArray:
    """Least-squares gains rho = A^+ y with A = [s_i kron d_i] (paper: rho = A^dagger y)."""
    p = s0.shape[0]
    if p == 0:
        return np.zeros(0, dtype=np.complex128)
    d0c = d0.conj()
    s0c = s0.conj()
    rhs = ((s0c @ ymat) * d0c).sum(axis=1)
    gram = (s0c @ s0.T) * (d0c @ d0.T)
    gram.flat[:: p + 1] += _GAIN_REGULARISATION * float(gram.diagonal().real.sum()) / p
    x = _solve_pd(gram, rhs)
    return np.asarray(np.linalg.solve(gram, rhs) if x is None else x, dtype=np.complex128)


@dataclass(frozen=True)
class Evaluation:
    """Model state at one theta: LS gains, residual matrix and cost ||Y - mu||^2 / sigma^2."""

    theta: FloatArray
    gains: ComplexArray
    residual: ComplexArray
    cost: float
    s0: ComplexArray
    d0: ComplexArray


_KERNEL_GEOMETRY: dict[tuple[Any, ...], tuple[Any, ...]] = {}


def kernel_geometry(geom: Geometry) -> tuple[Any, ...]:
    """The geometry's constants as the compiled kernels take them (``core.kernels``), cached."""
    key = (geom.link, geom.n_z, geom.n_x, geom.n_subcarriers, geom.subcarrier_spacing_hz, geom.kd_x, geom.kd_z)
    got = _KERNEL_GEOMETRY.get(key)
    if got is None:
        got = kernels.geometry_arrays(geom)
        _KERNEL_GEOMETRY[key] = got
    return got


def evaluate(ymat: ComplexArray, theta: FloatArray, geom: Geometry, noise_variance_w: float) -> Evaluation:
    """Gains by least squares at ``theta`` and the normalised residual cost (compiled kernel
    when numba is available, else :func:`evaluate_numpy`, its oracle)."""
    if kernels.AVAILABLE:
        theta = np.asarray(theta, dtype=np.float64)
        gains, resid, cost_w, s0, d0 = kernels.evaluate(ymat, theta, kernel_geometry(geom))
        return Evaluation(theta, gains, resid, float(cost_w) / noise_variance_w, s0, d0)
    return evaluate_numpy(ymat, theta, geom, noise_variance_w)


def evaluate_numpy(ymat: ComplexArray, theta: FloatArray, geom: Geometry, noise_variance_w: float) -> Evaluation:
    """:func:`evaluate` in numpy (the oracle of the compiled kernel)."""
    s0 = _spatial_atoms(theta, geom)
    d0 = _delay_atoms(theta[:, 0], geom)
    gains = solve_gains(ymat, s0, d0)
    resid = ymat - (s0.T * gains) @ d0 if theta.shape[0] else ymat.copy()
    cost = float(np.vdot(resid, resid).real) / noise_variance_w
    return Evaluation(theta, gains, resid, cost, s0, d0)


def _column_index(p: int, geom: Geometry) -> tuple[IntArray, IntArray, IntArray, IntArray, IntArray]:
    """(path, spatial index, delay index) of the theta columns, and of the atom columns.

    Spatial vectors are stacked [s (P), s_az (P), s_el (P)], delay vectors [d (P), d' (P)].
    """
    paths = np.arange(p)
    if geom.link is Link.UL:
        path_t = np.repeat(paths, 3)
        si = np.stack([paths, p + paths, 2 * p + paths], axis=1).reshape(-1)
        di = np.stack([p + paths, paths, paths], axis=1).reshape(-1)
    else:
        path_t = paths
        si = paths.copy()
        di = p + paths
    return path_t, si, di, paths, paths


@dataclass(frozen=True)
class _Gather:
    path_t: IntArray
    si_t: IntArray
    di_t: IntArray
    tt_s: tuple[IntArray, ...]
    tt_d: tuple[IntArray, ...]
    ta_s: tuple[IntArray, ...]
    ta_d: tuple[IntArray, ...]


_GATHER: dict[tuple[Link, int], _Gather] = {}


def _gather(p: int, geom: Geometry) -> _Gather:
    key = (geom.link, p)
    got = _GATHER.get(key)
    if got is None:
        path_t, si, di, sa, da = _column_index(p, geom)
        got = _Gather(path_t, si, di, np.ix_(si, si), np.ix_(di, di), np.ix_(si, sa), np.ix_(di, da))
        _GATHER[key] = got
    return got


_Weights = tuple[ComplexArray, ComplexArray, ComplexArray]
_DERIVATIVE_WEIGHTS: dict[tuple[float, int, float, float, int, int], _Weights] = {}


def _derivative_weights(geom: Geometry) -> _Weights:
    """-j 2 pi df k [S], j kd_x n_x and j kd_z n_z [N_z N_x] (d/dtau, d/du_x, d/du_z of the atoms)."""
    key = (geom.subcarrier_spacing_hz, geom.n_subcarriers, geom.kd_x, geom.kd_z, geom.n_z, geom.n_x)
    got = _DERIVATIVE_WEIGHTS.get(key)
    if got is not None:
        return got
    w_tau = np.asarray((-2j * math.pi * geom.subcarrier_spacing_hz) * geom.k, dtype=np.complex128)
    w_ux = np.asarray((1j * geom.kd_x) * geom.x_of_sp, dtype=np.complex128)
    w_uz = np.asarray((1j * geom.kd_z) * geom.z_of_sp, dtype=np.complex128)
    _DERIVATIVE_WEIGHTS[key] = (w_tau, w_ux, w_uz)
    return w_tau, w_ux, w_uz


def _derivative_factors(
    theta: FloatArray, s0: ComplexArray, d0: ComplexArray, geom: Geometry
) -> tuple[ComplexArray, ComplexArray]:
    """Stacked spatial [s; s_ux; s_uz] and delay [d; d'] factors from s = s0, d = d0."""
    w_tau, w_ux, w_uz = _derivative_weights(geom)
    p = d0.shape[0]
    dv = np.empty((2 * p, d0.shape[1]), dtype=np.complex128)
    dv[:p] = d0
    np.multiply(d0, w_tau, out=dv[p:])
    if geom.link is Link.DL:
        return s0, dv
    sv = np.empty((3 * p, s0.shape[1]), dtype=np.complex128)
    sv[:p] = s0
    np.multiply(s0, w_ux, out=sv[p : 2 * p])
    np.multiply(s0, w_uz, out=sv[2 * p :])
    return sv, dv


def normal_equations(ev: Evaluation, geom: Geometry) -> tuple[FloatArray, FloatArray]:
    """Reduced normal matrix and gradient of the variable-projection problem.

    S = Re{G_tt - G_ta G_aa^-1 G_at} (Schur complement of the gains in Re{J^H J}) and
    g = Re{J_theta^H r} at the least-squares gains, in |.|^2 units (2 S / sigma^2 is the
    Fisher information of the delays and angles with the gains as nuisance: the Schur
    complement of Xi = 2 / sigma^2 Re{(d mu / d xi)^H (d mu / d xi)}).
    """
    p = ev.theta.shape[0]
    sv, dv = _derivative_factors(ev.theta, ev.s0, ev.d0, geom)
    svc, dvc = sv.conj(), dv.conj()
    gs = svc @ sv.T
    gd = dvc @ dv.T
    ix = _gather(p, geom)
    w = ev.gains[ix.path_t]
    wc = w.conj()
    g_tt = (wc[:, None] * w[None, :]) * gs[ix.tt_s] * gd[ix.tt_d]
    g_ta = wc[:, None] * gs[ix.ta_s] * gd[ix.ta_d]
    g_aa = gs[:p, :p] * gd[:p, :p]
    g_aa.flat[:: p + 1] += _GAIN_REGULARISATION * float(g_aa.diagonal().real.sum()) / p
    tmat = svc @ (ev.residual @ dvc.T)
    grad = np.real(wc * tmat[ix.si_t, ix.di_t])
    g_at = g_ta.conj().T
    x = _solve_pd(g_aa, g_at)
    schur = np.real(g_tt - g_ta @ (np.linalg.solve(g_aa, g_at) if x is None else x))
    return 0.5 * (schur + schur.T), grad


def normalise_theta(theta: FloatArray, geom: Geometry) -> FloatArray:
    """Canonical representative of each path's parameters (same model): delays modulo 1/df
    into [-1/(2 df), 1/(2 df)); direction cosines modulo their grating period 2 pi / kd
    (into [-pi, pi) / kd, i.e. [-1, 1) at lambda/2 spacing). Compiled when numba is
    available (``core.kernels``), else :func:`normalise_theta_numpy`."""
    if kernels.AVAILABLE:
        geo_i, geo_f, _, _ = kernel_geometry(geom)
        return np.asarray(kernels.normalise(theta, geo_i, geo_f))
    return normalise_theta_numpy(theta, geom)


def normalise_theta_numpy(theta: FloatArray, geom: Geometry) -> FloatArray:
    """:func:`normalise_theta` in numpy (the oracle of the compiled kernel)."""
    out = np.array(theta, dtype=np.float64, copy=True)
    period = geom.delay_period_s
    out[:, 0] = (out[:, 0] + 0.5 * period) % period - 0.5 * period
    if geom.link is Link.UL and out.shape[0]:
        for col, kd in ((1, geom.kd_x), (2, geom.kd_z)):
            out[:, col] = ((out[:, col] * kd + math.pi) % (2 * math.pi) - math.pi) / kd
    return out


@dataclass(frozen=True)
class Fit:
    """Result of :func:`polish`: parameters, LS gains, final cost [sigma^2 units], counts."""

    theta: FloatArray
    gains: ComplexArray
    cost: float
    n_iterations: int
    converged: bool
    residual: ComplexArray


def polish(
    ymat: ComplexArray,
    theta0: FloatArray,
    geom: Geometry,
    noise_variance_w: float,
    *,
    max_iterations: int,
    tolerance: float,
    abort_above: float | None = None,
    start: Evaluation | None = None,
    stall_tolerance: float | None = None,
    stall_steps: int = 3,
) -> Fit:
    """Joint ML polish of all paths (variable projection + Levenberg-Marquardt).

    Minimises ||Y - sum_i rho_i b(theta_i)||^2 over theta with the gains at their least-squares
    value. Converged when the decrease predicted by the undamped Gauss-Newton model falls below
    ``tolerance`` (in units of sigma^2; scaled down by cost / N when the residual is below the
    noise level, so that noise-free data are fitted to rounding).

    ``start``: the evaluation at ``theta0`` when the caller already has it (same result).

    ``stall_tolerance``: also converged when the last ``stall_steps`` accepted steps together
    lowered the cost by less than this [sigma^2] (same cost / N scaling). Near-coincident
    paths (an in-cell LoS + ground pair at the endfire lane ends) leave a nearly flat, curved
    valley in which LM crawls by 1e-3..1e-1 sigma^2 per step for tens of iterations while the
    Gauss-Newton model still predicts more; a crawl of under 0.1 sigma^2 per step is far below
    the cost's own noise (sd sqrt(2 N) ~ 68 sigma^2) and the GLRT threshold (25 sigma^2).

    ``abort_above``: give up (converged=False) when even k times the decrease predicted by the
    undamped Gauss-Newton model cannot bring the cost below this value, k = 5 in the first two
    iterations and 3 from the third on (the GLRT uses it to drop a hopeless proposal early; on
    the default lane no proposal that the full polish accepts would fail it even with k = 2,
    while three quarters of the rejected ones fail it in the first iteration).
    """
    theta = np.array(theta0, dtype=np.float64, copy=True).reshape(-1, geom.n_theta)
    if start is not None and not np.array_equal(start.theta, theta):
        raise ValueError("polish: start.theta differs from theta0")
    if kernels.AVAILABLE:  # the same iterations compiled (core.kernels); start is only a cache
        out = kernels.polish(
            ymat,
            theta,
            kernel_geometry(geom),
            noise_variance_w,
            max_iterations,
            tolerance,
            abort_above,
            stall_tolerance,
            stall_steps,
        )
        return Fit(out[0], out[1], float(out[2]), int(out[4]), bool(out[5]), out[3])
    return polish_numpy(
        ymat,
        theta,
        geom,
        noise_variance_w,
        max_iterations=max_iterations,
        tolerance=tolerance,
        abort_above=abort_above,
        start=start,
        stall_tolerance=stall_tolerance,
        stall_steps=stall_steps,
    )


def polish_numpy(
    ymat: ComplexArray,
    theta0: FloatArray,
    geom: Geometry,
    noise_variance_w: float,
    *,
    max_iterations: int,
    tolerance: float,
    abort_above: float | None = None,
    start: Evaluation | None = None,
    stall_tolerance: float | None = None,
    stall_steps: int = 3,
    evaluator: Callable[[FloatArray], Evaluation] | None = None,
) -> Fit:
    """:func:`polish` in numpy (the oracle of the compiled kernel; same arguments).

    ``evaluator``: the model's :class:`Evaluation` at a theta, for a model whose atoms are not
    the plain path atoms but keep their structure (one nonlinear parameter per atom, the
    derivative atom d' = d * (-j 2 pi df k) on the DL; v2x_estimator.core.joint's template);
    default :func:`evaluate_numpy`."""
    theta = np.array(theta0, dtype=np.float64, copy=True).reshape(-1, geom.n_theta)
    if evaluator is None:
        def evaluator(th: FloatArray) -> Evaluation:
            return evaluate_numpy(ymat, th, geom, noise_variance_w)
    ev = evaluator(theta) if start is None else start
    p = theta.shape[0]
    if p == 0:
        return Fit(theta, ev.gains, ev.cost, 0, True, ev.residual)
    lam = 1e-5
    n_iter = 0
    converged = False
    recent: list[float] = []  # cost decrease of each accepted step [sigma^2]
    for n_iter in range(1, max_iterations + 1):
        schur, grad = normal_equations(ev, geom)
        diag = np.diag(schur).copy()
        floor = 1e-14 * max(float(np.max(diag)), 1e-300)
        scale = np.sqrt(np.maximum(diag, floor))
        sn = schur / (scale[:, None] * scale[None, :])
        gn = grad / scale
        diag_idx = np.diag_indices(sn.shape[0])
        z0 = _solve_pd(sn + 1e-12 * np.eye(sn.shape[0]), gn, complex_=False)
        if z0 is None:  # not numerically positive definite: the general solver decides
            try:
                z0 = np.linalg.solve(sn + 1e-12 * np.eye(sn.shape[0]), gn)
            except np.linalg.LinAlgError:
                z0 = None
        pred0 = math.inf if z0 is None else abs(float(z0 @ (2.0 * gn - sn @ z0))) / noise_variance_w
        if pred0 < tolerance * min(1.0, ev.cost / ymat.size):
            converged = True
            break
        if abort_above is not None and ev.cost - (3.0 if n_iter >= 3 else 5.0) * pred0 > abort_above:
            break
        accepted = False
        damped = sn.copy()
        for _ in range(12):
            damped[diag_idx] = sn[diag_idx] + lam
            z = _solve_pd(damped, gn, complex_=False)
            if z is None:
                lam *= 10.0
                continue
            cand = evaluator(theta + (z / scale).reshape(theta.shape))
            if cand.cost <= ev.cost:
                recent.append(ev.cost - cand.cost)
                theta, ev = cand.theta, cand
                lam = max(lam / 3.0, 1e-9)
                accepted = True
                break
            lam *= 4.0
        if (
            accepted
            and stall_tolerance is not None
            and len(recent) >= stall_steps
            and sum(recent[-stall_steps:]) < stall_tolerance * min(1.0, ev.cost / ymat.size)
        ):
            converged = True
            break
        if not accepted:
            # No damped step lowers the cost: a minimum to rounding when the model predicts
            # less than one sigma^2 of further decrease.
            converged = pred0 < 1.0
            break
    # The canonical representative gives the same model (phases modulo 2 pi), so the gains and
    # the residual of ``ev`` still hold.
    return Fit(normalise_theta(theta, geom), ev.gains, ev.cost, n_iter, converged, ev.residual)


__all__ = [
    "Evaluation",
    "Fit",
    "Geometry",
    "atoms",
    "delay_factors",
    "evaluate",
    "evaluate_numpy",
    "from_azel",
    "kernel_geometry",
    "normal_equations",
    "normalise_theta",
    "normalise_theta_numpy",
    "polish",
    "polish_numpy",
    "solve_gains",
    "spatial_factors",
    "synthesize",
    "to_azel",
]
