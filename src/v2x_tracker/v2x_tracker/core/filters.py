"""State updaters: what the tracker does with a usable fix once it has a state (docs/tracker.md,
"Composition"; docs/conventions.md, "Tracking filter").

- :class:`KalmanFilter`: the Kalman update with the fix (v2x_tracker.core.kalman): the Joseph
  form with R_k, or the information form with Y_k when the covariance source flags R_k as
  ill-conditioned (P+ = (P^-1 + H^T Y H)^-1, m+ = m + P+ H^T Y (z - H m); exact where Y is
  singular, NIS over the observed subspace);
- :class:`SnapshotFilter` (BM3): the state is the fix itself, position z_k with covariance R_k,
  velocity (z_k - z_j) / (t_k - t_j) with covariance (R_k + R_j) / dt^2 and cross term R_k / dt
  from the previous fix j, or zero with the prior velocity covariance for the first fix;
- :class:`DeadReckoning` (BM4): measurements are never used.

Every updater has ``uses_fixes`` and ``update(predicted, stamp_ns, z, measurement, previous_fix)
-> Posterior``; the updaters hold no state (the tracker does).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from . import kalman
from .eeclb import SINGULAR_COVARIANCE_M2
from .measurement import Measurement

FloatArray = npt.NDArray[np.float64]
NS_PER_S = 1_000_000_000

#: (stamp_ns, z [2], R [2, 2]) of the last fix a snapshot was made from.
PreviousFix = tuple[int, FloatArray, FloatArray]


@dataclass(frozen=True, eq=False)
class Posterior:
    """The state after a measurement: mean [4], covariance [4, 4], the innovation [2] and its
    covariance [2, 2] (None in information form and for snapshots), NIS and its dof, the update
    form (``joseph`` | ``information`` | ``snapshot`` | ``first-fix``) and, for snapshots, the
    fix it was made from."""

    mean: FloatArray
    covariance: FloatArray
    form: str
    innovation: FloatArray | None = None
    innovation_covariance: FloatArray | None = None
    nis: float | None = None
    nis_dof: int | None = None
    previous_fix: PreviousFix | None = None


class StateUpdater(Protocol):
    @property
    def uses_fixes(self) -> bool: ...

    def update(self, predicted: tuple[FloatArray, FloatArray], stamp_ns: int, z: FloatArray,
               measurement: Measurement, previous_fix: PreviousFix | None) -> Posterior: ...


def state_from_fix(z: FloatArray, r_m2: FloatArray, velocity_cov_m2ps2: FloatArray) -> tuple[FloatArray, FloatArray]:
    """[z, 0, 0] with diag(R, V): a state from one fix (first-fix start, first snapshot)."""
    m = np.zeros(4)
    m[:2] = z
    p = np.zeros((4, 4))
    p[:2, :2] = r_m2
    p[2:, 2:] = velocity_cov_m2ps2
    return m, 0.5 * (p + p.T)


@dataclass(frozen=True)
class KalmanFilter:
    """Joseph update with R_k, information-form update with Y_k (module docstring)."""

    uses_fixes: bool = True

    def update(self, predicted: tuple[FloatArray, FloatArray], stamp_ns: int, z: FloatArray,
               measurement: Measurement, previous_fix: PreviousFix | None) -> Posterior:
        """Raises numpy.linalg.LinAlgError when the update is impossible (S singular, Y not PSD)."""
        m, p = predicted
        if measurement.information_form:
            m1, p1, nu, nis, dof = kalman.update_information(m, p, z, measurement.information_m2inv,
                                                             observed_variance_max_m2=SINGULAR_COVARIANCE_M2)
            return Posterior(m1, p1, "information", nu, None, nis, dof)
        m1, p1, nu, s_mat, nis = kalman.update(m, p, z, measurement.covariance_m2)
        return Posterior(m1, p1, "joseph", nu, s_mat, nis, 2)


@dataclass(frozen=True, eq=False)
class SnapshotFilter:
    """The fix as the state (module docstring); ``velocity_cov_m2ps2`` for the first fix."""

    velocity_cov_m2ps2: FloatArray
    uses_fixes: bool = True

    def update(self, predicted: tuple[FloatArray, FloatArray] | None, stamp_ns: int, z: FloatArray,
               measurement: Measurement, previous_fix: PreviousFix | None) -> Posterior:
        r_k = np.array(measurement.covariance_m2)
        m, p = state_from_fix(z, r_k, self.velocity_cov_m2ps2)
        if previous_fix is not None:
            t_prev, z_prev, r_prev = previous_fix
            dt = (stamp_ns - t_prev) / NS_PER_S
            m[2:] = (z - z_prev) / dt
            p[:2, 2:] = r_k / dt
            p[2:, :2] = r_k / dt
            p[2:, 2:] = (r_k + r_prev) / (dt * dt)
            p = 0.5 * (p + p.T)
        return Posterior(m, p, "snapshot", previous_fix=(stamp_ns, np.array(z, dtype=np.float64), r_k))


@dataclass(frozen=True)
class DeadReckoning:
    """Predictions only (module docstring)."""

    uses_fixes: bool = False

    def update(self, predicted: tuple[FloatArray, FloatArray], stamp_ns: int, z: FloatArray,
               measurement: Measurement, previous_fix: PreviousFix | None) -> Posterior:
        raise AssertionError("dead reckoning uses no measurement")  # the tracker never calls it
