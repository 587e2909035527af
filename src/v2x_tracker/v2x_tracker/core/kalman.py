"""2-D constant-velocity Kalman filter (paper Sec. III-A, SPEC section 6).

State s = [x, y, vx, vy] [m, m, m/s, m/s] in ``map``; measurement z = H s + r, H = [I_2 0],
r ~ N(0, R_k) (the horizontal position fix). Motion: piecewise-constant white acceleration
over each prediction step h (the discrete model, not the continuous one):

    F_h = [[I, h I], [0, I]],   Q_h = sigma_a^2 G G^T (x) I_2,   G = [h^2/2, h]^T,

so per axis Q_h = sigma_a^2 [[h^4/4, h^3/2], [h^3/2, h^2]]. A prediction over dt is made of
n = ceil(dt / T) equal steps h = dt / n <= T (SPEC: steps of at most T = 10 ms); the n steps
are composed into (F_dt, Q_dt) = (F_h^n, sum_i F_h^i Q_h F_h^iT), the recursion
P <- F_h P F_h^T + Q_h applied n times. With F_h^i G = h [h (i + 1/2), 1] the sum has the
closed form (per axis, sum_i (i + 1/2) = n^2 / 2, sum_i (i + 1/2)^2 = n (4 n^2 - 1) / 12)

    Q_dt = sigma_a^2 [[h^4 n (4 n^2 - 1) / 12, h^3 n^2 / 2], [h^3 n^2 / 2, h^2 n]],

so any dt costs O(1) (a stamp jump of hours cannot stall the filter); the tests compare it
with FilterPy stepping n times.

Prediction (paper eqs. eq_pred_mean, eq_pred_cov): m = F m, P = F P F^T + Q.
Update (paper eqs. Kamlam_update1-5) with the Joseph form of the covariance,
P = (I - K H) P (I - K H)^T + K R K^T, symmetrised, which stays symmetric positive
definite for any gain; innovation nu = z - H m, S = H P H^T + R, NIS = nu^T S^-1 nu.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Default maximum prediction step T [s] (SPEC section 6).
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
