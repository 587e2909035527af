"""2-D constant-velocity Kalman filter (paper Sec. III-A, docs/conventions.md, "Tracking filter").

State s = [x, y, vx, vy] [m, m, m/s, m/s] in ``map``; measurement z = H s + r, H = [I_2 0],
r ~ N(0, R_k) (the horizontal position fix). Motion: piecewise-constant white acceleration
over each prediction step h (the discrete model, not the continuous one):

    F_h = [[I, h I], [0, I]],   Q_h = sigma_a^2 G G^T (x) I_2,   G = [h^2/2, h]^T,

so per axis Q_h = sigma_a^2 [[h^4/4, h^3/2], [h^3/2, h^2]]. A prediction over dt is made of
n = ceil(dt / T) equal steps h = dt / n <= T (docs/conventions.md, "Tracking filter": steps
of at most T = 10 ms); the n steps
are composed into (F_dt, Q_dt) = (F_h^n, sum_i F_h^i Q_h F_h^iT), the recursion
P <- F_h P F_h^T + Q_h applied n times. With F_h^i G = h [h (i + 1/2), 1] the sum has the
closed form (per axis, sum_i (i + 1/2) = n^2 / 2, sum_i (i + 1/2)^2 = n (4 n^2 - 1) / 12)

    Q_dt = sigma_a^2 [[h^4 n (4 n^2 - 1) / 12, h^3 n^2 / 2], [h^3 n^2 / 2, h^2 n]],

so any dt costs O(1) (a stamp jump of hours cannot stall the filter); the tests compare it
with FilterPy stepping n times.

Prediction: m_{k|k-1} = F m_{k-1|k-1}, P_{k|k-1} = F P_{k-1|k-1} F^T + Q (Q stands for the
paper's G Q G^T). Update: z_hat = H m, S = H P H^T + R, K = P H^T S^-1, m = m + K (z - z_hat), with the
Joseph form of the covariance, P = (I - K H) P (I - K H)^T + K R K^T, symmetrised, in place of
the paper's P - K H P: it stays symmetric positive definite for any gain; innovation
nu = z - H m, NIS = nu^T S^-1 nu.

Information-form update (:func:`update_information`), for a measurement given by its Fisher
information Y = R^-1 [2, 2] that may be (near-)singular (a fix with no lateral information):

    P+ = (P^-1 + H^T Y H)^-1,   m+ = m + P+ H^T Y (z - H m),

the Kalman update with R = Y^-1, exact where Y is singular (no information along that direction:
the prior is kept there). It is evaluated without inverting P or Y: with Y = L L^T
(L = V diag(sqrt(lambda)), eigenvalues clipped at 0) the measurement is whitened, z_w = L^T z
with unit noise on the range of Y, and the Joseph update is run on it (C = L^T H,
S_w = C P C^T + I, K_w = P C^T S_w^-1, P+ = (I - K_w C) P (I - K_w C)^T + K_w K_w^T,
m+ = m + K_w L^T nu); by the Woodbury identity this is P+ = (P^-1 + H^T Y H)^-1 and
m+ = m + P+ H^T Y nu. S_w has eigenvalues >= 1 and I - K_w C is invertible, so P+ stays
symmetric positive definite. The NIS is taken over the observed subspace (:func:`_nis_from_eig`).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Default maximum prediction step T [s] (docs/conventions.md, "Tracking filter").
DEFAULT_STEP_S = 0.01
#: Measurement matrix H = [I_2 0] and I_4.
_H = np.hstack([np.eye(2), np.zeros((2, 2))])
_EYE4 = np.eye(4)
_H.setflags(write=False)
_EYE4.setflags(write=False)


def n_substeps(dt_s: float, max_step_s: float) -> int:
    """Number of equal steps of at most ``max_step_s`` covering ``dt_s`` (>= 1 for dt > 0)."""
    if dt_s <= 0.0:
        return 0
    # The 1e-9 guard keeps 0.1 / 0.01 = 10.000000000000002 at 10 steps, not 11.
    return max(1, math.ceil(dt_s / max_step_s - 1e-9))


def step_matrices(h_s: float, sigma_a_mps2: float) -> tuple[FloatArray, FloatArray]:
    """(F_h, Q_h) [4, 4] of one step of length h [s] (module docstring)."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = h_s
    q = np.zeros((4, 4))
    s2 = sigma_a_mps2 * sigma_a_mps2
    q[0, 0] = q[1, 1] = s2 * h_s**4 / 4.0
    q[0, 2] = q[2, 0] = q[1, 3] = q[3, 1] = s2 * h_s**3 / 2.0
    q[2, 2] = q[3, 3] = s2 * h_s**2
    return f, q


