"""The DL estimated with the same exchange's UL paths as side information: the joint UL/DL path
model (docs/estimator.md, "Joint DL"; the model in v2x_msgs_py.core.reciprocity).

Both links see the same physical paths: tau_DL,i = tau_UL,i + s with one offset s = 2 b + delta
per exchange (b the CRU clock bias, delta the drift over the reply time) and rho_DL,i = c rho_UL,i
with one complex factor c. The DL observation y [S] is then

    mu[k] = c T_k(s) + sum_e g_e d_k(t_e),   T_k(s) = sum_i rho_UL,i exp(-j 2 pi k df (tau_UL,i + s)),

a template of every UL path moved by one delay, plus DL-only paths (extras) with free delays t_e
and gains g_e. The single DL antenna cannot separate paths within one delay cell 1/W (17.35 m);
the UL array separates them in angle, and the template carries that separation into the DL: a
LoS merged on the DL with a ground bounce 0.2 m longer, or with wall echoes 10-12 m longer, is
fitted as the UL resolved it, and s (so the LoS's DL delay tau_UL,LoS + s) takes its information
from the whole DL signal instead of from one merged path.

Why the gains are tied (one c) and not free per path: with a free gain per path, a shift of all
delays by ds changes the model by ds sum_i g_i d'_i, which for paths within one cell lies almost
in the span of their atoms (two atoms 0.15 cells apart span d and d' to first order), so s is not
identifiable there: on the default lane that model was worse than the DL alone (RTT-range p90
0.5-1.4 m against 0.17-0.36 m). With the tied gains s is as well determined as one path's delay
with the DL's whole energy.

Fit (:func:`fit_joint`):

1. s by a global search over the whole delay period 1/df: the matched filter of the template,
   |sum_k y_k conj(T_k(0)) exp(j 2 pi k df s)|^2 (c at its least-squares value), on a grid of
   1 / (8 W) (one zero-padded FFT);
2. variable projection + Levenberg-Marquardt on (s, t_e) with (c, g_e) by least squares
   (:func:`v2x_estimator.core.separable.polish_numpy` with this model's atoms: the template's
   derivative in s is T(s) (-j 2 pi df k), the same structure as a path's delay atom);
3. extras by the GLRT: the peak of the residual's zero-padded periodogram as a new free path,
   polished jointly and kept when the cost drops by more than the GLRT threshold, while the
   set has fewer than max_paths paths.

Which fit is reported (the plain DL estimate or this one) is ``ChannelEstimator.estimate_joint``'s
decision (the GLRT-penalised costs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.reciprocity import wrap_delay
from v2x_msgs_py.types import Link, PathSet

from .glrt import OrderSettings
from .periodogram import peak_3d
from .separable import Evaluation, Fit, Geometry, atoms, polish_numpy, solve_gains

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

#: Zero-padding factor of the global offset search (grid step 1 / (OVERSAMPLE W)).
OVERSAMPLE = 8


@dataclass(frozen=True)
class JointFit:
    """The joint model's fit (module docstring): offset_s (s) [s], scale (c), extra_delay_s /
    extra_gain [m] (DL-only paths), cost ||y - mu||^2 / sigma^2, n_iterations (LM), converged."""

    offset_s: float
    scale: complex
    extra_delay_s: FloatArray
    extra_gain: ComplexArray
    cost: float
    n_iterations: int
    converged: bool

    @property
    def n_extras(self) -> int:
        return int(self.extra_delay_s.shape[0])


def template(ul: PathSet, geom: Geometry) -> ComplexArray:
    """T(0) [S] = sum_i rho_UL,i d(tau_UL,i) of the UL paths (finite paths only)."""
    _, d0 = atoms(np.ascontiguousarray(ul.delay_s[:, None]), geom)
    return np.asarray(ul.gain @ d0, dtype=np.complex128)


def _evaluator(ymat: ComplexArray, base: ComplexArray, geom: Geometry, s2: float):  # type: ignore[no-untyped-def]
    """Evaluation of the joint model at theta = [[s], [t_1], ...] [1 + m, 1]: atoms
    [T(s); d(t_1); ...], least-squares gains [c, g_1, ...] (separable.Evaluation, DL layout)."""
    ones = np.ones((1, 1), dtype=np.complex128)

    def evaluate(theta: FloatArray) -> Evaluation:
        theta = np.asarray(theta, dtype=np.float64).reshape(-1, 1)
        _, d0 = atoms(np.ascontiguousarray(theta), geom)
        d0 = np.array(d0)
        d0[0] *= base
        s0 = np.repeat(ones, theta.shape[0], axis=0)
        gains = solve_gains(ymat, s0, d0)
        resid = ymat - gains[None, :] @ d0
        return Evaluation(theta, gains, resid, float(np.vdot(resid, resid).real) / s2, s0, d0)

    return evaluate


def search_offset(y: ComplexArray, base: ComplexArray, geom: Geometry) -> float:
    """s [s] maximising the template's matched filter over the delay period (module docstring,
    step 1), wrapped into [-1/(2 df), 1/(2 df))."""
    n_fft = OVERSAMPLE * geom.n_subcarriers
    spec = np.fft.ifft(y * base.conj(), n=n_fft)
    m = int(np.argmax(spec.real * spec.real + spec.imag * spec.imag))
    return float(wrap_delay(m / (n_fft * geom.subcarrier_spacing_hz), geom.delay_period_s))


def refine_offset(y: ComplexArray, base: ComplexArray, geom: Geometry, s0: float, *, iterations: int = 30
                  ) -> tuple[float, int]:
    """(s, Newton iterations): the maximum of |r(s)|^2, r(s) = sum_k a_k exp(j w k s) with
    a = y conj(T(0)) and w = 2 pi df (the template alone: c = r / ||T||^2 and the cost
    (||y||^2 - |r|^2 / ||T||^2) / sigma^2), by safeguarded Newton steps inside the grid cell
    of the search, [s0 - h, s0 + h], h = 1 / (OVERSAMPLE W): f' = 2 Re(conj(r) r'),
    f'' = 2 (|r'|^2 + Re(conj(r) r'')); a step leaving the bracket or not ascending is replaced
    by bisection of the bracket on the sign of f'."""
    w = 2.0 * np.pi * geom.subcarrier_spacing_hz * geom.k
    a = y * base.conj()
    aw, aww = a * (1j * w), a * (-(w * w))
    h = 1.0 / (OVERSAMPLE * geom.n_subcarriers * geom.subcarrier_spacing_hz)
    lo, hi, s = s0 - h, s0 + h, s0
    n = 0
    while n < iterations:
        n += 1
        e = np.exp(1j * w * s)
        r, r1, r2 = complex(a @ e), complex(aw @ e), complex(aww @ e)
        f1 = 2.0 * (r.conjugate() * r1).real
        f2 = 2.0 * (abs(r1) ** 2 + (r.conjugate() * r2).real)
        if f1 > 0.0:
            lo = s
        else:
            hi = s
        step = -f1 / f2 if f2 < 0.0 else np.inf
        nxt = s + step
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        if abs(nxt - s) <= 1e-9 * h:
            s = nxt
            break
        s = nxt
    return float(s), n


def fit_joint(ymat: ComplexArray, ul: PathSet, geom: Geometry, s2: float, settings: OrderSettings,
              max_paths: int) -> JointFit | None:
    """The joint model fitted to the DL observation ``ymat`` [1, S] with the UL paths ``ul``
    (finite ones used; module docstring); None when they carry no energy.

    Extras (step 3) are proposed only when the residual's periodogram peak promises at least
    half the GLRT threshold (a single new path at the peak, the rest fixed, lowers the cost by
    |d^H r|^2 / (S sigma^2); the joint polish gains at most the grid's scalloping loss and the
    small re-adjustment of the others on top), so that the common case, no extra path, costs
    one FFT and a few Newton steps."""
    if geom.link is not Link.DL:
        raise ValueError("fit_joint fits the DL observation")
    finite = ul.finite_mask()
    keep = ul if bool(np.all(finite)) else ul.subset(np.flatnonzero(finite))
    if len(keep) == 0:
        return None
    base = template(keep, geom)
    energy = float(np.vdot(base, base).real)
    if not energy > 0.0:
        return None
    y = ymat[0]
    offset, n_iter = refine_offset(y, base, geom, search_offset(y, base, geom))
    evaluate = _evaluator(ymat, base, geom, s2)
    ev = evaluate(np.array([[offset]]))
    fit = Fit(ev.theta, ev.gains, ev.cost, n_iter, True, ev.residual)
    n_sc = geom.n_subcarriers
    while len(keep) + fit.theta.shape[0] - 1 < max_paths:
        spec = np.fft.ifft(fit.residual[0], n=4 * n_sc) * (4 * n_sc)
        peak = int(np.argmax(np.abs(spec)))
        if not abs(spec[peak]) ** 2 / (n_sc * s2) > 0.5 * settings.threshold:
            break
        proposal = np.vstack([fit.theta, peak_3d(fit.residual, geom)[None, :]])
        cand = polish_numpy(ymat, proposal, geom, s2, evaluator=evaluate, abort_above=fit.cost - settings.threshold,
                            max_iterations=settings.lm_max_iterations, tolerance=settings.lm_tolerance)
        n_iter += cand.n_iterations
        if not fit.cost - cand.cost > settings.threshold:
            break
        fit = cand
    return JointFit(float(fit.theta[0, 0]), complex(fit.gains[0]), np.array(fit.theta[1:, 0]), np.array(fit.gains[1:]),
                    float(fit.cost), n_iter, bool(fit.converged))


__all__ = ["OVERSAMPLE", "JointFit", "fit_joint", "refine_offset", "search_offset", "template"]
