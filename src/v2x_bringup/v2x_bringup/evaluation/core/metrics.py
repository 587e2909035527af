"""Error and consistency metrics (docs/conventions.md, "Evaluation"; the paper's Section V).

Pure numpy/scipy, no ROS: used by ``v2x-score`` on one recorded run and by the Monte Carlo
study on many. Conventions:

- A position error is the horizontal (x, y) Euclidean distance [m]: tracking is 2-D
  (docs/conventions.md, "Position fix, EECLB and gating", H = [I_2 0]) and the antenna height is known.
- Missing estimates are NaN. :func:`position_errors` propagates NaN; the statistics
  (:func:`rmse`, :func:`error_percentiles`, :func:`summary`) ignore NaN entries and
  report how many finite values they used.
- Percentiles use numpy's default (linear interpolation between order statistics,
  ``method="linear"``, the "type 7" estimator of Hyndman & Fan).
- NEES (normalised estimation error squared) e^T P^-1 e and NIS (normalised innovation
  squared) nu^T S^-1 nu are chi-square(d) under a consistent filter; the average of n
  independent ones is chi-square(n d) / n, whose two-sided interval is :func:`chi2_band`
  (Bar-Shalom, Li, Kirubarajan, "Estimation with Applications to Tracking and Navigation",
  section 5.4).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.stats import chi2

from ...errors import MetricsError

FloatArray = npt.NDArray[np.float64]

#: Percentiles the project reports everywhere (docs/conventions.md, "Evaluation").
DEFAULT_PERCENTILES: tuple[float, ...] = (68.0, 90.0, 95.0)


def _as_matrix(name: str, value: npt.ArrayLike, width: int | None = None) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or (width is not None and arr.shape[1] != width):
        want = f"[N, {width}]" if width is not None else "[N, d]"
        raise MetricsError(f"{name} has shape {arr.shape}, expected {want}")
    return arr


def _as_vector(name: str, value: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1:
        raise MetricsError(f"{name} has shape {arr.shape}, expected [N]")
    return arr


def position_errors(est_xy: npt.ArrayLike, truth_xy: npt.ArrayLike) -> FloatArray:
    """Horizontal position errors ||est - truth||_2 [m], shape [N].

    ``est_xy`` and ``truth_xy``: [N, 2] (x, y) [m]. A row of ``est_xy`` holding NaN (no
    estimate at that exchange) gives NaN.
    """
    est = _as_matrix("est_xy", est_xy, 2)
    truth = _as_matrix("truth_xy", truth_xy, 2)
    if est.shape != truth.shape:
        raise MetricsError(f"est_xy has shape {est.shape} but truth_xy has shape {truth.shape}")
    return np.asarray(np.hypot(est[:, 0] - truth[:, 0], est[:, 1] - truth[:, 1]), dtype=np.float64)


def _finite(name: str, errors: npt.ArrayLike) -> FloatArray:
    e = _as_vector(name, errors)
    return e[np.isfinite(e)]


def rmse(errors: npt.ArrayLike) -> float:
    """Root mean square sqrt(mean(e^2)) over the finite entries; NaN if there are none."""
    e = _finite("errors", errors)
    if e.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean(e * e)))


def error_percentiles(errors: npt.ArrayLike, percentiles: Sequence[float] = DEFAULT_PERCENTILES) -> dict[str, float]:
    """Percentiles of the finite entries, keyed ``"p68"``, ``"p90"``, ... (``"p99.9"`` for
    non-integers); NaN values if there is no finite entry."""
    e = _finite("errors", errors)
    out: dict[str, float] = {}
    for p in percentiles:
        if not 0.0 <= float(p) <= 100.0:
            raise MetricsError(f"percentile {p!r} is outside [0, 100]")
        key = f"p{int(p)}" if float(p).is_integer() else f"p{p}"
        out[key] = float(np.percentile(e, float(p))) if e.size else float("nan")
    return out


def _quadratic_form(name_v: str, v: npt.ArrayLike, name_c: str, cov: npt.ArrayLike) -> FloatArray:
    vec = _as_matrix(name_v, v)
    c = np.asarray(cov, dtype=np.float64)
    n, d = vec.shape
    if c.shape != (n, d, d):
        raise MetricsError(f"{name_c} has shape {c.shape}, expected {(n, d, d)} to match {name_v} {vec.shape}")
    out = np.full(n, np.nan)
    ok = np.all(np.isfinite(vec), axis=1) & np.all(np.isfinite(c), axis=(1, 2))
    if np.any(ok):
        # Cholesky solve: fails loudly on a covariance that is not positive definite.
        try:
            chol = np.linalg.cholesky(c[ok])
        except np.linalg.LinAlgError as exc:
            raise MetricsError(f"{name_c} holds a matrix that is not positive definite") from exc
        w = np.linalg.solve(chol, vec[ok][..., None])[..., 0]
        out[ok] = np.sum(w * w, axis=1)
    return out


def nees(err: npt.ArrayLike, cov: npt.ArrayLike) -> FloatArray:
    """NEES_k = e_k^T P_k^-1 e_k, shape [N]; ``err`` [N, d], ``cov`` [N, d, d] (SPD).

    Rows with a NaN give NaN. chi-square(d) distributed for a consistent estimator.
    """
    return _quadratic_form("err", err, "cov", cov)


def nis(innovation: npt.ArrayLike, innovation_cov: npt.ArrayLike) -> FloatArray:
    """NIS_k = nu_k^T S_k^-1 nu_k, shape [N]; nu [N, d], S = H P_{k|k-1} H^T + R [N, d, d]."""
    return _quadratic_form("innovation", innovation, "innovation_cov", innovation_cov)


def nis_from_posterior(
    fix_xy: npt.ArrayLike, fix_cov: npt.ArrayLike, post_xy: npt.ArrayLike, post_cov_xy: npt.ArrayLike
) -> FloatArray:
    """Exact NIS of a Kalman update with H = [I_2 0] from what the bag holds (no prior).

    With A = H P^- H^T and S = A + R, the update gives H P^+ H^T = A S^-1 R and the
    post-fit residual e = z - H x^+ = R S^-1 nu, whose covariance is
    R - H P^+ H^T = R S^-1 R. Hence e^T (R - H P^+ H^T)^-1 e = nu^T S^-1 nu: the NIS
    follows from the fix z (``fix_xy`` [N, 2]), its covariance R (``fix_cov`` [N, 2, 2]) and
    the posterior position block (``post_xy`` [N, 2], ``post_cov_xy`` [N, 2, 2]). It is valid
    only where the posterior is the update with that fix (not where the update was skipped).
    Rows where R - H P^+ H^T is not positive definite (the fix was not used) give NaN.
    """
    z = _as_matrix("fix_xy", fix_xy, 2)
    x = _as_matrix("post_xy", post_xy, 2)
    r = np.asarray(fix_cov, dtype=np.float64)
    p = np.asarray(post_cov_xy, dtype=np.float64)
    n = z.shape[0]
    for name, arr in (("post_xy", x), ("fix_cov", r), ("post_cov_xy", p)):
        if arr.shape[0] != n:
            raise MetricsError(f"{name} has {arr.shape[0]} rows, fix_xy has {n}")
    if r.shape != (n, 2, 2) or p.shape != (n, 2, 2):
        raise MetricsError(f"fix_cov {r.shape} and post_cov_xy {p.shape} must both be {(n, 2, 2)}")
    resid_cov = r - p
    out = np.full(n, np.nan)
    for k in range(n):
        c = resid_cov[k]
        e = z[k] - x[k]
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(e))):
            continue
        try:
            chol = np.linalg.cholesky(0.5 * (c + c.T))
        except np.linalg.LinAlgError:
            continue
        w = np.linalg.solve(chol, e)
        out[k] = float(w @ w)
    return out


def chi2_band(dof: int, n_runs: int, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` interval of the AVERAGE of ``n_runs`` independent chi-square(dof)
    variables: (chi2.ppf((1-p)/2, n dof) / n, chi2.ppf((1+p)/2, n dof) / n)."""
    if int(dof) != dof or dof < 1:
        raise MetricsError(f"dof={dof!r} must be an int >= 1")
    if int(n_runs) != n_runs or n_runs < 1:
        raise MetricsError(f"n_runs={n_runs!r} must be an int >= 1")
    if not 0.0 < prob < 1.0:
        raise MetricsError(f"prob={prob!r} must be in (0, 1)")
    k = int(dof) * int(n_runs)
    lo = float(chi2.ppf((1.0 - prob) / 2.0, k)) / n_runs
    hi = float(chi2.ppf((1.0 + prob) / 2.0, k)) / n_runs
    return lo, hi


