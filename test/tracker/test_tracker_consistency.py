"""NEES/NIS consistency over 200 linear-Gaussian Monte Carlo runs with the true R_k.

The truth follows the filter's own model (piecewise-constant white acceleration held over
each step of at most T, irregular stamps); measurements z = H x + r, r ~ N(0, R_k), a new
random R_k per step. For N runs the run-average NEES (4 dof) and NIS (2 dof) at a step are
chi2(N d) / N distributed; the criteria are in ``_consistent``. A filter fed R_k / 2 must fail
them (the check can fail).

The information-form update is checked the same way with rank-1 measurements: z observes only
v_k^T x (variance 1 / lambda_k, random direction and lambda per step) and carries an arbitrary
error of 1 km std along the unobserved direction w_k; the filter gets Y_k = lambda_k v_k v_k^T.
NEES (4 dof) and NIS over the observed subspace (1 dof) must be consistent, i.e. the error
along w_k has no influence at all; a filter fed 2 Y_k must fail.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.stats import chi2
from v2x_tracker.core import kalman

N_RUNS = 200
N_STEPS = 25
SIGMA_A = 0.5
STEP_S = 0.01



def _propagate_truth(x: np.ndarray, dt: float, rng: np.random.Generator) -> np.ndarray:
    """The true state after dt: constant velocity with a fresh white acceleration held over
    each sub-step of at most STEP_S (the model the filter assumes)."""
    n = kalman.n_substeps(dt, STEP_S)
    h = dt / n
    for _ in range(n):
        acc = rng.normal(size=2) * SIGMA_A
        x = np.array([x[0] + h * x[2] + 0.5 * h * h * acc[0], x[1] + h * x[3] + 0.5 * h * h * acc[1],
                      x[2] + h * acc[0], x[3] + h * acc[1]])
    return x

def _band(n: int, dof: int) -> tuple[float, float]:
    return float(chi2.ppf(0.025, n * dof) / n), float(chi2.ppf(0.975, n * dof) / n)


def _run_filter(
    rng: np.random.Generator, stamps_ns: np.ndarray, measure_update: Callable[..., tuple[np.ndarray, np.ndarray, float]]
) -> tuple[np.ndarray, np.ndarray]:
    """N_RUNS runs: the truth from the prior, propagated by :func:`_propagate_truth`; at each
    stamp the filter predicts, then ``measure_update(k, x, m, p)`` draws the measurement and
    returns (m, p, NIS). Returns the NEES and NIS per run and step."""
    m0 = np.array([1.6, -70.0, 0.0, 14.0])
    p0 = np.diag([1.0, 1.0, 1.0, 1.0])
    nees = np.zeros((N_RUNS, N_STEPS))
    nis = np.zeros((N_RUNS, N_STEPS))
    l0 = np.linalg.cholesky(p0)
    for run in range(N_RUNS):
        x = m0 + l0 @ rng.normal(size=4)
        m, p = m0.copy(), p0.copy()
        t_prev = 0
        for k, t in enumerate(stamps_ns):
            dt = (int(t) - t_prev) / 1e9
            t_prev = int(t)
            x = _propagate_truth(x, dt, rng)
            m, p = kalman.predict(m, p, dt, SIGMA_A, STEP_S)
            m, p, nis[run, k] = measure_update(k, x, m, p)
            e = x - m
            nees[run, k] = e @ np.linalg.solve(p, e)
    return nees, nis


def _simulate(seed: int, r_scale_in_filter: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps_ns = np.cumsum(rng.integers(20_000_000, 250_000_000, size=N_STEPS))
    r_seq = []
    for _ in range(N_STEPS):
        a = rng.normal(size=(2, 2))
        r_seq.append(a @ a.T * rng.uniform(0.01, 2.0) + 0.01 * np.eye(2))

    def measure_update(k: int, x: np.ndarray, m: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        z = x[:2] + np.linalg.cholesky(r_seq[k]) @ rng.normal(size=2)
        m, p, _, _, nis_k = kalman.update(m, p, z, r_scale_in_filter * r_seq[k])
        return m, p, nis_k

    return _run_filter(rng, stamps_ns, measure_update)


def _consistent(nees: np.ndarray, nis: np.ndarray, nis_dof: int = 2) -> bool:
    # NEES is correlated over the steps of a run, NIS is not (white innovations). Criteria:
    # the last step's run-average NEES and NIS in their 95 % bands, the grand-average NIS in
    # its 95 % band, and every step's run-average NEES in the Bonferroni band of the family
    # (per step 1 - 0.05 / K), which allows for the K correlated looks.
    lo4, hi4 = _band(N_RUNS, 4)
    lo2, hi2 = _band(N_RUNS, nis_dof)
    glo, ghi = _band(N_RUNS * N_STEPS, nis_dof)
    alpha = 0.05 / N_STEPS
    blo, bhi = (float(chi2.ppf(q, N_RUNS * 4) / N_RUNS) for q in (alpha / 2, 1 - alpha / 2))
    nees_avg = nees.mean(axis=0)
    return bool(
        lo4 <= nees_avg[-1] <= hi4
        and lo2 <= nis[:, -1].mean() <= hi2
        and glo <= nis.mean() <= ghi
        and np.all((nees_avg >= blo) & (nees_avg <= bhi))
    )


def test_nees_and_nis_inside_95_percent_bands() -> None:
    nees, nis = _simulate(20261213, 1.0)
    assert _consistent(nees, nis), (nees.mean(axis=0), nis.mean(axis=0), nis.mean())


def test_a_filter_with_wrong_r_fails_the_same_check() -> None:
    nees, nis = _simulate(20261213, 0.5)
    assert not _consistent(nees, nis)


def _simulate_rank_one(seed: int, y_scale_in_filter: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps_ns = np.cumsum(rng.integers(20_000_000, 250_000_000, size=N_STEPS))
    angles = rng.uniform(0.0, np.pi, size=N_STEPS)
    lams = 1.0 / rng.uniform(0.01, 2.0, size=N_STEPS)  # 1 / variance along v [m^-2]

    def measure_update(k: int, x: np.ndarray, m: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        v = np.array([np.cos(angles[k]), np.sin(angles[k])])
        w = np.array([-v[1], v[0]])
        z = x[:2] + v * rng.normal() / np.sqrt(lams[k]) + w * rng.normal() * 1e3
        m, p, _, nis_k, dof = kalman.update_information(m, p, z, y_scale_in_filter * lams[k] * np.outer(v, v))
        assert dof == 1 and nis_k is not None
        return m, p, nis_k

    return _run_filter(rng, stamps_ns, measure_update)


def test_information_form_with_rank_one_measurements_is_consistent() -> None:
    nees, nis = _simulate_rank_one(7, 1.0)
    assert _consistent(nees, nis, nis_dof=1), (nees.mean(axis=0), nis.mean(axis=0), nis.mean())
    nees, nis = _simulate_rank_one(7, 2.0)
    assert not _consistent(nees, nis, nis_dof=1)