@lru_cache(maxsize=256)
def transition(dt_s: float, sigma_a_mps2: float, max_step_s: float = DEFAULT_STEP_S) -> tuple[FloatArray, FloatArray]:
    """(F_dt, Q_dt) [4, 4] of a prediction over dt [s] in n = ceil(dt/T) equal steps.

    Cached (the 100 ms exchange period repeats); the arrays are read-only.
    """
    if not (math.isfinite(dt_s) and dt_s >= 0.0):
        raise ValueError(f"dt_s={dt_s!r} must be finite and >= 0")
    if not (math.isfinite(max_step_s) and max_step_s > 0.0):
        raise ValueError(f"max_step_s={max_step_s!r} must be positive")
    n = n_substeps(dt_s, max_step_s)
    f_tot, q_tot = np.eye(4), np.zeros((4, 4))
    if n > 0:
        h = dt_s / n
        s2 = sigma_a_mps2 * sigma_a_mps2
        f_tot[0, 2] = f_tot[1, 3] = dt_s
        q_pp = s2 * h**4 * n * (4.0 * n * n - 1.0) / 12.0
        q_pv = s2 * h**3 * n * n / 2.0
        q_vv = s2 * h * h * n
        q_tot[0, 0] = q_tot[1, 1] = q_pp
        q_tot[0, 2] = q_tot[2, 0] = q_tot[1, 3] = q_tot[3, 1] = q_pv
        q_tot[2, 2] = q_tot[3, 3] = q_vv
    f_tot.setflags(write=False)
    q_tot.setflags(write=False)
    return f_tot, q_tot


def predict(
    m: FloatArray, p: FloatArray, dt_s: float, sigma_a_mps2: float, max_step_s: float = DEFAULT_STEP_S
) -> tuple[FloatArray, FloatArray]:
    """m_{k|k-1} = F m, P_{k|k-1} = F P F^T + Q over dt [s] (steps of at most max_step_s)."""
    f, q = transition(float(dt_s), float(sigma_a_mps2), float(max_step_s))
    m_pred = f @ m
    p_pred = f @ p @ f.T + q
    return m_pred, 0.5 * (p_pred + p_pred.T)


def update(
    m: FloatArray, p: FloatArray, z: FloatArray, r: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float]:
    """Joseph-form update with a position measurement z [2] [m], R [2, 2] [m^2].

    Returns (m_{k|k} [4], P_{k|k} [4, 4], innovation nu [2], S [2, 2], NIS nu^T S^-1 nu).
    Raises ``numpy.linalg.LinAlgError`` if S is singular.
    """
    nu = np.asarray(z, dtype=np.float64) - m[:2]
    # S = H P H^T + R as scalars (numpy's per-call cost dominates at this size).
    (a, b), (c, d) = (p[:2, :2] + r).tolist()
    b = 0.5 * (b + c)
    det = a * d - b * b
    if not (det > 0.0 and a > 0.0 and math.isfinite(det)):
        raise np.linalg.LinAlgError(f"innovation covariance S is not positive definite (det = {det!r})")
    s_inv = np.array([[d, -b], [-b, a]])
    s_inv /= det
    k = p[:, :2] @ s_inv  # Kalman gain P H^T S^-1 [4, 2]
    m_post = m + k @ nu
    ikh = _EYE4 - k @ _H
    p_post = ikh @ p @ ikh.T + k @ r @ k.T
    p_post = 0.5 * (p_post + p_post.T)
    n0, n1 = nu.tolist()
    nis = (d * n0 * n0 - 2.0 * b * n0 * n1 + a * n1 * n1) / det
    return m_post, p_post, nu, np.array([[a, b], [b, d]]), nis


#: Default largest variance of an "observed" direction of the measurement [m^2]: directions of
#: the information Y with 1 / lambda above this do not count in the NIS (v2x_tracker.core.eeclb
#: caps the published R_k at the same value, SINGULAR_COVARIANCE_M2).
OBSERVED_VARIANCE_MAX_M2 = 1.0e6


