"""Core data types shared by every package (no ROS imports).

All stamps are ``int`` nanoseconds; all arrays have a stated shape and dtype and are
validated (and made read-only) at construction, so a value that exists is well formed.
Equality (``==``) is bit-exact on every array, which is what the round-trip tests use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import IntEnum, StrEnum
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from .core.constants import NOISE_PSD_REF_DBM_HZ, SPEED_OF_LIGHT_MPS, db_to_lin, dbm_to_w
from .core.schema import setting
from .errors import PhysicalRangeError, ValueCheckError

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]
_T = TypeVar("_T")


class Link(StrEnum):
    """Which side receives: ``ul`` = CRU -> RSU (array), ``dl`` = RSU -> CRU (one antenna)."""

    UL = "ul"
    DL = "dl"


#: Frame ids of the two receivers (docs/conventions.md, "ROS 2 contract"); the frame id identifies the link.
FRAME_RSU_ARRAY = "rsu_array"
FRAME_CRU_ANTENNA = "cru_antenna"
FRAME_MAP = "map"
FRAME_CRU = "cru"

LINK_FRAMES: dict[Link, str] = {Link.UL: FRAME_RSU_ARRAY, Link.DL: FRAME_CRU_ANTENNA}


def _frozen_array(name: str, value: Any, dtype: Any, shape: tuple[int | None, ...]) -> Any:
    arr = np.array(value, dtype=dtype, copy=True)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        raise ValueCheckError(f"{name} has shape {arr.shape}, expected {shape}")
    arr.setflags(write=False)
    return arr


def _check_finite(name: str, arr: Any) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(np.asarray(arr)))[0]
        raise ValueCheckError(f"{name} holds a non-finite value {np.asarray(arr)[tuple(bad)].item()!r} at {tuple(bad)}")


def _check_stamp(stamp_ns: int) -> None:
    if not isinstance(stamp_ns, (int, np.integer)) or isinstance(stamp_ns, bool) or stamp_ns < 0:
        raise ValueCheckError(f"stamp_ns={stamp_ns!r} must be a non-negative int of nanoseconds")


def _unchecked(cls: type[_T], values: dict[str, Any]) -> _T:
    """An instance of the frozen dataclass ``cls`` with ``values`` as its fields, without
    ``__post_init__``: for the ``unchecked`` constructors of trusted callers."""
    obj = object.__new__(cls)
    for name, value in values.items():
        object.__setattr__(obj, name, value)
    return obj


class _ArrayEq:
    """Bit-exact equality over dataclass fields that may hold numpy arrays."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                a, b = np.asarray(a), np.asarray(b)
                if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class SystemConfig:
    """Radio and array configuration (docs/conventions.md, "Frames and geometry" and "Propagation and signals").

    Units: carrier_hz [Hz], subcarrier_spacing_hz [Hz], tx_power_dbm [dBm] (total over the
    S subcarriers), noise_psd_dbm_hz [dBm/Hz], noise_figure_db [dB], element spacings [m]
    (``None`` = lambda/2), rsu_position_m [m] (element (0, 0), the array reference point),
    rsu_rpy_rad [rad] (roll, pitch, yaw; R = Rz(yaw) Ry(pitch) Rx(roll)). The field metadata is
    the schema of the radio settings every node that needs them declares (docs/parameters.md;
    a spacing of 0.0 in a parameter file stands for None).
    """

    carrier_hz: float = setting(5.9e9, "carrier frequency f_c", unit="Hz", lo=1e6, hi=1e12, group="radio")
    subcarrier_spacing_hz: float = setting(60e3, "subcarrier spacing df", unit="Hz", lo=1.0, hi=1e9, group="radio")
    n_subcarriers: int = setting(288, "subcarriers S", unit="1", lo=4, hi=65536, group="radio")
    n_symbols: int = setting(12, "OFDM symbols averaged N_sym", unit="1", lo=1, hi=65536, group="radio")
    tx_power_dbm: float = setting(10.0, "total transmit power P_T", unit="dBm", lo=-100.0, hi=100.0, group="radio")
    noise_psd_dbm_hz: float = setting(NOISE_PSD_REF_DBM_HZ, "noise density N_0", unit="dBm/Hz", lo=-250.0, hi=0.0,
                                      group="radio")
    noise_figure_db: float = setting(8.0, "receiver noise figure NF", unit="dB", lo=0.0, hi=60.0, group="radio")
    n_z: int = setting(2, "array rows N_z", unit="1", lo=1, hi=256, group="array")
    n_x: int = setting(4, "array columns N_x", unit="1", lo=1, hi=256, group="array")
    spacing_z_m: float | None = setting(
        None, "vertical element spacing d_z; 0 = lambda/2", unit="m", lo=0.0, hi=10.0, lo_open=True, none_as=0.0,
        group="array",
    )
    spacing_x_m: float | None = setting(
        None, "horizontal element spacing d_x; 0 = lambda/2", unit="m", lo=0.0, hi=10.0, lo_open=True, none_as=0.0,
        group="array",
    )
    rsu_position_m: tuple[float, float, float] = setting(
        (0.0, 0.0, 10.0), "RSU array reference point (element (0, 0)) [x, y, z] in map", unit="m", length=3,
        group="array",
    )
    rsu_rpy_rad: tuple[float, float, float] = setting(
        (0.0, 0.0, -math.pi / 2), "RSU roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll))", unit="rad", length=3,
        group="array",
    )

    def __post_init__(self) -> None:
        positive = {
            "carrier_hz": self.carrier_hz,
            "subcarrier_spacing_hz": self.subcarrier_spacing_hz,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueCheckError(f"{name}={value!r} must be a positive finite number")
        for name in ("n_subcarriers", "n_symbols", "n_z", "n_x"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueCheckError(f"{name}={value!r} must be an int >= 1")
        for name in ("tx_power_dbm", "noise_psd_dbm_hz", "noise_figure_db"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueCheckError(f"{name}={value!r} must be finite")
        for name in ("spacing_z_m", "spacing_x_m"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueCheckError(f"{name}={value!r} must be a positive length or None")
        for name in ("rsu_position_m", "rsu_rpy_rad"):
            triple = tuple(float(v) for v in getattr(self, name))
            if len(triple) != 3 or not all(math.isfinite(v) for v in triple):
                raise ValueCheckError(f"{name}={getattr(self, name)!r} must be three finite numbers")
            object.__setattr__(self, name, triple)

    @property
    def wavelength_m(self) -> float:
        return SPEED_OF_LIGHT_MPS / self.carrier_hz

    @property
    def d_z_m(self) -> float:
        return self.wavelength_m / 2 if self.spacing_z_m is None else self.spacing_z_m

    @property
    def d_x_m(self) -> float:
        return self.wavelength_m / 2 if self.spacing_x_m is None else self.spacing_x_m

    @property
    def bandwidth_hz(self) -> float:
        return self.n_subcarriers * self.subcarrier_spacing_hz

    @property
    def tx_power_per_subcarrier_w(self) -> float:
        """P_T / S [W] (docs/conventions.md, "Propagation and signals": power spread evenly over the S subcarriers)."""
        return dbm_to_w(self.tx_power_dbm) / self.n_subcarriers

    @property
    def noise_variance_w(self) -> float:
        """Per-entry noise variance after coherent averaging: N0 df NF / N_sym [W]."""
        n0_w_hz = dbm_to_w(self.noise_psd_dbm_hz)
        return n0_w_hz * self.subcarrier_spacing_hz * db_to_lin(self.noise_figure_db) / self.n_symbols

    @property
    def rsu_position(self) -> FloatArray:
        return np.array(self.rsu_position_m, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SystemConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueCheckError(f"unknown SystemConfig key {unknown[0]!r} (known: {sorted(known)})")
        kwargs: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        return cls(**kwargs)


@dataclass(frozen=True, eq=False)
class ChannelObservation(_ArrayEq):
    """One link's pilot-wiped, symbol-averaged observation Y_l (docs/conventions.md, "Propagation and signals").

    ``data``: complex128 [N_z, N_x, S] for the UL (RSU array) or [1, 1, S] for the DL,
    entries in sqrt(W). ``exchange_index`` is not carried by the ROS Image (docs/conventions.md, "ROS 2 contract");
    it is -1 when unknown.
    """

    link: Link
    stamp_ns: int
    data: ComplexArray
    exchange_index: int = -1

    def __post_init__(self) -> None:
        _check_stamp(self.stamp_ns)
        object.__setattr__(self, "link", Link(self.link))
        arr = _frozen_array("data", self.data, np.complex128, (None, None, None))
        if self.link is Link.DL and arr.shape[:2] != (1, 1):
            raise ValueCheckError(f"data of a DL observation has shape {arr.shape}, expected (1, 1, S)")
        if arr.shape[2] < 1 or arr.shape[0] < 1 or arr.shape[1] < 1:
            raise ValueCheckError(f"data has an empty axis: shape {arr.shape}")
        _check_finite("data", arr)
        object.__setattr__(self, "data", arr)


@dataclass(frozen=True, eq=False)
class PathSet(_ArrayEq):
    """Estimated (or true) paths of one link (the paper's set G_k).

    delay_s [s], azimuth_rad / elevation_rad [rad] in the array frame (docs/conventions.md, "Frames and geometry"),
    gain complex [sqrt(W)], all of shape [P]. On the DL the angles are not observed and are
    0.0 by convention.
    """

    link: Link
    stamp_ns: int
    delay_s: FloatArray
    azimuth_rad: FloatArray
    elevation_rad: FloatArray
    gain: ComplexArray

    def __post_init__(self) -> None:
        _check_stamp(self.stamp_ns)
        object.__setattr__(self, "link", Link(self.link))
        delay = _frozen_array("delay_s", self.delay_s, np.float64, (None,))
        n = delay.shape[0]
        object.__setattr__(self, "delay_s", delay)
        object.__setattr__(self, "azimuth_rad", _frozen_array("azimuth_rad", self.azimuth_rad, np.float64, (n,)))
        object.__setattr__(self, "elevation_rad", _frozen_array("elevation_rad", self.elevation_rad, np.float64, (n,)))
        object.__setattr__(self, "gain", _frozen_array("gain", self.gain, np.complex128, (n,)))

    def __len__(self) -> int:
        return int(self.delay_s.shape[0])

    def finite_mask(self) -> npt.NDArray[np.bool_]:
        """Paths whose every parameter is finite (NaN paths are dropped by consumers)."""
        return (
            np.isfinite(self.delay_s)
            & np.isfinite(self.azimuth_rad)
            & np.isfinite(self.elevation_rad)
            & np.isfinite(self.gain.real)
            & np.isfinite(self.gain.imag)
        )

    def subset(self, index: npt.ArrayLike) -> PathSet:
        idx = np.asarray(index)
        return PathSet(
            self.link, self.stamp_ns, self.delay_s[idx], self.azimuth_rad[idx], self.elevation_rad[idx], self.gain[idx]
        )

    @classmethod
    def empty(cls, link: Link, stamp_ns: int) -> PathSet:
        z = np.zeros(0)
        return cls(link, stamp_ns, z, z, z, np.zeros(0, dtype=np.complex128))


#: Power gain of an antenna pair that no realistic link exceeds [dB] (two 10 dBi antennas; the
#: TR 38.901 element has 8 dBi): the link-budget bound of a path gain is sqrt(P_T / S) times
#: 10^(this / 20), a passive path having an amplitude of at most 1 (docs/conventions.md,
#: "Propagation and signals": rho = sqrt(P_T/S) g sqrt(G_tx G_rx)).
ANTENNA_PAIR_GAIN_BOUND_DB = 20.0
#: CSI entries may hold the sum of this many paths at the gain bound (plus 10 noise stds).
CSI_PATH_BOUND = 64
#: Rounding tolerance of the angle domains [rad].
_ANGLE_TOL = 1e-9


@dataclass(frozen=True)
class PhysicalLimits:
    """What a value crossing the ROS boundary may physically be (docs/reliability.md,
    "Physical validation"): delays within one period 1/df of zero (|tau| < 1/df; the estimator
    publishes the representative in [-1/(2 df), 1/(2 df)), a clock bias can make a delay
    negative), azimuth in [-pi, pi], elevation in [-pi/2, pi/2], |gain| <= ``max_gain``, at
    most ``max_paths`` paths per message, CSI entries |y| <= ``max_csi``. Build it with
    :meth:`for_config`."""

    delay_period_s: float
    max_gain: float
    max_csi: float
    max_paths: int = 32

    @classmethod
    def for_config(cls, cfg: SystemConfig, *, max_paths: int = 32) -> PhysicalLimits:
        max_gain = math.sqrt(cfg.tx_power_per_subcarrier_w) * 10.0 ** (ANTENNA_PAIR_GAIN_BOUND_DB / 20.0)
        max_csi = CSI_PATH_BOUND * max_gain + 10.0 * math.sqrt(cfg.noise_variance_w)
        return cls(1.0 / cfg.subcarrier_spacing_hz, max_gain, max_csi, int(max_paths))


def _first_outside(values: Any, ok: Any, finite: Any = None) -> tuple[int, float] | None:
    bad = np.flatnonzero((np.isfinite(values) if finite is None else finite) & ~ok)
    if bad.size == 0:
        return None
    i = int(bad[0])
    return i, float(values[i])


def check_path_domains(paths: PathSet, limits: PhysicalLimits, *, what: str = "") -> None:
    """Raise :class:`~v2x_msgs_py.errors.PhysicalRangeError` naming the field, the path index
    and the value of the first path outside :class:`PhysicalLimits` (non-finite entries are
    left to the caller, which may drop them). ``what`` prefixes the field names."""
    n = len(paths)
    if n > limits.max_paths:
        raise PhysicalRangeError(f"{what}{n} paths in one message exceed max_paths={limits.max_paths}")
    period = limits.delay_period_s
    checks = (
        ("delay_s", paths.delay_s, np.abs(paths.delay_s) < period, f"outside (-{period:.6g}, {period:.6g}) s = +-1/df"),
        ("azimuth_rad", paths.azimuth_rad, np.abs(paths.azimuth_rad) <= math.pi + _ANGLE_TOL, "outside [-pi, pi]"),
        ("elevation_rad", paths.elevation_rad, np.abs(paths.elevation_rad) <= math.pi / 2 + _ANGLE_TOL,
         "outside [-pi/2, pi/2]"),
    )  # fmt: skip
    for name, values, ok, text in checks:
        found = _first_outside(values, ok)
        if found is not None:
            raise PhysicalRangeError(f"{what}{name}[{found[0]}]={found[1]!r} is {text}")
    with np.errstate(over="ignore"):
        mag = np.abs(paths.gain)
    finite = np.isfinite(paths.gain.real) & np.isfinite(paths.gain.imag)
    found = _first_outside(mag, mag <= limits.max_gain, finite)
    if found is not None:
        raise PhysicalRangeError(
            f"{what}gain[{found[0]}] has magnitude {found[1]:.6g} sqrt(W), above the link-budget bound "
            f"{limits.max_gain:.3g} sqrt(W)"
        )


def check_observation_magnitude(data: Any, limits: PhysicalLimits, *, what: str = "data") -> None:
    """Raise :class:`~v2x_msgs_py.errors.PhysicalRangeError` naming the index and value of the
    first CSI entry whose magnitude exceeds ``limits.max_csi`` (an absurd observation)."""
    with np.errstate(over="ignore"):
        mag = np.abs(np.asarray(data))
    bad = np.argwhere(~(mag <= limits.max_csi))
    if bad.size:
        idx = tuple(int(i) for i in bad[0])
        raise PhysicalRangeError(
            f"{what} at {idx} has magnitude {float(mag[idx]):.6g} sqrt(W), above the link-budget bound "
            f"{limits.max_csi:.3g} sqrt(W)"
        )


def _check_covariance(name: str, cov: Any, *, atol: float = 0.0) -> None:
    _check_finite(name, cov)
    if not np.array_equal(cov, cov.T) and not np.allclose(cov, cov.T, rtol=0.0, atol=atol):
        raise ValueCheckError(f"{name} is not symmetric (max |C - C^T| = {np.max(np.abs(cov - cov.T)):.3g})")


@dataclass(frozen=True, eq=False)
class PositionFix(_ArrayEq):
    """Position fix z_k from a (DL path, UL path) pair (docs/conventions.md, "Position fix, EECLB and gating").

    position_m [3] in ``map`` (z at the antenna height), covariance_m2 [2, 2] = R_k of the
    horizontal part (H = [I_2 0]). ``dl_index``/``ul_index`` name the chosen paths in the
    link PathSets (-1 unknown); ``covariance_mode`` e.g. ``eeclb-los``. The ROS message
    carries position and covariance; the chosen pair and mode travel on /diagnostics.
    """

    stamp_ns: int
    position_m: FloatArray
    covariance_m2: FloatArray
    dl_index: int = -1
    ul_index: int = -1
    covariance_mode: str = ""

    def __post_init__(self) -> None:
        _check_stamp(self.stamp_ns)
        pos = _frozen_array("position_m", self.position_m, np.float64, (3,))
        cov = _frozen_array("covariance_m2", self.covariance_m2, np.float64, (2, 2))
        _check_finite("position_m", pos)
        _check_covariance("covariance_m2", cov)
        object.__setattr__(self, "position_m", pos)
        object.__setattr__(self, "covariance_m2", cov)

    @classmethod
    def unchecked(cls, stamp_ns: int, position_m: FloatArray, covariance_m2: FloatArray, dl_index: int = -1,
                  ul_index: int = -1, covariance_mode: str = "") -> PositionFix:
        """The fix without validation, for a trusted caller that guarantees what the constructor
        checks: an int stamp >= 0, read-only float64 arrays [3] and [2, 2], finite, the covariance
        exactly symmetric (the tracker's hot path; the validation costs tens of microseconds)."""
        return _unchecked(cls, {"stamp_ns": stamp_ns, "position_m": position_m, "covariance_m2": covariance_m2,
                                "dl_index": dl_index, "ul_index": ul_index, "covariance_mode": covariance_mode})


@dataclass(frozen=True, eq=False)
class TrackEstimate(_ArrayEq):
    """Filter output at one stamp (docs/conventions.md, "Tracking filter").

    state [4] = [x, y, vx, vy] in m and m/s (``map``), covariance [4, 4]; ``height_m`` is the
    known antenna height put in pose.position.z; ``updated`` is False when the update was
    skipped (the estimate is the prediction). The Odometry message holds the position block
    and the velocity block of the covariance; the position-velocity cross block is not carried
    (it is zero after a round trip).
    """

    stamp_ns: int
    state: FloatArray
    covariance: FloatArray
    height_m: float = 0.0
    updated: bool = True

    def __post_init__(self) -> None:
        _check_stamp(self.stamp_ns)
        st = _frozen_array("state", self.state, np.float64, (4,))
        cov = _frozen_array("covariance", self.covariance, np.float64, (4, 4))
        _check_finite("state", st)
        _check_covariance("covariance", cov, atol=1e-12 * max(1.0, float(np.max(np.abs(cov))) if cov.size else 1.0))
        object.__setattr__(self, "state", st)
        object.__setattr__(self, "covariance", cov)
        object.__setattr__(self, "height_m", float(self.height_m))

    @classmethod
    def unchecked(cls, stamp_ns: int, state: FloatArray, covariance: FloatArray, height_m: float = 0.0,
                  updated: bool = True) -> TrackEstimate:
        """The estimate without validation, for a trusted caller that guarantees what the
        constructor checks: an int stamp >= 0, read-only float64 arrays [4] and [4, 4], finite,
        the covariance symmetric, a float height."""
        return _unchecked(cls, {"stamp_ns": stamp_ns, "state": state, "covariance": covariance,
                                "height_m": height_m, "updated": updated})


@dataclass(frozen=True, eq=False)
class GroundTruth(_ArrayEq):
    """True CRU state at one exchange: position_m [3], velocity_mps [3] in ``map``;
    ``clock_bias_s`` [s] is the CRU clock bias b_k (not carried by Odometry)."""

    stamp_ns: int
    position_m: FloatArray
    velocity_mps: FloatArray
    exchange_index: int = -1
    clock_bias_s: float = 0.0

    def __post_init__(self) -> None:
        _check_stamp(self.stamp_ns)
        pos = _frozen_array("position_m", self.position_m, np.float64, (3,))
        vel = _frozen_array("velocity_mps", self.velocity_mps, np.float64, (3,))
        _check_finite("position_m", pos)
        _check_finite("velocity_mps", vel)
        object.__setattr__(self, "position_m", pos)
        object.__setattr__(self, "velocity_mps", vel)


#: /diagnostics key of a report about a rejected input; its value names the kind (future,
#: backwards, duplicate, malformed, ...). v2x-pipeline counts these reports (docs/reliability.md).
REJECTED_KEY = "rejected"


class DiagnosticLevel(IntEnum):
    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


@dataclass(frozen=True)
class DiagnosticReport:
    """One diagnostic_msgs/DiagnosticStatus: name, level, message, key/value pairs."""

    name: str
    level: DiagnosticLevel = DiagnosticLevel.OK
    message: str = ""
    values: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    hardware_id: str = ""

    def value(self, key: str) -> str | None:
        for k, v in self.values:
            if k == key:
                return v
        return None


@dataclass(frozen=True, eq=False)
class SceneMarkers(_ArrayEq):
    """What /v2x/scene shows: box buildings (centres_m [B, 3], sizes_m [B, 3]), the RSU
    reference point rsu_position_m [3] and the lane polyline lane_points_m [L, 3]."""

    centres_m: FloatArray
    sizes_m: FloatArray
    rsu_position_m: FloatArray
    lane_points_m: FloatArray

    def __post_init__(self) -> None:
        c = _frozen_array("centres_m", self.centres_m, np.float64, (None, 3))
        object.__setattr__(self, "centres_m", c)
        object.__setattr__(self, "sizes_m", _frozen_array("sizes_m", self.sizes_m, np.float64, (c.shape[0], 3)))
        object.__setattr__(
            self, "rsu_position_m", _frozen_array("rsu_position_m", self.rsu_position_m, np.float64, (3,))
        )
        object.__setattr__(
            self, "lane_points_m", _frozen_array("lane_points_m", self.lane_points_m, np.float64, (None, 3))
        )
