"""The Kalman filter against FilterPy's KalmanFilter (Joseph form, discrete white-noise Q).

FilterPy 2.0.0's ``KalmanFilter.update`` is the Joseph form
P = (I - KH) P (I - KH)^T + K R K^T, and ``Q_discrete_white_noise(dim=2, dt, var,
block_size=2, order_by_dim=False)`` is the piecewise-constant acceleration Q for the state
order [x, y, vx, vy]: an independent implementation of the same filter.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from v2x_tracker.core import kalman

STEP_NS = 10_000_000


def _random_spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + 0.1 * np.eye(n))


def test_step_matrices_match_filterpy_q_and_closed_form() -> None:
    for h in (0.001, 0.01, 0.0375):
        f, q = kalman.step_matrices(h, 0.7)
        ref_q = Q_discrete_white_noise(dim=2, dt=h, var=0.7**2, block_size=2, order_by_dim=False)
        np.testing.assert_allclose(q, ref_q, rtol=1e-14, atol=0.0)
        g = np.array([h * h / 2.0, h])
        np.testing.assert_allclose(q[np.ix_([0, 2], [0, 2])], 0.49 * np.outer(g, g), rtol=1e-14)
        assert f[0, 2] == f[1, 3] == h and np.count_nonzero(f - np.eye(4)) == 2


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_filter_equals_filterpy_on_irregular_stamps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    sigma_a = float(rng.uniform(0.05, 2.0))
    m = rng.normal(size=4) * [30.0, 30.0, 10.0, 10.0]
    p = _random_spd(rng, 4, 2.0)
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.x = m.copy()
    kf.P = p.copy()
    kf.H = np.hstack([np.eye(2), np.zeros((2, 2))])
    for _ in range(60):
        dt_ns = int(rng.integers(1_000_000, 400_000_000))  # 1 ms .. 400 ms, not multiples of T
        n = -(-dt_ns // STEP_NS)
        h = dt_ns / n / 1e9
        f_h = np.eye(4)
        f_h[0, 2] = f_h[1, 3] = h
        q_h = Q_discrete_white_noise(dim=2, dt=h, var=sigma_a**2, block_size=2, order_by_dim=False)
        for _ in range(n):
            kf.predict(F=f_h, Q=q_h)
        m, p = kalman.predict(m, p, dt_ns / 1e9, sigma_a, STEP_NS / 1e9)
        np.testing.assert_allclose(m, kf.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(p, kf.P, rtol=1e-9, atol=1e-9 * np.max(np.abs(kf.P)))
        z = m[:2] + rng.normal(size=2) * 3.0
        r = _random_spd(rng, 2, float(rng.uniform(1e-4, 5.0)))
        kf.update(z, R=r)
        m, p, nu, s, nis = kalman.update(m, p, z, r)
        np.testing.assert_allclose(m, kf.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(p, kf.P, rtol=1e-9, atol=1e-9 * np.max(np.abs(kf.P)))
        np.testing.assert_allclose(nu, kf.y, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(s, kf.S, rtol=1e-9)
        np.testing.assert_allclose(nis, float(kf.y @ np.linalg.solve(kf.S, kf.y)), rtol=1e-9)
        assert np.array_equal(p, p.T)
        assert np.linalg.eigvalsh(p)[0] > 0.0


def test_substeps_of_at_most_t() -> None:
    assert kalman.n_substeps(0.1, 0.01) == 10
    assert kalman.n_substeps(0.1000001, 0.01) == 11
    assert kalman.n_substeps(0.005, 0.01) == 1
    assert kalman.n_substeps(0.0, 0.01) == 0
    # Ten 10 ms steps differ from one 100 ms step of piecewise-constant acceleration.
    _, q10 = kalman.transition(0.1, 1.0, 0.01)
    _, q1 = kalman.transition(0.1, 1.0, 0.1)
    assert not np.allclose(q10, q1)
    # The closed-form composition equals the explicit recursion, also for many steps.
    for dt, n in ((2.37, 237), (0.1, 10), (0.0042, 1)):
        f_h, q_h = kalman.step_matrices(dt / n, 0.3)
        f_ref, q_ref = np.eye(4), np.zeros((4, 4))
        for _ in range(n):
            f_ref, q_ref = f_h @ f_ref, f_h @ q_ref @ f_h.T + q_h
        f_cf, q_cf = kalman.transition(dt, 0.3, 0.01)
        np.testing.assert_allclose(f_cf, f_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(q_cf, q_ref, rtol=1e-10, atol=0.0)
    # Zero interval: identity transition, zero noise.
    f0, q0 = kalman.transition(0.0, 1.0, 0.01)
    assert np.array_equal(f0, np.eye(4)) and not np.any(q0)


def test_joseph_form_stays_positive_definite_with_tiny_r() -> None:
    m, p = np.zeros(4), np.diag([1e4, 1e4, 1e2, 1e2])
    rng = np.random.default_rng(7)
    for _ in range(500):
        m, p = kalman.predict(m, p, 0.1, 0.1)
        m, p, *_ = kalman.update(m, p, rng.normal(size=2) * 1e-4, np.diag([1e-10, 1e-10]))
        assert np.array_equal(p, p.T)
        assert np.linalg.eigvalsh(p)[0] > 0.0


def test_singular_innovation_covariance_raises() -> None:
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        kalman.update(np.zeros(4), np.zeros((4, 4)), np.zeros(2), np.zeros((2, 2)))