def _psd_eig(y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(eigenvalues [2] ascending, clipped at 0; eigenvectors [2, 2] as columns) of a finite
    symmetric PSD 2x2 information, in closed form (the Jacobi rotation, accurate for any
    conditioning). Raises LinAlgError if it is non-finite or indefinite beyond rounding
    (lambda_min < -1e-10 lambda_max)."""
    y = np.asarray(y, dtype=np.float64)
    if y.shape != (2, 2) or not np.all(np.isfinite(y)):
        raise np.linalg.LinAlgError(f"measurement information Y={y.tolist()} must be a finite 2x2 matrix")
    (a, b), (c, d) = y.tolist()
    b = 0.5 * (b + c)
    theta = 0.5 * math.atan2(2.0 * b, a - d)
    co, si = math.cos(theta), math.sin(theta)
    hi = a * co * co + 2.0 * b * co * si + d * si * si  # along (cos, sin)
    lo = a * si * si - 2.0 * b * co * si + d * co * co  # along (-sin, cos)
    if lo < -1e-10 * max(hi, 0.0) or hi < 0.0:
        raise np.linalg.LinAlgError(f"measurement information Y is not positive semidefinite (eigenvalues {[lo, hi]})")
    return np.array([max(lo, 0.0), max(hi, 0.0)]), np.array([[-si, co], [co, si]])


def _nis_from_eig(nu: FloatArray, hph: FloatArray, lam: FloatArray, vec: FloatArray,
                  observed_variance_max_m2: float) -> tuple[float | None, int]:
    """(NIS, dof) of an innovation nu [2] over the observed subspace of the information
    Y = V diag(lambda) V^T [2, 2] (``lam``, ``vec``; ``hph`` = H P H^T).

    The observed directions are the eigenvectors U with 1 / lambda <= observed_variance_max_m2
    [m^2]; the measurement restricted to them, U^T z, has covariance diag(1 / lambda_U), so
    NIS = (U^T nu)^T (U^T H P H^T U + diag(1 / lambda_U))^-1 (U^T nu), chi-square with
    dof = len(U) under the model. dof = 2 gives the usual nu^T (H P H^T + Y^-1)^-1 nu;
    (None, 0) when no direction is observed.
    """
    seen = lam * observed_variance_max_m2 >= 1.0
    dof = int(np.count_nonzero(seen))
    if dof == 0:
        return None, 0
    u = vec[:, seen]
    s_o = u.T @ hph @ u + np.diag(1.0 / lam[seen])
    nu_o = u.T @ np.asarray(nu, dtype=np.float64)
    return float(nu_o @ np.linalg.solve(s_o, nu_o)), dof


def update_information(
    m: FloatArray, p: FloatArray, z: FloatArray, y: FloatArray, *,
    observed_variance_max_m2: float = OBSERVED_VARIANCE_MAX_M2,
) -> tuple[FloatArray, FloatArray, FloatArray, float | None, int]:
    """Information-form update (module docstring) with a position measurement z [2] [m] of
    Fisher information Y [2, 2] [1/m^2] (finite, PSD, possibly singular).

    Returns (m_{k|k} [4], P_{k|k} [4, 4], innovation nu [2], NIS, dof) with NIS and dof over
    the observed subspace (:func:`_nis_from_eig`; NIS None when dof = 0). Raises
    ``numpy.linalg.LinAlgError`` if Y is not finite PSD.
    """
    lam, vec = _psd_eig(y)
    nu = np.asarray(z, dtype=np.float64) - m[:2]
    ell = vec * np.sqrt(lam)  # Y = L L^T [2, 2] (a zero column per unobserved direction)
    c = np.zeros((2, 4))
    c[:, :2] = ell.T  # C = L^T H
    pct = p @ c.T  # [4, 2]
    s_w = c @ pct + np.eye(2)
    k_w = np.linalg.solve(s_w, pct.T).T  # P C^T S_w^-1 (S_w symmetric)
    m_post = m + k_w @ (ell.T @ nu)
    ikc = _EYE4 - k_w @ c
    p_post = ikc @ p @ ikc.T + k_w @ k_w.T
    p_post = 0.5 * (p_post + p_post.T)
    nis, dof = _nis_from_eig(nu, p[:2, :2], lam, vec, observed_variance_max_m2)
    return m_post, p_post, nu, nis, dof
