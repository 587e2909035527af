"""The tracker: LoS identification -> position fix + R_k -> Kalman filter, one ``step`` per
exchange (paper Sec. III, docs/conventions.md, "Position fix, EECLB and gating" and "Tracking
filter"). Push-style like Stone Soup's trackers:
``step(stamp_ns, dl, ul) -> TrackStep``; the components are the pure functions of
:mod:`.identify`, :mod:`.fix`, :mod:`.eeclb` and :mod:`.kalman`.

Covariance modes (``TrackerParams.covariance_mode``):
- ``eeclb-los`` / ``eeclb-nlos``: R_k from :func:`.eeclb.eeclb_detail` at the estimated paths and
  the predicted position (at the fix itself when there is no prediction yet, first-fix prior);
- ``eeclb-joint``: the same with the DL's resolution cell completed by the UL's in-cell paths and,
  for a DL tied to the UL (the joint DL estimate), the joint model's two-step covariance;
  ``eeclb-joint-cell``: the completed cell for a tied DL too (docs/tracker.md, "Why R was
  optimistic, cause by cause", point 4);
- ``fixed``: a given R (the paper's BM2, stationary MSE);
- ``per-exchange``: a given R_k indexed by ``exchange_index`` (BM1, non-stationary MSE);
- ``snapshot`` (BM3): the track is the fix itself: position from the fix with covariance R
  (EECLB-LOS evaluated at the fix), velocity from the difference of consecutive fixes
  (z_k - z_j) / (t_k - t_j) with covariance (R_k + R_j) / dt^2 and cross term R_k / dt, or zero
  with the prior velocity variance for the first fix; without a fix the snapshot state is
  extrapolated by the motion model (``updated=False``);
- ``dead-reckoning`` (BM4): predictions from the prior only; the fix (with EECLB-LOS) is still
  produced for scoring, never used.

Prior: ``parameters`` (prior_mean, prior_covariance; valid at ``prior_stamp_ns``, or at the
first step's stamp when that is None, so the first step is an update without prediction), or
``first-fix``: the state starts at the first fix ([x, y, 0, 0], covariance diag(R_k, v I)
with v the prior velocity variance) and no track exists before it (``track`` is None).

Track initiation (:mod:`.initiation`, off by default): with ``init_max_std_m`` and/or
``init_confirm_fixes`` > 1 a start from fixes waits for a fix whose R_k is in covariance form
with a small enough largest std, and for M fixes consistent with constant velocity (a
tentative Kalman filter, chi-square at ``gate_probability``); the start state is that filter's
posterior. Re-initialisation (``reinit_after_misses`` = N > 0): after N consecutive exchanges
without an update because no pair was in the gate or the EECLB was ill-posed, the track is
dropped (``TrackStep.reinitialised``) and initiation starts again with the next exchange.

Update form: the Joseph update with R_k (:func:`.kalman.update`), or, when the EECLB flags R_k
as ill-conditioned (``EeclbResult.information_form``, criterion in :func:`.eeclb.eeclb_detail`:
cond(R_k) > 1e8 or a variance > 1e6 m^2, typically the CRU near the array's endfire), the
information-form update with the EECLB's information Y (:func:`.kalman.update_information`): the
fix's range is used and the lateral direction it does not observe keeps the prior. ``TrackStep``
reports the form, the information used and the NIS with its dof (over the observed subspace).
A gated pair inside the gate is used whatever the conditioning of its EECLB.

Iterated update (``relinearise_updates`` = n > 0, with an EECLB source): the EECLB depends on
the position it is evaluated at; after the update with the EECLB at the prediction it is
evaluated again at the posterior (x, y, antenna height) and the update is made again from the
prediction with it, n times (an iterated Kalman update whose measurement is linear, H = [I_2 0],
and whose R_k depends on the state; docs/tracker.md, "Linearisation point"). The published fix
carries the R_k of the last update; a re-evaluation that is ill-posed keeps the previous one. In ``snapshot`` mode
and for a first-fix start the state covariance takes the published R_k, whose unobserved
variance is capped at 1e6 m^2 (finite, SPD).

Time comes only from the stamps: a stamp <= the last processed one raises
:class:`~v2x_tracker.errors.StampError` before any state changes. NaN paths are dropped and
counted. The same inputs give bit-identical outputs (no randomness, no clock).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.schema import Kind, setting
from v2x_msgs_py.types import Link, PathSet, PositionFix, SystemConfig, TrackEstimate

from ..errors import StampError, TrackerError
from . import kalman
from .deletion import MissCounter
from .eeclb import ANGLES_AT, EeclbMode, EeclbResult
from .filters import DeadReckoning, KalmanFilter, Posterior, PreviousFix, SnapshotFilter, StateUpdater
from .fix import position_fix
from .identify import DEFAULT_GATE_FLOOR_STD, SELECTIONS, Identification, identify_los
from .initiation import FixInitiator, Tentative
from .measurement import CovarianceSource, EeclbCovariance, GivenCovariance, Measurement

FloatArray = npt.NDArray[np.float64]

IDENTIFICATIONS = ("earliest", "gated")
COVARIANCE_MODES = ("eeclb-los", "eeclb-nlos", "eeclb-joint", "eeclb-joint-cell", "fixed", "per-exchange", "snapshot",
                    "dead-reckoning")
PRIORS = ("parameters", "first-fix")
NS_PER_S = 1_000_000_000


def _spd(name: str, value: Any, shape: tuple[int, ...]) -> FloatArray:
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise TrackerError(f"{name}={value!r} is not numeric") from exc
    if arr.shape != shape:
        raise TrackerError(f"{name} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise TrackerError(f"{name} holds non-finite values: {arr.tolist()}")
    mats = arr.reshape(-1, shape[-2], shape[-1])
    for k, mat in enumerate(mats):
        where = f"{name}[{k}]" if arr.ndim == 3 else name
        if not np.allclose(mat, mat.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.max(np.abs(mat))))):
            raise TrackerError(f"{where}={mat.tolist()} is not symmetric")
        if np.linalg.eigvalsh(0.5 * (mat + mat.T))[0] <= 0.0:
            raise TrackerError(f"{where}={mat.tolist()} is not positive definite")
    arr = 0.5 * (arr + np.swapaxes(arr, -1, -2))
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class TrackerParams:
    """Tracker configuration (validated; errors name the field).

    identification: ``earliest`` | ``gated``; covariance_mode: see module docstring;
    sigma_a_mps2 [m/s^2]: acceleration noise std; predict_step_s [s]: the maximum prediction
    step T; gate_probability: p_G of beta = chi2.ppf(p_G, 3); gate_floor_std: (range m, az rad,
    el rad) floor of the gate covariance (identify module); gate_selection: the rule among the
    pairs in the gate, ``earliest`` (LoS first, the default) | ``nearest-range`` (the paper);
    gate_aliases: UL directions folded modulo the grating period toward the prediction in the
    gate, an aliased candidate used with its folded direction and no information across the
    aliased axis (identify module, "Aliases"; False: the paper's gate);
    fixed_covariance_m2 [2, 2] [m^2];
    per_exchange_covariance_m2 [K, 2, 2] [m^2]; antenna_height_m [m]: the known height;
    prior: ``parameters`` | ``first-fix``; prior_mean [4] [m, m, m/s, m/s]; prior_covariance
    [4, 4]; prior_stamp_ns: stamp of the prior (None = the first step's stamp);
    first_fix_velocity_variance_m2ps2 [(m/s)^2]: velocity variance of a first-fix start (and of
    the first snapshot) when prior_covariance is None; noise_variance_w [W]: the EECLB's noise
    variance (None = cfg.noise_variance_w).

    Track initiation and re-initialisation (module docstring, :mod:`.initiation`; the defaults
    switch them off and reproduce the plain first-fix start): init_max_std_m [m] or None: a
    fix starts a track only if its R_k is in covariance form with sqrt(lambda_max) <= this;
    init_confirm_fixes [1] >= 1: number of mutually consistent (constant-velocity, chi-square at
    gate_probability) fixes needed to start; reinit_after_misses [1] >= 0: drop the track after
    this many consecutive exchanges without an update because no pair was in the gate or the
    EECLB was ill-posed, and initiate again (0 = never).

    The field metadata (unit, range, description, and the node default where tracker_node's
    differs) is the schema of tracker_node's parameters and of the parameter file's tracker
    section (docs/parameters.md); per_exchange_covariance_m2 and prior_stamp_ns are set by
    code only.
    """

    identification: str = setting("earliest",
                                  "LoS identification (gated: the gate (q - q_pred)^T U_k^-1 (q - q_pred) <= beta)",
                                  choices=IDENTIFICATIONS, ros_default="gated", group="identification")
    covariance_mode: str = setting(
        "eeclb-los", "measurement covariance R_k (module docstring; the node refuses per-exchange)",
        choices=COVARIANCE_MODES, group="covariance",
    )
    sigma_a_mps2: float = setting(0.1, "acceleration noise std sigma_a", unit="m/s^2", lo=1e-6, hi=100.0,
                                  group="motion")
    predict_step_s: float = setting(0.01, "maximum prediction step T", unit="s", lo=1e-4, hi=1.0, group="motion")
    gate_probability: float = setting(0.99, "gate probability p_G, beta = chi2.ppf(p_G, 3)", unit="1", lo=0.5,
                                      hi=0.999999, group="gate")
    gate_floor_std: tuple[float, float, float] = setting(
        DEFAULT_GATE_FLOOR_STD, "floor of the gate covariance, std of [range, azimuth, elevation]",
        unit="m, rad, rad", length=3, lo=0.0, lo_open=True, group="gate",
    )
    gate_selection: str = setting(
        "earliest", "rule among the pairs in the gate: earliest (LoS first: the shortest pair) or nearest-range "
        "(the paper)", choices=SELECTIONS, group="gate",
    )
    gate_aliases: bool = setting(
        True, "fold the UL directions modulo their grating period toward the prediction; an aliased pair gives "
        "its range only and counts as a miss (docs/tracker.md, Lock)", group="gate",
    )
    fixed_covariance_m2: Any = setting(
        None, "R of covariance_mode fixed, row-major 2x2", unit="m^2", kind=Kind.FLOATS, shape=(2, 2),
        ros_default=[1.0, 0.0, 0.0, 1.0], when=("covariance_mode", "fixed"), group="covariance",
    )
    eeclb_angles: str = setting(
        "estimate", "where the EECLB's angular derivatives are taken: estimate (the paper's plug-in) or position "
        "(the angles of the position it is evaluated at, the prediction; docs/tracker.md, Linearisation point)",
        choices=ANGLES_AT, group="covariance",
    )
    relinearise_updates: int = setting(
        0, "iterated update: evaluate the EECLB again at the posterior and update again from the prediction, "
        "this many times (docs/tracker.md, Linearisation point); 0 = the EECLB at the prediction only",
        unit="1", lo=0, hi=10, group="covariance",
    )
    per_exchange_covariance_m2: Any = None
    antenna_height_m: float = setting(1.5, "known CRU antenna height", unit="m", lo=-100.0, hi=1000.0,
                                      group="geometry")
    prior: str = setting("parameters", "prior: parameters (prior_mean, prior_covariance) or first-fix",
                         choices=PRIORS, ros_default="first-fix", group="prior")
    prior_mean: Any = setting(
        None, "prior mean [x, y, vx, vy]", unit="m, m, m/s, m/s", kind=Kind.FLOATS, length=4,
        ros_default=[0.0, 0.0, 0.0, 0.0], when=("prior", "parameters"), group="prior",
    )
    prior_covariance: Any = setting(
        None, "prior covariance (a parameter file gives its diagonal)", unit="m^2, m^2, (m/s)^2, (m/s)^2",
        kind=Kind.FLOATS, length=4, codec="diagonal", lo=0.0, lo_open=True, ros_name="prior_covariance_diag",
        ros_default=[1.0, 1.0, 1.0, 1.0], when=("prior", "parameters"), group="prior",
    )
    prior_stamp_ns: int | None = None
    first_fix_velocity_variance_m2ps2: float = setting(
        400.0, "velocity variance of a first-fix start (zero velocity)", unit="(m/s)^2", lo=1e-6, hi=1e6,
        group="initiation",
    )
    noise_variance_w: float | None = setting(
        None, "the EECLB's noise variance per entry; 0 = the link budget's (SystemConfig)", unit="W", lo=0.0,
        lo_open=True, hi=1.0, none_as=0.0,
        group="covariance",
    )
    init_max_std_m: float | None = setting(
        None, "a fix may start the track only if its R_k is in covariance form with largest std <= this "
        "(docs/tracker.md, Track initiation); 0 = off", unit="m", lo=0.0, lo_open=True, hi=1e6, none_as=0.0,
        group="initiation",
    )
    init_confirm_fixes: int = setting(
        1, "consecutive observable fixes consistent with constant velocity (chi-square at gate_probability) "
        "needed to start the track; 1 = the first (observable) fix", unit="1", lo=1, hi=100, group="initiation",
    )
    reinit_after_misses: int = setting(
        0, "drop the track and initiate again after this many consecutive exchanges without an update because "
        "no pair was in the gate or the EECLB was ill-posed; 0 = never", unit="1", lo=0, hi=1000000,
        group="initiation",
    )

    def __post_init__(self) -> None:
        def choice(name: str, options: tuple[str, ...]) -> None:
            if getattr(self, name) not in options:
                raise TrackerError(f"{name}={getattr(self, name)!r} must be one of {list(options)}")

        def positive(name: str, *, upper: float = math.inf) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 < float(v) < upper):
                raise TrackerError(f"{name}={v!r} must be a number in (0, {upper})")
            object.__setattr__(self, name, float(v))

        choice("identification", IDENTIFICATIONS)
        choice("gate_selection", SELECTIONS)
        if not isinstance(self.gate_aliases, (bool, np.bool_)):
            raise TrackerError(f"gate_aliases={self.gate_aliases!r} must be a bool")
        object.__setattr__(self, "gate_aliases", bool(self.gate_aliases))
        choice("covariance_mode", COVARIANCE_MODES)
        choice("eeclb_angles", ANGLES_AT)
        choice("prior", PRIORS)
        positive("sigma_a_mps2")
        positive("predict_step_s")
        positive("gate_probability", upper=1.0)
        positive("first_fix_velocity_variance_m2ps2")
        h = self.antenna_height_m
        if isinstance(h, bool) or not isinstance(h, (int, float)) or not math.isfinite(h):
            raise TrackerError(f"antenna_height_m={h!r} must be a finite number")
        object.__setattr__(self, "antenna_height_m", float(h))
        floor = tuple(float(v) for v in np.asarray(self.gate_floor_std, dtype=np.float64).ravel())
        if len(floor) != 3 or not all(math.isfinite(v) and v > 0 for v in floor):
            raise TrackerError(f"gate_floor_std={self.gate_floor_std!r} must be three positive numbers")
        object.__setattr__(self, "gate_floor_std", floor)
        if self.noise_variance_w is not None:
            positive("noise_variance_w")
        if self.init_max_std_m is not None:
            positive("init_max_std_m")
        for name, lo in (("init_confirm_fixes", 1), ("reinit_after_misses", 0), ("relinearise_updates", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise TrackerError(f"{name}={v!r} must be an int >= {lo}")
            object.__setattr__(self, name, int(v))
        if self.prior_stamp_ns is not None and (
            isinstance(self.prior_stamp_ns, bool) or not isinstance(self.prior_stamp_ns, (int, np.integer))
            or self.prior_stamp_ns < 0
        ):
            raise TrackerError(f"prior_stamp_ns={self.prior_stamp_ns!r} must be a non-negative int or None")
        if self.fixed_covariance_m2 is not None or self.covariance_mode == "fixed":
            if self.fixed_covariance_m2 is None:
                raise TrackerError("fixed_covariance_m2=None but covariance_mode='fixed' needs a 2x2 covariance")
            fixed = _spd("fixed_covariance_m2", self.fixed_covariance_m2, (2, 2))
            object.__setattr__(self, "fixed_covariance_m2", fixed)
        if self.per_exchange_covariance_m2 is not None or self.covariance_mode == "per-exchange":
            if self.per_exchange_covariance_m2 is None:
                raise TrackerError(
                    "per_exchange_covariance_m2=None but covariance_mode='per-exchange' needs a [K, 2, 2] array"
                )
            arr = np.asarray(self.per_exchange_covariance_m2, dtype=np.float64)
            k = arr.shape[0] if arr.ndim == 3 else -1
            if k < 1:
                raise TrackerError(f"per_exchange_covariance_m2 has shape {arr.shape}, expected [K, 2, 2], K >= 1")
            object.__setattr__(self, "per_exchange_covariance_m2",
                               _spd("per_exchange_covariance_m2", arr, (k, 2, 2)))
        if self.prior_mean is not None or self.prior == "parameters":
            if self.prior_mean is None:
                raise TrackerError("prior_mean=None but prior='parameters' needs a mean [4]")
            mean = np.array(self.prior_mean, dtype=np.float64, copy=True)
            if mean.shape != (4,) or not np.all(np.isfinite(mean)):
                raise TrackerError(f"prior_mean={self.prior_mean!r} must be 4 finite numbers [x, y, vx, vy]")
            mean.setflags(write=False)
            object.__setattr__(self, "prior_mean", mean)
        if self.prior_covariance is not None or self.prior == "parameters":
            if self.prior_covariance is None:
                raise TrackerError("prior_covariance=None but prior='parameters' needs a 4x4 covariance")
            object.__setattr__(self, "prior_covariance", _spd("prior_covariance", self.prior_covariance, (4, 4)))

    @property
    def initiation_tests(self) -> bool:
        """A start from fixes waits for an observable and/or confirmed fix (:mod:`.initiation`)."""
        return self.init_max_std_m is not None or self.init_confirm_fixes > 1

    def velocity_prior_m2ps2(self) -> FloatArray:
        """Velocity covariance [2, 2] used by a first-fix start and the first snapshot."""
        if self.prior_covariance is not None:
            return np.array(self.prior_covariance[2:, 2:])
        return self.first_fix_velocity_variance_m2ps2 * np.eye(2)

    def initiation_velocity_m2ps2(self) -> FloatArray:
        """Velocity covariance [2, 2] about zero of a start from fixes (:mod:`.initiation`): that of
        a first-fix start; with ``prior='parameters'`` (a re-initialisation) the prior covariance
        describes the spread about ``prior_mean``, not about zero, so
        ``first_fix_velocity_variance_m2ps2`` is used."""
        if self.prior == "parameters":
            return self.first_fix_velocity_variance_m2ps2 * np.eye(2)
        return self.velocity_prior_m2ps2()


@dataclass(frozen=True, eq=False)
class TrackStep:
    """Everything one exchange produced.

    fix: the identified position fix with R_k (None without a LoS pair); track: the
    posterior, or the prediction (``updated=False``) when the update was skipped, or None
    before a first-fix start; identification; nis: nu^T S^-1 nu of the update (None when
    skipped; over the observed subspace in information form, see ``nis_dof``); skipped_reason:
    "" if the measurement was used; predicted: (m_{k|k-1}, P_{k|k-1}) or None; n_dropped_dl /
    n_dropped_ul: NaN paths dropped; innovation [2] and innovation_covariance [2, 2] of the
    update (H P H^T + R_k; None in information form, where R_k = Y^-1 does not exist and the NIS
    is taken over the observed subspace, see ``nis_dof``); eeclb: the EECLB
    details (None in fixed and per-exchange modes); fix_position_3d_m: the un-projected 3-D fix
    (the published fix has z at the antenna height); update_form: how the measurement was used:
    ``joseph`` (Kalman update with R_k), ``information`` (information-form update with Y, R_k
    ill-conditioned, see :func:`.eeclb.eeclb_detail`), ``snapshot`` / ``first-fix`` (the state
    set from the fix), or "" (not used); information_m2inv [2, 2] [1/m^2]: the measurement
    information used (the EECLB's Y, R_k^-1 in fixed and per-exchange modes; in snapshot and
    first-fix steps the EECLB's Y, while the state covariance takes the capped R_k; None when no
    measurement was used); nis_dof: degrees of freedom of ``nis`` (2 for a Joseph update, the
    dimension of the observed subspace in information form, :func:`.kalman.update_information`; None
    without NIS).

    Initiation (:mod:`.initiation`): while there is no track, ``init_fixes`` is the number of
    mutually consistent observable fixes of the tentative track (0 without one) and
    ``skipped_reason`` starts with "initialising:" and names the test that failed and its value;
    the step that starts the track has ``update_form="first-fix"`` and, after a confirmation,
    the NIS of the last fix against the tentative track. ``consecutive_misses``: exchanges in a
    row without an update because no pair was in the gate or the EECLB was ill-posed, or with an
    aliased pair (0 after a plain update); ``reinitialised``: this step dropped the track after
    ``reinit_after_misses`` such misses (``track`` None; initiation starts again with the next
    exchange).
    """

    stamp_ns: int
    fix: PositionFix | None
    track: TrackEstimate | None
    identification: Identification
    nis: float | None
    skipped_reason: str
    predicted: tuple[FloatArray, FloatArray] | None
    n_dropped_dl: int = 0
    n_dropped_ul: int = 0
    innovation: FloatArray | None = None
    innovation_covariance: FloatArray | None = None
    eeclb: EeclbResult | None = None
    fix_position_3d_m: FloatArray | None = None
    exchange_index: int = -1
    extra: dict[str, str] = field(default_factory=dict)
    update_form: str = ""
    information_m2inv: FloatArray | None = None
    nis_dof: int | None = None
    reinitialised: bool = False
    consecutive_misses: int = 0
    init_fixes: int = 0

    @property
    def updated(self) -> bool:
        return self.skipped_reason == ""


def _frozen(arr: npt.ArrayLike) -> FloatArray:
    """A read-only float64 copy (what the shared types store)."""
    out = np.array(arr, dtype=np.float64)
    out.setflags(write=False)
    return out


def _all_finite(*arrays: npt.NDArray[Any]) -> bool:
    """Every entry of every array finite: a finite sum implies finite entries (a non-finite or
    overflowing sum returns False and sends the caller to the validating path, which decides).
    For small arrays the Python sum of the entries is cheaper than any numpy reduction."""
    return all(cmath.isfinite(sum(a.ravel().tolist())) for a in arrays)


def _track_estimate(stamp_ns: int, m: FloatArray, p: FloatArray, height_m: float, updated: bool) -> TrackEstimate:
    """TrackEstimate of the tracker's own (m, P): P is exactly symmetric by construction
    (every producer symmetrises it, 0.5 (P + P^T)); finiteness is checked, and anything
    unusual goes through the validating constructor (which raises as before)."""
    if m.shape == (4,) and p.shape == (4, 4) and _all_finite(m, p):
        return TrackEstimate.unchecked(stamp_ns, _frozen(m), _frozen(p), float(height_m), updated)
    return TrackEstimate(stamp_ns, m, p, height_m, updated)


def _position_fix(stamp_ns: int, position_m: FloatArray, cov_m2: FloatArray, dl_index: int, ul_index: int,
                  label: str) -> PositionFix:
    """PositionFix of the tracker's own fix and R_k (R_k symmetric by construction: the EECLB
    builds it from one off-diagonal value, the fixed / per-exchange R were symmetrised by
    TrackerParams); non-finite values go through the validating constructor."""
    if cov_m2.shape == (2, 2) and _all_finite(position_m, cov_m2) and cov_m2[0, 1] == cov_m2[1, 0]:
        return PositionFix.unchecked(stamp_ns, _frozen(position_m), _frozen(cov_m2), dl_index, ul_index, label)
    return PositionFix(stamp_ns, position_m, cov_m2, dl_index, ul_index, label)


def _drop_nonfinite(paths: PathSet | None) -> tuple[PathSet | None, int, npt.NDArray[np.intp] | None]:
    """(finite paths, number dropped, original index of each kept path or None if none dropped)."""
    if paths is None:
        return None, 0, None
    if _all_finite(paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain):  # no NaN path (common)
        return paths, 0, None
    mask = paths.finite_mask()
    n_bad = int(mask.shape[0] - np.count_nonzero(mask))
    if n_bad == 0:
        return paths, 0, None
    keep = np.flatnonzero(mask)
    return paths.subset(keep), n_bad, keep


@dataclass(frozen=True, eq=False)
class Components:
    """The tracker as a composition (docs/tracker.md, "Composition"): the predictor's motion
    model (sigma_a, T), the LoS identification (method, gate, selection rule), the covariance
    source (:mod:`.measurement`), the state updater (:mod:`.filters`), the initiator
    (:mod:`.initiation`) and the re-initialisation policy (:mod:`.deletion`)."""

    sigma_a_mps2: float
    predict_step_s: float
    identification: str
    gate_probability: float
    gate_floor_std: tuple[float, float, float]
    selection: str
    fold_aliases: bool
    covariance: CovarianceSource
    updater: StateUpdater
    initiator: FixInitiator
    deletion: MissCounter
    relinearise: int = 0


def build_components(cfg: SystemConfig, params: TrackerParams) -> Components:
    """The components of ``params`` (module docstring: which covariance mode is which)."""
    mode = params.covariance_mode
    covariance: CovarianceSource
    if mode == "fixed":
        covariance = GivenCovariance(np.array(params.fixed_covariance_m2), "fixed")
    elif mode == "per-exchange":
        covariance = GivenCovariance(np.array(params.per_exchange_covariance_m2), "per-exchange")
    else:
        eeclb_mode: EeclbMode = {"eeclb-nlos": "nlos", "eeclb-joint": "joint", "eeclb-joint-cell": "joint-cell"}.get(
            mode, "los")  # type: ignore[assignment]
        covariance = EeclbCovariance(cfg, eeclb_mode, params.noise_variance_w, params.eeclb_angles)  # type: ignore[arg-type]
    updater: StateUpdater
    if mode == "snapshot":
        updater = SnapshotFilter(params.velocity_prior_m2ps2())
    elif mode == "dead-reckoning":
        updater = DeadReckoning()
    else:
        updater = KalmanFilter()
    initiator = FixInitiator(params.initiation_velocity_m2ps2(), params.init_max_std_m, params.init_confirm_fixes,
                             params.sigma_a_mps2, params.predict_step_s, params.gate_probability)
    return Components(params.sigma_a_mps2, params.predict_step_s, params.identification, params.gate_probability,
                      params.gate_floor_std, params.gate_selection, params.gate_aliases, covariance, updater,
                      initiator, MissCounter(params.reinit_after_misses), params.relinearise_updates)


class Tracker:
    """Predict -> identify -> fix -> covariance -> update, with initiation and re-initialisation,
    as a composition of components (:func:`build_components`; module docstring)."""

    def __init__(self, cfg: SystemConfig, params: TrackerParams) -> None:
        if not isinstance(cfg, SystemConfig):
            raise TrackerError(f"cfg={cfg!r} must be a SystemConfig")
        if not isinstance(params, TrackerParams):
            raise TrackerError(f"params={params!r} must be TrackerParams")
        self.cfg = cfg
        self.params = params
        self.components = build_components(cfg, params)
        self._stamp: int | None = None
        self._m: FloatArray | None = None
        self._p: FloatArray | None = None
        self._prev_fix: PreviousFix | None = None
        self._tentative: Tentative | None = None
        self._misses = 0
        self._dropped = False  # the track was dropped (re-initialisation), no state since
        if params.prior == "parameters":
            self._m = np.array(params.prior_mean, dtype=np.float64)
            self._p = np.array(params.prior_covariance, dtype=np.float64)
            self._stamp = params.prior_stamp_ns

    # ------------------------------------------------------------------ queries
    @property
    def last_stamp_ns(self) -> int | None:
        return self._stamp

    @property
    def state(self) -> tuple[FloatArray, FloatArray] | None:
        """(m [4], P [4, 4]) of the last estimate (copies), None before a first-fix start."""
        if self._m is None or self._p is None:
            return None
        return self._m.copy(), self._p.copy()

    def _check_stamp(self, stamp_ns: int) -> None:
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)) or stamp_ns < 0:
            raise TrackerError(f"stamp_ns={stamp_ns!r} must be a non-negative int of nanoseconds")
        if self._stamp is not None and stamp_ns <= self._stamp:
            raise StampError(f"stamp_ns={int(stamp_ns)} is not after the last processed stamp {self._stamp}")

    def _predict(self, stamp_ns: int) -> tuple[FloatArray, FloatArray] | None:
        if self._m is None or self._p is None:
            return None
        if self._stamp is None:
            return self._m.copy(), self._p.copy()
        dt_s = (int(stamp_ns) - self._stamp) / NS_PER_S
        c = self.components
        return kalman.predict(self._m, self._p, dt_s, c.sigma_a_mps2, c.predict_step_s)

    def predict_to(self, stamp_ns: int) -> TrackEstimate:
        """The prediction at ``stamp_ns`` (>= the last stamp) from the last estimate; no state
        change (for the optional 1/T predictions between exchanges)."""
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)) or stamp_ns < 0:
            raise TrackerError(f"stamp_ns={stamp_ns!r} must be a non-negative int of nanoseconds")
        if self._stamp is not None and stamp_ns < self._stamp:
            raise StampError(f"stamp_ns={int(stamp_ns)} is before the last processed stamp {self._stamp}")
        pred = self._predict(stamp_ns) if self._stamp != stamp_ns else self.state
        if pred is None:
            raise TrackerError("predict_to: no state yet (prior='first-fix' and no fix so far)")
        return TrackEstimate(int(stamp_ns), pred[0], pred[1], self.params.antenna_height_m, False)

    # ------------------------------------------------------------------ step
    def _check_inputs(self, stamp_ns: int, dl: PathSet | None, ul: PathSet | None, exchange_index: int) -> None:
        for name, paths, link in (("dl", dl, Link.DL), ("ul", ul, Link.UL)):
            if paths is None:
                continue
            if not isinstance(paths, PathSet) or paths.link is not link:
                got = paths.link.value if isinstance(paths, PathSet) else type(paths).__name__
                raise TrackerError(f"{name} must be a {link.value!r} PathSet, got {got!r}")
            if paths.stamp_ns != stamp_ns:
                raise TrackerError(f"{name}.stamp_ns={paths.stamp_ns} differs from stamp_ns={stamp_ns}")
        if self.params.covariance_mode == "per-exchange":
            k = self.params.per_exchange_covariance_m2.shape[0]
            if isinstance(exchange_index, bool) or not 0 <= exchange_index < k:
                raise TrackerError(f"exchange_index={exchange_index!r} outside [0, {k}) of per_exchange_covariance_m2")

    def step(
        self, stamp_ns: int, dl: PathSet | None, ul: PathSet | None, *, exchange_index: int = -1
    ) -> TrackStep:
        """Process one exchange (module docstring). ``dl``/``ul`` may be None (link missing:
        skipped update, the track is the prediction)."""
        self._check_stamp(stamp_ns)
        stamp_ns = int(stamp_ns)
        self._check_inputs(stamp_ns, dl, ul, exchange_index)
        c, h = self.components, self.params.antenna_height_m
        snapshot = isinstance(c.updater, SnapshotFilter)

        # Predict, identify, fix and covariance.
        dl_f, n_bad_dl, dl_keep = _drop_nonfinite(dl)
        ul_f, n_bad_ul, ul_keep = _drop_nonfinite(ul)
        predicted = self._predict(stamp_ns)
        if dl_f is None or ul_f is None:
            which = "DL" if dl_f is None else "UL"
            ident = Identification(None, None, 0, math.nan, False, f"{which} link missing", c.identification)
        else:
            ident = identify_los(dl_f, ul_f, method=c.identification, prediction=predicted, cfg=self.cfg,  # type: ignore[arg-type]
                                 gate_probability=c.gate_probability, antenna_height_m=h,
                                 gate_floor_std=c.gate_floor_std, selection=c.selection,  # type: ignore[arg-type]
                                 fold_aliases=c.fold_aliases)
        fix: PositionFix | None = None
        meas: Measurement | None = None
        fix3: FloatArray | None = None
        if ident.found and dl_f is not None and ul_f is not None:
            assert ident.dl_index is not None and ident.ul_index is not None
            az, el = ((ident.folded_azimuth_rad, ident.folded_elevation_rad) if ident.aliased
                      else (ul_f.azimuth_rad[ident.ul_index], ul_f.elevation_rad[ident.ul_index]))
            fix3 = position_fix(dl_f.delay_s[ident.dl_index], ul_f.delay_s[ident.ul_index], az, el, self.cfg)
            at_m = fix3 if snapshot or predicted is None else predicted[0]  # no prediction: at the fix
            meas = c.covariance.measure(dl_f, ul_f, ident, np.array([at_m[0], at_m[1], h]), exchange_index)
            # Map the original (pre-drop) indices back for the published fix.
            dl_idx = ident.dl_index if dl_keep is None else int(dl_keep[ident.dl_index])
            ul_idx = ident.ul_index if ul_keep is None else int(ul_keep[ident.ul_index])
            fix = _position_fix(stamp_ns, np.array([fix3[0], fix3[1], h]), meas.covariance_m2, dl_idx, ul_idx,
                                meas.label)
        usable = fix is not None and meas is not None and meas.usable

        # Update: initiation without a state, the updater with one.
        post: Posterior | None = None
        reason = ""
        new_tentative = self._tentative
        new_prev_fix = self._prev_fix
        if not usable:
            reason = ("dead reckoning (measurements not used)" if predicted is not None and not c.updater.uses_fixes
                      else (meas.reason if meas is not None and meas.reason else ident.reason) or "no fix")
        else:
            assert fix is not None and meas is not None
            z = fix.position_m[:2]
            if predicted is None and not snapshot:
                start = c.initiator.start(self._tentative, stamp_ns, z, meas)
                post, new_tentative, reason = start.posterior, start.tentative, start.reason
            elif not c.updater.uses_fixes:
                reason = "dead reckoning (measurements not used)"
            elif snapshot:
                post = c.updater.update(predicted, stamp_ns, z, meas, self._prev_fix)  # type: ignore[arg-type]
                new_prev_fix = post.previous_fix
            else:
                assert predicted is not None
                try:
                    post = c.updater.update(predicted, stamp_ns, z, meas, self._prev_fix)
                    first = meas
                    for _ in range(c.relinearise):  # iterated update (module docstring)
                        # a source that does not depend on the position has no at_position
                        again = None if meas.at_position is None else meas.at_position(
                            np.array([post.mean[0], post.mean[1], h]))
                        if again is None or not again.usable:
                            break
                        post, meas = c.updater.update(predicted, stamp_ns, z, again, self._prev_fix), again
                    if meas is not first:  # publish the R_k of the last update
                        fix = _position_fix(stamp_ns, fix.position_m, meas.covariance_m2, fix.dl_index,
                                            fix.ul_index, meas.label)
                except np.linalg.LinAlgError as exc:
                    reason = f"update failed: {exc}"
        updated = post is not None
        new_m, new_p = (post.mean, post.covariance) if post is not None else (
            predicted if predicted is not None else (None, None))

        # Re-initialisation: misses counted on a filter's track only.
        # An aliased pair (identify, "Aliases") updates the range but counts as a miss: a run of
        # them says the track may be on the mirror side of the array, which only a restart fixes.
        aliased = updated and predicted is not None and ident.aliased
        counted = predicted is not None and not snapshot and c.updater.uses_fixes and (
            (ident.method == "gated" and ident.predicted_q is not None and not ident.found)
            or (fix is not None and meas is not None and meas.eeclb is not None and not meas.usable) or aliased)
        misses, drop = c.deletion.review(self._misses, updated=updated and not aliased, missed=counted)
        if drop:
            last = reason or "the pair was an alias (UL direction folded)"
            reason = (f"track dropped after {misses} consecutive exchanges without an update "
                      f"(reinit_after_misses={c.deletion.after_misses}; last: {last}); "
                      "re-initialising from the next observable, consistent fixes")
            new_m = new_p = None
            new_tentative = None
            misses = 0
            post, updated = None, False
        if new_m is not None and predicted is not None:
            new_tentative = None  # a track exists: no tentative one

        track: TrackEstimate | None = None
        if new_m is not None and new_p is not None:
            track = _track_estimate(stamp_ns, new_m, new_p, h, updated)
        elif not reason:
            reason = "no state yet (first-fix prior)"
        if new_m is None and reason and "first-fix" not in reason and not drop:
            reason = f"{reason}; " + ("no state since the track was dropped (re-initialising)" if self._dropped
                                      else "no state yet (first-fix prior)")

        # Commit (nothing above changed the tracker).
        self._stamp = stamp_ns
        if track is not None:  # its arrays are read-only copies of (new_m, new_p)
            self._m, self._p = track.state, track.covariance
            self._dropped = False
        elif drop:
            self._m = self._p = None
            self._dropped = True
        self._prev_fix = new_prev_fix
        self._tentative = new_tentative
        self._misses = misses
        return TrackStep(
            stamp_ns=stamp_ns,
            fix=fix,
            track=track,
            identification=ident,
            nis=None if post is None else post.nis,
            skipped_reason="" if updated else reason,
            predicted=predicted,
            n_dropped_dl=n_bad_dl,
            n_dropped_ul=n_bad_ul,
            innovation=None if post is None else post.innovation,
            innovation_covariance=None if post is None else post.innovation_covariance,
            eeclb=None if meas is None else meas.eeclb,
            fix_position_3d_m=fix3,
            exchange_index=exchange_index,
            update_form="" if post is None else post.form,
            information_m2inv=None if post is None or meas is None else np.array(meas.information_m2inv),
            nis_dof=None if post is None or post.nis is None else post.nis_dof,
            reinitialised=drop,
            consecutive_misses=misses if not drop else c.deletion.after_misses,
            init_fixes=new_tentative.n_fixes if new_tentative is not None and track is None else 0,
        )
