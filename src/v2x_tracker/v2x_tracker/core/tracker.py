"""The tracker: LoS identification -> position fix + R_k -> Kalman filter, one ``step`` per
exchange (paper Sec. III, SPEC sections 5 and 6). Push-style like Stone Soup's trackers:
``step(stamp_ns, dl, ul) -> TrackStep``; the components are the pure functions of
:mod:`.identify`, :mod:`.fix`, :mod:`.eeclb` and :mod:`.kalman`.

Covariance modes (``TrackerParams.covariance_mode``):
- ``eeclb-los`` / ``eeclb-nlos``: R_k from :func:`.eeclb.eeclb_detail` at the estimated paths and
  the predicted position (at the fix itself when there is no prediction yet, first-fix prior);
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
A gated pair inside the gate is used whatever the conditioning of its EECLB. In ``snapshot`` mode
and for a first-fix start the state covariance takes the published R_k, whose unobserved
variance is capped at 1e6 m^2 (finite, SPD).

Time comes only from the stamps: a stamp <= the last processed one raises
:class:`~v2x_tracker.errors.StampError` before any state changes. NaN paths are dropped and
counted. The same inputs give bit-identical outputs (no randomness, no clock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.schema import Kind, setting
from v2x_msgs_py.types import Link, PathSet, PositionFix, SystemConfig, TrackEstimate

from ..errors import StampError, TrackerError
from . import kalman
from ._trusted import all_finite, frozen, trusted
from .eeclb import SINGULAR_COVARIANCE_M2, EeclbMode, EeclbResult, eeclb_detail
from .fix import position_fix
from .identify import DEFAULT_GATE_FLOOR_STD, Identification, identify_los
from .initiation import Tentative, confirm, observable

FloatArray = npt.NDArray[np.float64]

IDENTIFICATIONS = ("earliest", "gated")
COVARIANCE_MODES = ("eeclb-los", "eeclb-nlos", "fixed", "per-exchange", "snapshot", "dead-reckoning")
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
    el rad) floor of the gate covariance (identify module); fixed_covariance_m2 [2, 2] [m^2];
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

    identification: str = setting("earliest", "LoS identification (paper eq. gate for gated)",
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
    fixed_covariance_m2: Any = setting(
        None, "R of covariance_mode fixed, row-major 2x2", unit="m^2", kind=Kind.FLOATS, shape=(2, 2),
        ros_default=[1.0, 0.0, 0.0, 1.0], when=("covariance_mode", "fixed"), group="covariance",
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
        choice("covariance_mode", COVARIANCE_MODES)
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
        for name, lo in (("init_confirm_fixes", 1), ("reinit_after_misses", 0)):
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
    dimension of the observed subspace in information form, :func:`.kalman.nis_observed`; None
    without NIS).

    Initiation (:mod:`.initiation`): while there is no track, ``init_fixes`` is the number of
    mutually consistent observable fixes of the tentative track (0 without one) and
    ``skipped_reason`` starts with "initialising:" and names the test that failed and its value;
    the step that starts the track has ``update_form="first-fix"`` and, after a confirmation,
    the NIS of the last fix against the tentative track. ``consecutive_misses``: exchanges in a
    row without an update because no pair was in the gate or the EECLB was ill-posed (0 after an
    update); ``reinitialised``: this step dropped the track after ``reinit_after_misses`` such
    misses (``track`` None; initiation starts again with the next exchange).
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


def _track_estimate(stamp_ns: int, m: FloatArray, p: FloatArray, height_m: float, updated: bool) -> TrackEstimate:
    """TrackEstimate of the tracker's own (m, P): P is exactly symmetric by construction
    (every producer symmetrises it, 0.5 (P + P^T)); finiteness is checked, and anything
    unusual goes through the validating constructor (which raises as before)."""
    if m.shape == (4,) and p.shape == (4, 4) and all_finite(m, p):
        return trusted(TrackEstimate, stamp_ns=stamp_ns, state=frozen(m), covariance=frozen(p),
                        height_m=float(height_m), updated=updated)
    return TrackEstimate(stamp_ns, m, p, height_m, updated)


def _position_fix(stamp_ns: int, position_m: FloatArray, cov_m2: FloatArray, dl_index: int, ul_index: int,
                  label: str) -> PositionFix:
    """PositionFix of the tracker's own fix and R_k (R_k symmetric by construction: the EECLB
    builds it from one off-diagonal value, the fixed / per-exchange R were symmetrised by
    TrackerParams); non-finite values go through the validating constructor."""
    if cov_m2.shape == (2, 2) and all_finite(position_m, cov_m2) and cov_m2[0, 1] == cov_m2[1, 0]:
        return trusted(PositionFix, stamp_ns=stamp_ns, position_m=frozen(position_m), covariance_m2=frozen(cov_m2),
                        dl_index=dl_index, ul_index=ul_index, covariance_mode=label)
    return PositionFix(stamp_ns, position_m, cov_m2, dl_index, ul_index, label)


def _drop_nonfinite(paths: PathSet | None) -> tuple[PathSet | None, int, npt.NDArray[np.intp] | None]:
    """(finite paths, number dropped, original index of each kept path or None if none dropped)."""
    if paths is None:
        return None, 0, None
    if all_finite(paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain):  # no NaN path (common)
        return paths, 0, None
    mask = paths.finite_mask()
    n_bad = int(mask.shape[0] - np.count_nonzero(mask))
    if n_bad == 0:
        return paths, 0, None
    keep = np.flatnonzero(mask)
    return paths.subset(keep), n_bad, keep


class Tracker:
    """Composition of identify -> fix -> covariance -> Kalman filter (module docstring)."""

    def __init__(self, cfg: SystemConfig, params: TrackerParams) -> None:
        if not isinstance(cfg, SystemConfig):
            raise TrackerError(f"cfg={cfg!r} must be a SystemConfig")
        if not isinstance(params, TrackerParams):
            raise TrackerError(f"params={params!r} must be TrackerParams")
        self.cfg = cfg
        self.params = params
        self._stamp: int | None = None
        self._m: FloatArray | None = None
        self._p: FloatArray | None = None
        self._prev_fix: tuple[int, FloatArray, FloatArray] | None = None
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
        return kalman.predict(self._m, self._p, dt_s, self.params.sigma_a_mps2, self.params.predict_step_s)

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
    def _covariance(
        self, dl: PathSet, ul: PathSet, ident: Identification, at_position: FloatArray, exchange_index: int
    ) -> tuple[FloatArray, EeclbResult | None, str]:
        mode = self.params.covariance_mode
        if mode == "fixed":
            return np.array(self.params.fixed_covariance_m2), None, mode
        if mode == "per-exchange":
            return np.array(self.params.per_exchange_covariance_m2[exchange_index]), None, mode
        eeclb_mode: EeclbMode = "nlos" if mode == "eeclb-nlos" else "los"
        assert ident.dl_index is not None and ident.ul_index is not None
        res = eeclb_detail(dl, ul, ident.dl_index, ident.ul_index, at_position, self.cfg, mode=eeclb_mode,
                           noise_variance_w=self.params.noise_variance_w)
        return np.array(res.covariance_m2), res, ("eeclb-nlos" if eeclb_mode == "nlos" else "eeclb-los")

    def step(
        self, stamp_ns: int, dl: PathSet | None, ul: PathSet | None, *, exchange_index: int = -1
    ) -> TrackStep:
        """Process one exchange (module docstring). ``dl``/``ul`` may be None (link missing:
        skipped update, the track is the prediction)."""
        self._check_stamp(stamp_ns)
        stamp_ns = int(stamp_ns)
        prm = self.params
        for name, paths, link in (("dl", dl, Link.DL), ("ul", ul, Link.UL)):
            if paths is None:
                continue
            if not isinstance(paths, PathSet) or paths.link is not link:
                got = paths.link.value if isinstance(paths, PathSet) else type(paths).__name__
                raise TrackerError(f"{name} must be a {link.value!r} PathSet, got {got!r}")
            if paths.stamp_ns != stamp_ns:
                raise TrackerError(f"{name}.stamp_ns={paths.stamp_ns} differs from stamp_ns={stamp_ns}")
        if prm.covariance_mode == "per-exchange":
            k = prm.per_exchange_covariance_m2.shape[0]
            if isinstance(exchange_index, bool) or not 0 <= exchange_index < k:
                raise TrackerError(f"exchange_index={exchange_index!r} outside [0, {k}) of per_exchange_covariance_m2")

        dl_f, n_bad_dl, dl_keep = _drop_nonfinite(dl)
        ul_f, n_bad_ul, ul_keep = _drop_nonfinite(ul)
        predicted = self._predict(stamp_ns)
        h = prm.antenna_height_m

        if dl_f is None or ul_f is None:
            which = "DL" if dl_f is None else "UL"
            ident = Identification(None, None, 0, math.nan, False, f"{which} link missing", prm.identification)
        else:
            ident = identify_los(dl_f, ul_f, method=prm.identification, prediction=predicted, cfg=self.cfg,  # type: ignore[arg-type]
                                 gate_probability=prm.gate_probability, antenna_height_m=h,
                                 gate_floor_std=prm.gate_floor_std)

        fix: PositionFix | None = None
        eeclb_res: EeclbResult | None = None
        fix3: FloatArray | None = None
        no_fix_reason = ident.reason
        if ident.found and dl_f is not None and ul_f is not None:
            assert ident.dl_index is not None and ident.ul_index is not None
            fix3 = position_fix(dl_f.delay_s[ident.dl_index], ul_f.delay_s[ident.ul_index],
                                ul_f.azimuth_rad[ident.ul_index], ul_f.elevation_rad[ident.ul_index], self.cfg)
            if prm.covariance_mode == "snapshot" or predicted is None:
                at = np.array([fix3[0], fix3[1], h])  # no prediction: evaluate at the fix itself
            else:
                at = np.array([predicted[0][0], predicted[0][1], h])
            r_k, eeclb_res, label = self._covariance(dl_f, ul_f, ident, at, exchange_index)
            if eeclb_res is not None and not eeclb_res.well_posed:
                no_fix_reason = f"EECLB ill-posed: {eeclb_res.reason}"
            # Map the original (pre-drop) indices back for the published fix.
            dl_idx = ident.dl_index if dl_keep is None else int(dl_keep[ident.dl_index])
            ul_idx = ident.ul_index if ul_keep is None else int(ul_keep[ident.ul_index])
            fix = _position_fix(stamp_ns, np.array([fix3[0], fix3[1], h]), r_k, dl_idx, ul_idx, label)

        usable = fix is not None and (eeclb_res is None or eeclb_res.well_posed)
        new_m, new_p = (predicted if predicted is not None else (None, None))
        updated = False
        nis: float | None = None
        nu: FloatArray | None = None
        s_mat: FloatArray | None = None
        reason = ""
        new_prev_fix = self._prev_fix
        mode = prm.covariance_mode
        form = ""
        info: FloatArray | None = None
        dof: int | None = None
        new_tentative = self._tentative
        start_from_fix = predicted is None  # the plain first-fix start (no initiation tests)
        started_confirmed = False

        if predicted is None and mode != "snapshot" and prm.initiation_tests and usable and fix is not None:
            # Track initiation (module docstring, .initiation): observable and confirmed fixes only.
            r_k = np.array(fix.covariance_m2)
            ok, why = observable(r_k, eeclb_res, prm.init_max_std_m)
            start_from_fix = False
            if not ok:
                reason = f"initialising: {why}"
            elif prm.init_confirm_fixes == 1:
                start_from_fix = True
            else:
                y_inf = (np.array(eeclb_res.information_m2inv)
                         if eeclb_res is not None and eeclb_res.information_form else None)
                try:
                    res = confirm(self._tentative, stamp_ns, fix.position_m[:2], r_k, y_inf,
                                  prm.initiation_velocity_m2ps2(), sigma_a_mps2=prm.sigma_a_mps2,
                                  predict_step_s=prm.predict_step_s, gate_probability=prm.gate_probability)
                except np.linalg.LinAlgError as exc:
                    new_tentative = None
                    reason = f"initialising: tentative update failed ({exc}); tentative track dropped"
                else:
                    new_tentative = res.tentative
                    n_ok, need = res.tentative.n_fixes, prm.init_confirm_fixes
                    if res.restarted:
                        reason = (f"initialising: fix inconsistent with the tentative track (NIS {res.nis:.3g} > "
                                  f"{res.threshold:.3g}, {res.nis_dof} dof); restarted from this fix, 1 of {need}")
                    elif n_ok >= need:
                        started_confirmed = True
                        new_m, new_p = res.tentative.mean, res.tentative.covariance
                        nis, dof, info = res.nis, res.nis_dof, _information_of(r_k, eeclb_res)
                        new_tentative = None
                        updated = True
                        form = "first-fix"
                    elif res.form and res.nis is None:  # Y observes no direction: not counted
                        reason = f"initialising: fix observes no direction, {n_ok} of {need} consistent fixes"
                    else:
                        reason = f"initialising: {n_ok} of {need} consistent fixes" + (
                            f" (NIS {res.nis:.3g} <= {res.threshold:.3g})" if res.nis is not None else "")

        if started_confirmed or reason:
            pass  # initiation decided this exchange (started, or still initialising)
        elif mode == "dead-reckoning" and predicted is not None:
            reason = "dead reckoning (measurements not used)"
        elif not usable:
            reason = no_fix_reason or "no fix"
        elif fix is not None and (mode == "snapshot" or start_from_fix):
            z = fix.position_m[:2]
            r_k = np.array(fix.covariance_m2)
            new_m = np.zeros(4)
            new_m[:2] = z
            new_p = np.zeros((4, 4))
            new_p[:2, :2] = r_k
            if mode == "snapshot" and self._prev_fix is not None:
                t_prev, z_prev, r_prev = self._prev_fix
                dt = (stamp_ns - t_prev) / NS_PER_S
                new_m[2:] = (z - z_prev) / dt
                new_p[:2, 2:] = r_k / dt
                new_p[2:, :2] = r_k / dt
                new_p[2:, 2:] = (r_k + r_prev) / (dt * dt)
            else:
                new_p[2:, 2:] = prm.velocity_prior_m2ps2() if mode == "snapshot" else prm.initiation_velocity_m2ps2()
            new_p = 0.5 * (new_p + new_p.T)
            new_prev_fix = (stamp_ns, z.copy(), r_k)
            updated = True
            form = "snapshot" if mode == "snapshot" else "first-fix"
            info = _information_of(r_k, eeclb_res)
        elif fix is not None and predicted is not None:
            r_k = np.array(fix.covariance_m2)
            try:
                if eeclb_res is not None and eeclb_res.information_form:
                    # R_k ill-conditioned: update with the information Y (eeclb_detail, kalman).
                    info = np.array(eeclb_res.information_m2inv)
                    new_m, new_p, nu, nis, dof = kalman.update_information(
                        predicted[0], predicted[1], fix.position_m[:2], info,
                        observed_variance_max_m2=SINGULAR_COVARIANCE_M2)
                    form = "information"  # no innovation covariance: Y^-1 does not exist
                else:
                    new_m, new_p, nu, s_mat, nis = kalman.update(predicted[0], predicted[1], fix.position_m[:2], r_k)
                    info, dof, form = _information_of(r_k, eeclb_res), 2, "joseph"
                updated = True
            except np.linalg.LinAlgError as exc:
                reason = f"update failed: {exc}"
                info, dof, form = None, None, ""

        # Lost gate (re-initialisation): misses counted on a filter's track only.
        misses = self._misses
        reinitialised = False
        if updated:
            misses = 0
        elif predicted is not None and mode not in ("snapshot", "dead-reckoning"):
            gate_miss = ident.method == "gated" and ident.predicted_q is not None and not ident.found
            ill_posed = fix is not None and eeclb_res is not None and not eeclb_res.well_posed
            if gate_miss or ill_posed:
                misses += 1
                if 0 < prm.reinit_after_misses <= misses:
                    reinitialised = True
                    reason = (f"track dropped after {misses} consecutive exchanges without an update "
                              f"(reinit_after_misses={prm.reinit_after_misses}; last: {reason}); "
                              "re-initialising from the next observable, consistent fixes")
                    new_m = new_p = None
                    new_tentative = None
                    misses = 0
        if new_m is not None and predicted is not None:
            new_tentative = None  # a track exists: no tentative one

        track: TrackEstimate | None = None
        if new_m is not None and new_p is not None:
            track = _track_estimate(stamp_ns, new_m, new_p, h, updated)
        elif not reason:
            reason = "no state yet (first-fix prior)"
        if new_m is None and reason and "first-fix" not in reason and not reinitialised:
            reason = f"{reason}; " + ("no state since the track was dropped (re-initialising)" if self._dropped
                                      else "no state yet (first-fix prior)")

        # Commit (nothing above changed the tracker).
        self._stamp = stamp_ns
        if track is not None:  # its arrays are read-only copies of (new_m, new_p)
            self._m, self._p = track.state, track.covariance
            self._dropped = False
        elif new_m is not None and new_p is not None:
            self._m, self._p = np.array(new_m), np.array(new_p)
        elif reinitialised:
            self._m = self._p = None
            self._dropped = True
        self._prev_fix = new_prev_fix
        self._tentative = new_tentative
        self._misses = misses
        return trusted(
            TrackStep,
            stamp_ns=stamp_ns,
            fix=fix,
            track=track,
            identification=ident,
            nis=nis,
            skipped_reason="" if updated else reason,
            predicted=predicted,
            n_dropped_dl=n_bad_dl,
            n_dropped_ul=n_bad_ul,
            innovation=nu,
            innovation_covariance=s_mat,
            eeclb=eeclb_res,
            fix_position_3d_m=fix3,
            exchange_index=exchange_index,
            update_form=form,
            information_m2inv=info,
            nis_dof=dof if nis is not None else None,
            reinitialised=reinitialised,
            consecutive_misses=misses if not reinitialised else prm.reinit_after_misses,
            init_fixes=new_tentative.n_fixes if new_tentative is not None and track is None else 0,
            extra={},
        )


def _information_of(r_k: FloatArray, eeclb_res: EeclbResult | None) -> FloatArray:
    """The measurement information used: the EECLB's Y, or R_k^-1 (fixed, per-exchange modes)."""
    if eeclb_res is not None:
        return np.array(eeclb_res.information_m2inv)
    (a, b), (c, d) = r_k.tolist()
    det = a * d - b * c  # R_k was validated SPD (TrackerParams)
    return np.array([[d / det, -b / det], [-c / det, a / det]])