def empirical_cdf(errors: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(x, F): the finite errors sorted ascending and F_i = i / n, i = 1..n (right-continuous
    step function evaluated at its jumps)."""
    x = np.sort(_finite("errors", errors))
    n = x.size
    return x, np.arange(1, n + 1, dtype=np.float64) / max(n, 1)


def summary(errors: npt.ArrayLike, percentiles: Sequence[float] = DEFAULT_PERCENTILES) -> dict[str, Any]:
    """Statistics of one error set, as they appear in the JSON summary:
    ``n`` (finite entries used), ``n_missing`` (NaN entries), ``rmse_m``, ``mean_m``,
    ``median_m``, ``max_m`` and the percentiles ``p68_m``, ``p90_m``, ``p95_m``."""
    e_all = _as_vector("errors", errors)
    e = e_all[np.isfinite(e_all)]
    out: dict[str, Any] = {"n": int(e.size), "n_missing": int(e_all.size - e.size)}
    if e.size:
        out.update(rmse_m=rmse(e), mean_m=float(np.mean(e)), median_m=float(np.median(e)), max_m=float(np.max(e)))
    else:
        out.update(rmse_m=float("nan"), mean_m=float("nan"), median_m=float("nan"), max_m=float("nan"))
    out.update({f"{k}_m": v for k, v in error_percentiles(e, percentiles).items()})
    return out


def consistency_summary(values: npt.ArrayLike, dof: int, prob: float = 0.95) -> dict[str, Any]:
    """Average of NEES/NIS values (finite entries) with the chi-square band of that average
    (treating the n values as independent) and whether the average lies inside it."""
    v = _finite("values", values)
    out: dict[str, Any] = {"n": int(v.size), "dof": int(dof), "prob": float(prob)}
    if v.size == 0:
        out.update(mean=float("nan"), band=[float("nan"), float("nan")], inside=False)
        return out
    lo, hi = chi2_band(dof, int(v.size), prob)
    mean = float(np.mean(v))
    out.update(mean=mean, band=[lo, hi], inside=bool(lo <= mean <= hi))
    return out


__all__ = [
    "DEFAULT_PERCENTILES",
    "chi2_band",
    "consistency_summary",
    "empirical_cdf",
    "error_percentiles",
    "nees",
    "nis",
    "nis_from_posterior",
    "position_errors",
    "rmse",
    "summary",
]
