"""v2x_bringup.evaluation.core.metrics against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2
from v2x_bringup.errors import MetricsError
from v2x_bringup.evaluation.core import metrics


def test_position_errors_are_3_4_5_triangles() -> None:
    truth = np.array([[0.0, 0.0], [1.0, 1.0], [-2.0, 5.0]])
    est = truth + np.array([[3.0, 4.0], [-6.0, 8.0], [0.0, 0.0]])
    np.testing.assert_array_equal(metrics.position_errors(est, truth), [5.0, 10.0, 0.0])


def test_position_errors_propagate_nan_and_check_shapes() -> None:
    est = np.array([[np.nan, np.nan], [1.0, 0.0]])
    e = metrics.position_errors(est, np.zeros((2, 2)))
    assert math.isnan(e[0]) and e[1] == 1.0
    with pytest.raises(MetricsError, match=r"est_xy has shape \(2, 3\)"):
        metrics.position_errors(np.zeros((2, 3)), np.zeros((2, 2)))
    with pytest.raises(MetricsError, match="truth_xy has shape"):
        metrics.position_errors(np.zeros((2, 2)), np.zeros((3, 2)))


def test_rmse_closed_form_and_nan_handling() -> None:
    # sqrt((9 + 16) / 2) = sqrt(12.5)
    assert metrics.rmse([3.0, 4.0]) == pytest.approx(math.sqrt(12.5), abs=1e-15)
    assert metrics.rmse([3.0, np.nan, 4.0]) == pytest.approx(math.sqrt(12.5), abs=1e-15)
    assert math.isnan(metrics.rmse([]))
    with pytest.raises(MetricsError, match="expected \\[N\\]"):
        metrics.rmse(np.zeros((2, 2)))


def test_percentiles_linear_interpolation() -> None:
    # 0..100: the p-th percentile with linear interpolation is exactly p.
    e = np.arange(101.0)
    got = metrics.error_percentiles(e[::-1])
    assert got == {"p68": 68.0, "p90": 90.0, "p95": 95.0}
    # Two points 0 and 10: p68 = 6.8 exactly by interpolation.
    assert metrics.error_percentiles([0.0, 10.0], (68,))["p68"] == pytest.approx(6.8, abs=1e-14)
    assert metrics.error_percentiles([1.0], (99.5,)) == {"p99.5": 1.0}
    with pytest.raises(MetricsError, match="percentile 101"):
        metrics.error_percentiles([1.0], (101,))


def test_nees_equals_closed_form_for_diagonal_and_full_covariance() -> None:
    err = np.array([[1.0, 2.0], [3.0, -1.0]])
    cov = np.array([np.diag([4.0, 1.0]), [[2.0, 1.0], [1.0, 2.0]]])
    # 1/4 + 4 ; [3, -1] inv([[2,1],[1,2]]) = (1/3)[[2,-1],[-1,2]] -> (18 + 6 + 2)/3 = 26/3
    np.testing.assert_allclose(metrics.nees(err, cov), [4.25, 26.0 / 3.0], rtol=1e-14)
    np.testing.assert_allclose(metrics.nis(err, cov), [4.25, 26.0 / 3.0], rtol=1e-14)
    with pytest.raises(MetricsError, match="not positive definite"):
        metrics.nees([[1.0, 0.0]], [[[1.0, 0.0], [0.0, -1.0]]])
    with pytest.raises(MetricsError, match="cov has shape"):
        metrics.nees(err, np.eye(2))


def test_nees_of_a_consistent_gaussian_averages_to_dof() -> None:
    rng = np.random.default_rng(7)
    n, d = 20000, 3
    a = rng.normal(size=(d, d))
    cov = a @ a.T + d * np.eye(d)
    err = rng.multivariate_normal(np.zeros(d), cov, size=n)
    v = metrics.nees(err, np.broadcast_to(cov, (n, d, d)))
    # mean of chi2(3) = 3, std of the mean = sqrt(2*3/n) = 0.017; 5 sigma tolerance.
    assert abs(float(np.mean(v)) - d) < 5 * math.sqrt(2 * d / n)


def test_nis_from_posterior_matches_the_innovation_form() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.normal(size=(4, 4))
        p_prior = a @ a.T + np.eye(4)
        b = rng.normal(size=(2, 2))
        r = b @ b.T + 0.1 * np.eye(2)
        h = np.hstack([np.eye(2), np.zeros((2, 2))])
        x_prior = rng.normal(size=4)
        z = rng.normal(size=2) * 3
        s = h @ p_prior @ h.T + r
        k = p_prior @ h.T @ np.linalg.inv(s)
        nu = z - h @ x_prior
        x_post = x_prior + k @ nu
        ikh = np.eye(4) - k @ h
        p_post = ikh @ p_prior @ ikh.T + k @ r @ k.T  # Joseph form
        want = float(nu @ np.linalg.solve(s, nu))
        got = metrics.nis_from_posterior(z[None], r[None], x_post[None, :2], p_post[None, :2, :2])
        assert got[0] == pytest.approx(want, rel=1e-9)
    # A fix the filter did not use: R - P^+ is not positive definite -> NaN.
    got = metrics.nis_from_posterior([[1.0, 1.0]], [np.eye(2)], [[0.0, 0.0]], [2 * np.eye(2)])
    assert math.isnan(got[0])


@pytest.mark.parametrize(("dof", "n"), [(2, 1), (2, 100), (4, 50)])
def test_chi2_band_is_the_scaled_chi2_quantile(dof: int, n: int) -> None:
    lo, hi = metrics.chi2_band(dof, n, 0.95)
    assert lo == pytest.approx(chi2.ppf(0.025, n * dof) / n, rel=1e-14)
    assert hi == pytest.approx(chi2.ppf(0.975, n * dof) / n, rel=1e-14)
    assert lo < dof < hi


def test_chi2_band_closed_form_for_two_dof_single_run() -> None:
    # chi2(2) is exponential with mean 2: F(x) = 1 - exp(-x/2) -> x_p = -2 ln(1 - p).
    lo, hi = metrics.chi2_band(2, 1, 0.9)
    assert lo == pytest.approx(-2 * math.log(0.95), rel=1e-12)
    assert hi == pytest.approx(-2 * math.log(0.05), rel=1e-12)
    with pytest.raises(MetricsError, match="n_runs=0"):
        metrics.chi2_band(2, 0)
    with pytest.raises(MetricsError, match="prob=1.0"):
        metrics.chi2_band(2, 1, 1.0)


def test_empirical_cdf_steps() -> None:
    x, f = metrics.empirical_cdf([3.0, np.nan, 1.0, 2.0, 2.0])
    np.testing.assert_array_equal(x, [1.0, 2.0, 2.0, 3.0])
    np.testing.assert_array_equal(f, [0.25, 0.5, 0.75, 1.0])
    x, f = metrics.empirical_cdf([])
    assert x.size == 0 and f.size == 0


def test_summary_keys_and_values() -> None:
    s = metrics.summary([3.0, 4.0, np.nan])
    assert s["n"] == 2 and s["n_missing"] == 1
    assert s["rmse_m"] == pytest.approx(math.sqrt(12.5))
    assert s["mean_m"] == 3.5 and s["median_m"] == 3.5 and s["max_m"] == 4.0
    assert s["p68_m"] == pytest.approx(3.68) and s["p95_m"] == pytest.approx(3.95)
    empty = metrics.summary([])
    assert empty["n"] == 0 and math.isnan(empty["rmse_m"])


def test_consistency_summary_band() -> None:
    c = metrics.consistency_summary([2.0, 2.0, 2.0, np.nan], dof=2)
    lo, hi = metrics.chi2_band(2, 3)
    assert c["n"] == 3 and c["mean"] == 2.0 and c["band"] == [lo, hi] and c["inside"]
    assert not metrics.consistency_summary([50.0], dof=2)["inside"]
