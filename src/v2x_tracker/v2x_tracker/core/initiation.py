"""Track initiation from fixes: the observability test and the constant-velocity confirmation
(docs/tracker.md, "Track initiation"; a choice the paper leaves open: its prior is given).

A first-fix start is fragile where the CRU is near the array's endfire (the lane ends of the
default scene): the lateral position is (almost) unobservable and some fixes land on the
mirrored side of the RSU (a +-u_x alias). Two tests, each optional:

- **Observable fix** (``init_max_std_m``): the fix's R_k is used in covariance form (the EECLB is
  well posed and not in information form, :func:`.eeclb.eeclb_detail`) and its largest standard
  deviation sqrt(lambda_max(R_k)) is at most ``init_max_std_m``. Other fixes are not used for
  the start (a tentative track is carried over them by prediction).
- **Confirmation** (``init_confirm_fixes`` = M >= 2): a tentative constant-velocity Kalman filter
  is started at the first observable fix, s = [z_1, 0, 0] with P = diag(R_1, V) (V the prior
  velocity covariance), and updated with the next observable fixes with their R_k (the same
  models as the track: :func:`.kalman.predict`, :func:`.kalman.update`). Under the model the
  innovations are independent with NIS ~ chi-square(2), so a fix is consistent with the
  tentative track when NIS <= chi2.ppf(p_G, dof) (p_G = ``gate_probability``). An inconsistent
  fix restarts the tentative track from itself (the newer fix may be the good one). After M
  consistent fixes in a row the track starts with the tentative filter's posterior: position
  from the latest fix (weighted with the prediction from the earlier ones), velocity from the
  fix differences. With a diffuse velocity prior and M = 2 this is exactly the snapshot
  formulas of the tracker (position z_2 with R_2, velocity (z_2 - z_1) / dt with covariance
  (R_1 + R_2) / dt^2 and cross term R_2 / dt); the tests check that limit.

A mirrored fix is ~2 |y| away from the previous fix (about 120 m at the lane end); with V =
400 (m/s)^2 and dt = 0.1 s the tentative prediction spreads sqrt(R + dt^2 V) ~ 2-3 m, so the
pair fails the test by orders of magnitude. Isolated aliases (the common case on the default
lane) therefore never start a track; M consecutive mutually consistent aliases would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt
from scipy.stats import chi2

from . import kalman
from .eeclb import SINGULAR_COVARIANCE_M2, EeclbResult
from .filters import Posterior, state_from_fix
from .measurement import Measurement

FloatArray = npt.NDArray[np.float64]


@lru_cache(maxsize=64)
def consistency_threshold(gate_probability: float, dof: int) -> float:
    """chi2.ppf(p_G, dof): the NIS bound of a consistent fix (cached: scipy's ppf is slow)."""
    return float(chi2.ppf(gate_probability, dof))


def largest_std_m(r_m2: FloatArray) -> float:
    """sqrt(lambda_max) of a symmetric 2x2 covariance [m] (closed form)."""
    (a, b), (_, d) = np.asarray(r_m2, dtype=np.float64).tolist()
    lam = 0.5 * (a + d) + math.hypot(0.5 * (a - d), b)
    return math.sqrt(max(lam, 0.0))


def observable(r_m2: FloatArray, eeclb_res: EeclbResult | None, max_std_m: float | None) -> tuple[bool, str]:
    """(the fix may start a track, why not) under the observability test (module docstring).

    ``max_std_m`` None: the test is off (every usable fix passes)."""
    if max_std_m is None:
        return True, ""
    if eeclb_res is not None and eeclb_res.information_form:
        return False, (f"fix not observable: R_k ill-conditioned (information form, {eeclb_res.reason or 'endfire'}), "
                       f"init_max_std_m={max_std_m:g} m needs covariance form")
    std = largest_std_m(r_m2)
    if not std <= max_std_m:
        return False, f"fix not observable: largest std {std:.3g} m > init_max_std_m={max_std_m:g} m"
    return True, ""


@dataclass(frozen=True, eq=False)
class Tentative:
    """The tentative track of the confirmation: its filter state at ``stamp_ns`` and the number
    of mutually consistent fixes it holds."""

    stamp_ns: int
    mean: FloatArray  # [4]
    covariance: FloatArray  # [4, 4]
    n_fixes: int


@dataclass(frozen=True, eq=False)
class ConfirmResult:
    """One confirmation step: the new tentative track, whether it was restarted from this fix
    (inconsistent), the NIS of the fix against the tentative prediction (None for a restart
    from nothing) with its dof and the bound, and the update form used."""

    tentative: Tentative
    restarted: bool
    nis: float | None
    nis_dof: int | None
    threshold: float
    form: str




def confirm(
    tentative: Tentative | None,
    stamp_ns: int,
    z_m: FloatArray,
    r_m2: FloatArray,
    information_m2inv: FloatArray | None,
    velocity_cov_m2ps2: FloatArray,
    *,
    sigma_a_mps2: float,
    predict_step_s: float,
    gate_probability: float,
) -> ConfirmResult:
    """Add one (observable) fix z [2] with R_k [2, 2] to the tentative track (module docstring).

    ``information_m2inv``: the EECLB's information Y when R_k is ill-conditioned (then the
    information-form update and its NIS over the observed subspace are used, as in the track);
    None for a covariance-form R_k. Raises ``numpy.linalg.LinAlgError`` if the update fails.
    """
    z = np.asarray(z_m, dtype=np.float64)
    if tentative is None:
        m, p = state_from_fix(z, r_m2, velocity_cov_m2ps2)
        return ConfirmResult(Tentative(int(stamp_ns), m, p, 1), False, None, None, math.nan, "")
    dt_s = (int(stamp_ns) - tentative.stamp_ns) / 1e9
    m_pred, p_pred = kalman.predict(tentative.mean, tentative.covariance, dt_s, sigma_a_mps2, predict_step_s)
    nis: float | None
    if information_m2inv is not None:
        m_post, p_post, _nu, nis, dof = kalman.update_information(
            m_pred, p_pred, z, information_m2inv, observed_variance_max_m2=SINGULAR_COVARIANCE_M2)
        form = "information"
    else:
        m_post, p_post, _nu, _s, nis = kalman.update(m_pred, p_pred, z, r_m2)
        dof, form = 2, "joseph"
    if nis is None or dof == 0:  # nothing observed: no test, not counted
        return ConfirmResult(tentative, False, None, None, math.nan, form)
    beta = consistency_threshold(float(gate_probability), int(dof))
    if not nis <= beta:
        m, p = state_from_fix(z, r_m2, velocity_cov_m2ps2)
        return ConfirmResult(Tentative(int(stamp_ns), m, p, 1), True, float(nis), int(dof), beta, form)
    return ConfirmResult(Tentative(int(stamp_ns), m_post, p_post, tentative.n_fixes + 1), False, float(nis), int(dof),
                         beta, form)


@dataclass(frozen=True, eq=False)
class Start:
    """One initiation step: ``posterior`` when the track starts (form ``first-fix``; NIS of the
    last fix against the tentative track after a confirmation), the tentative track carried to
    the next exchange, and why the track did not start ("" when it did)."""

    posterior: Posterior | None
    tentative: Tentative | None
    reason: str


@dataclass(frozen=True, eq=False)
class FixInitiator:
    """Starts a track from fixes (module docstring): the observability test when ``max_std_m``
    is set, the constant-velocity confirmation when ``n_fixes`` > 1; with neither, the plain
    first-fix start [z, 0, 0], diag(R_k, V)."""

    velocity_cov_m2ps2: FloatArray
    max_std_m: float | None = None
    n_fixes: int = 1
    sigma_a_mps2: float = 0.1
    predict_step_s: float = kalman.DEFAULT_STEP_S
    gate_probability: float = 0.99

    @property
    def tests(self) -> bool:
        return self.max_std_m is not None or self.n_fixes > 1

    def start(self, tentative: Tentative | None, stamp_ns: int, z_m: FloatArray, measurement: Measurement) -> Start:
        r_k = np.array(measurement.covariance_m2)
        plain = Posterior(*state_from_fix(z_m, r_k, self.velocity_cov_m2ps2), form="first-fix")
        if not self.tests:
            return Start(plain, None, "")
        ok, why = observable(r_k, measurement.eeclb, self.max_std_m)
        if not ok:
            return Start(None, tentative, f"initialising: {why}")
        if self.n_fixes == 1:
            return Start(plain, None, "")
        y_inf = np.array(measurement.information_m2inv) if measurement.information_form else None
        try:
            res = confirm(tentative, stamp_ns, z_m, r_k, y_inf, self.velocity_cov_m2ps2, sigma_a_mps2=self.sigma_a_mps2,
                          predict_step_s=self.predict_step_s, gate_probability=self.gate_probability)
        except np.linalg.LinAlgError as exc:
            return Start(None, None, f"initialising: tentative update failed ({exc}); tentative track dropped")
        n_ok, need = res.tentative.n_fixes, self.n_fixes
        if res.restarted:
            return Start(None, res.tentative, (
                f"initialising: fix inconsistent with the tentative track (NIS {res.nis:.3g} > {res.threshold:.3g}, "
                f"{res.nis_dof} dof); restarted from this fix, 1 of {need}"))
        if n_ok >= need:
            t = res.tentative
            return Start(Posterior(t.mean, t.covariance, "first-fix", nis=res.nis, nis_dof=res.nis_dof), None, "")
        if res.form and res.nis is None:  # Y observes no direction: not counted
            return Start(None, res.tentative,
                         f"initialising: fix observes no direction, {n_ok} of {need} consistent fixes")
        return Start(None, res.tentative, f"initialising: {n_ok} of {need} consistent fixes" + (
            f" (NIS {res.nis:.3g} <= {res.threshold:.3g})" if res.nis is not None else ""))
