"""Conversions between the core types and the standard messages of the contract (docs/conventions.md, "ROS 2
contract").

Symmetric ``x_to_ros`` / ``x_from_ros`` pairs. ``*_to_ros`` build rclpy message objects
(the message packages are imported lazily); ``*_from_ros`` are duck-typed and accept both
rclpy messages and messages deserialised by rosbags, so that bag tools need no rclpy.

Fields a message cannot carry (the exchange index of an Image, the chosen path pair of a
fix, the ``updated`` flag of a track) are keyword arguments of ``*_from_ros``; they travel
on /diagnostics.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import (
    CovarianceError,
    EncodingError,
    FieldError,
    MessageError,
    NonFiniteError,
    PhysicalRangeError,
    ShapeError,
)
from .types import (
    FRAME_CRU,
    FRAME_MAP,
    LINK_FRAMES,
    ChannelObservation,
    DiagnosticLevel,
    DiagnosticReport,
    GroundTruth,
    Link,
    PathSet,
    PhysicalLimits,
    PositionFix,
    SceneMarkers,
    TrackEstimate,
    check_observation_magnitude,
    check_path_domains,
)

IMAGE_ENCODING = "64FC2"
#: PointCloud2 fields of a path set, all float64 (PointField.FLOAT64 = 8), in this order.
PATH_FIELDS: tuple[str, ...] = ("delay_s", "azimuth_rad", "elevation_rad", "gain_re", "gain_im")
POINTFIELD_FLOAT64 = 8
#: Variance put on components the 2-D track does not estimate (orientation, rates) [SI^2].
UNKNOWN_VARIANCE = 1.0e9

_LE_F64 = np.dtype("<f8")
_LE_C128 = np.dtype("<c16")


# --------------------------------------------------------------------------- stamps
def stamp_to_ros(stamp_ns: int) -> Any:
    from builtin_interfaces.msg import Time

    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def stamp_from_ros(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _header(stamp_ns: int, frame_id: str) -> Any:
    from std_msgs.msg import Header

    return Header(stamp=stamp_to_ros(stamp_ns), frame_id=frame_id)


def _bytes(data: Any) -> bytes:
    """Payload bytes of a uint8[] field: bytes (rclpy), array.array or numpy (rosbags)."""
    if isinstance(data, (bytes, bytearray)):
        return bytes(data)
    if isinstance(data, np.ndarray):
        return data.astype(np.uint8, copy=False).tobytes()
    return memoryview(data).tobytes()


def _require_finite(field: str, values: npt.NDArray[Any]) -> None:
    bad = ~np.isfinite(values)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        value = values[idx].item()
        raise NonFiniteError(f"{field} holds a non-finite value {value!r} at index {idx}")


def _frame_link(frame_id: str, what: str) -> Link:
    for link, frame in LINK_FRAMES.items():
        if frame == frame_id:
            return link
    raise EncodingError(
        f"{what}.header.frame_id={frame_id!r} names no link (expected one of {sorted(LINK_FRAMES.values())})"
    )


# --------------------------------------------------------------------------- Image <-> ChannelObservation
def observation_to_ros(obs: ChannelObservation) -> Any:
    """sensor_msgs/Image, encoding 64FC2, row = n_x N_z + n_z, width S (docs/conventions.md, "ROS 2 contract")."""
    from sensor_msgs.msg import Image

    n_z, n_x, s = obs.data.shape
    rows = np.ascontiguousarray(obs.data.transpose(1, 0, 2).reshape(n_x * n_z, s), dtype=_LE_C128)
    msg = Image()
    msg.header = _header(obs.stamp_ns, LINK_FRAMES[obs.link])
    msg.height = n_x * n_z
    msg.width = s
    msg.encoding = IMAGE_ENCODING
    msg.is_bigendian = 0
    msg.step = 16 * s
    msg.data = rows.tobytes()
    return msg


def observation_from_ros(
    msg: Any, *, n_z: int = 2, exchange_index: int = -1, limits: PhysicalLimits | None = None
) -> ChannelObservation:
    """Inverse of :func:`observation_to_ros`; ``n_z`` is the number of array rows (UL). With
    ``limits`` an entry of absurd magnitude (beyond the link budget) raises
    :class:`~v2x_msgs_py.errors.PhysicalRangeError` naming its (row, subcarrier) and value."""
    link = _frame_link(str(msg.header.frame_id), "Image")
    if msg.encoding != IMAGE_ENCODING:
        raise EncodingError(f"Image.encoding={msg.encoding!r}, expected {IMAGE_ENCODING!r}")
    if int(msg.is_bigendian) != 0:
        raise EncodingError(f"Image.is_bigendian={msg.is_bigendian!r}, expected 0 (little-endian)")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height < 1 or width < 1:
        raise ShapeError(f"Image.height={height}, Image.width={width}: both must be >= 1")
    if step != 16 * width:
        raise ShapeError(f"Image.step={step} does not match 16 * width = {16 * width}")
    raw = _bytes(msg.data)
    if len(raw) != step * height:
        raise ShapeError(f"Image.data has {len(raw)} bytes, expected step * height = {step * height}")
    if link is Link.DL:
        if height != 1:
            raise ShapeError(f"Image.height={height} on the DL ({LINK_FRAMES[Link.DL]}), expected 1")
        nz, nx = 1, 1
    else:
        if n_z < 1 or height % n_z != 0:
            raise ShapeError(f"Image.height={height} is not a multiple of n_z={n_z}")
        nz, nx = n_z, height // n_z
    rows = np.frombuffer(raw, dtype=_LE_C128).reshape(height, width)
    _require_finite("Image.data (row, subcarrier)", rows)
    if limits is not None:
        check_observation_magnitude(rows, limits, what="Image.data (row, subcarrier)")
    data = rows.reshape(nx, nz, width).transpose(1, 0, 2).astype(np.complex128)
    return ChannelObservation(link, stamp_from_ros(msg.header.stamp), data, exchange_index)


# --------------------------------------------------------------------------- PointCloud2 <-> PathSet
def paths_to_ros(paths: PathSet) -> Any:
    """sensor_msgs/PointCloud2, one point per path, float64 fields :data:`PATH_FIELDS`."""
    from sensor_msgs.msg import PointCloud2, PointField

    n = len(paths)
    table = np.empty((n, len(PATH_FIELDS)), dtype=_LE_F64)
    table[:, 0] = paths.delay_s
    table[:, 1] = paths.azimuth_rad
    table[:, 2] = paths.elevation_rad
    table[:, 3] = paths.gain.real
    table[:, 4] = paths.gain.imag
    msg = PointCloud2()
    msg.header = _header(paths.stamp_ns, LINK_FRAMES[paths.link])
    msg.height = 1
    msg.width = n
    msg.fields = [
        PointField(name=name, offset=8 * i, datatype=POINTFIELD_FLOAT64, count=1) for i, name in enumerate(PATH_FIELDS)
    ]
    msg.is_bigendian = False
    msg.point_step = 8 * len(PATH_FIELDS)
    msg.row_step = msg.point_step * n
    msg.data = table.tobytes()
    msg.is_dense = True
    return msg


def paths_from_ros(msg: Any, *, allow_nonfinite: bool = False, limits: PhysicalLimits | None = None) -> PathSet:
    """Inverse of :func:`paths_to_ros`. Fields are located by name (any order/offset).

    With ``allow_nonfinite`` NaN paths are kept (so that a consumer can drop them with a
    diagnostic); otherwise they raise :class:`NonFiniteError`. With ``limits`` a cloud of
    more than ``limits.max_paths`` points, or a finite value outside its physical domain
    (:func:`~v2x_msgs_py.types.check_path_domains`), raises
    :class:`~v2x_msgs_py.errors.PhysicalRangeError` naming the field, the index and the value.
    """
    link = _frame_link(str(msg.header.frame_id), "PointCloud2")
    if bool(msg.is_bigendian):
        raise EncodingError("PointCloud2.is_bigendian=True, expected little-endian")
    height, width, point_step = int(msg.height), int(msg.width), int(msg.point_step)
    n = height * width
    if height not in (0, 1) and width:
        raise ShapeError(f"PointCloud2.height={height}, expected 1 (unorganised cloud)")
    if limits is not None and n > limits.max_paths:
        raise PhysicalRangeError(
            f"PointCloud2.width={width}: {n} paths in one message exceed max_paths={limits.max_paths}"
        )
    offsets: dict[str, int] = {}
    present = {str(f.name): f for f in msg.fields}
    for name in PATH_FIELDS:
        if name not in present:
            raise FieldError(f"PointCloud2.fields lacks {name!r} (has {sorted(present)})")
        f = present[name]
        if int(f.datatype) != POINTFIELD_FLOAT64 or int(f.count) != 1:
            raise FieldError(
                f"PointCloud2 field {name!r} has datatype={int(f.datatype)}, count={int(f.count)}; "
                f"expected FLOAT64 ({POINTFIELD_FLOAT64}) and count 1"
            )
        if int(f.offset) < 0 or int(f.offset) + 8 > point_step:
            raise FieldError(f"PointCloud2 field {name!r} offset={int(f.offset)} outside point_step={point_step}")
        offsets[name] = int(f.offset)
    raw = _bytes(msg.data)
    if int(msg.row_step) != point_step * width:
        raise ShapeError(
            f"PointCloud2.row_step={int(msg.row_step)} does not match point_step * width = {point_step * width}"
        )
    if len(raw) != point_step * n:
        raise ShapeError(f"PointCloud2.data has {len(raw)} bytes, expected point_step * width = {point_step * n}")
    buf = (
        np.frombuffer(raw, dtype=np.uint8).reshape(n, point_step) if n else np.zeros((0, max(point_step, 1)), np.uint8)
    )
    cols = {
        name: np.ascontiguousarray(buf[:, off : off + 8]).view(_LE_F64).reshape(n).astype(np.float64)
        for name, off in offsets.items()
    }
    if not allow_nonfinite:
        for name in PATH_FIELDS:
            _require_finite(f"PointCloud2 field {name!r}", cols[name])
    paths = PathSet(
        link,
        stamp_from_ros(msg.header.stamp),
        cols["delay_s"],
        cols["azimuth_rad"],
        cols["elevation_rad"],
        cols["gain_re"] + 1j * cols["gain_im"],
    )
    if limits is not None:
        with np.errstate(over="ignore", invalid="ignore"):
            check_path_domains(paths, limits, what="PointCloud2 field ")
    return paths


# --------------------------------------------------------------------------- covariance helpers
def _cov6(msg_cov: Any, what: str) -> npt.NDArray[np.float64]:
    cov = np.asarray(msg_cov, dtype=np.float64)
    if cov.size != 36:
        raise ShapeError(f"{what} has {cov.size} entries, expected 36 (6x6 row-major)")
    cov = cov.reshape(6, 6)
    _require_finite(what, cov)
    if not np.array_equal(cov, cov.T):
        i, j = np.unravel_index(int(np.argmax(np.abs(cov - cov.T))), (6, 6))
        raise CovarianceError(
            f"{what} is not symmetric: [{i},{j}]={float(cov[i, j])!r} but [{j},{i}]={float(cov[j, i])!r}"
        )
    return cov


def _pose_cov(block_xy: npt.NDArray[np.float64]) -> list[float]:
    cov = np.zeros((6, 6))
    cov[:2, :2] = block_xy
    cov[3, 3] = cov[4, 4] = cov[5, 5] = UNKNOWN_VARIANCE
    return [float(v) for v in cov.ravel()]


# --------------------------------------------------------------------------- PoseWithCovarianceStamped <-> PositionFix
def fix_to_ros(fix: PositionFix) -> Any:
    """geometry_msgs/PoseWithCovarianceStamped in ``map``: R_k in the x-y block, z known
    (variance 0), orientation not estimated (identity, variance :data:`UNKNOWN_VARIANCE`)."""
    from geometry_msgs.msg import PoseWithCovarianceStamped

    msg = PoseWithCovarianceStamped()
    msg.header = _header(fix.stamp_ns, FRAME_MAP)
    p = msg.pose.pose.position
    p.x, p.y, p.z = (float(v) for v in fix.position_m)
    msg.pose.pose.orientation.w = 1.0
    msg.pose.covariance = _pose_cov(fix.covariance_m2)
    return msg


def fix_from_ros(msg: Any, *, dl_index: int = -1, ul_index: int = -1, covariance_mode: str = "") -> PositionFix:
    if str(msg.header.frame_id) != FRAME_MAP:
        raise EncodingError(
            f"PoseWithCovarianceStamped.header.frame_id={msg.header.frame_id!r}, expected {FRAME_MAP!r}"
        )
    p = msg.pose.pose.position
    pos = np.array([p.x, p.y, p.z], dtype=np.float64)
    _require_finite("pose.pose.position", pos)
    cov = _cov6(msg.pose.covariance, "pose.covariance")
    return PositionFix(stamp_from_ros(msg.header.stamp), pos, cov[:2, :2].copy(), dl_index, ul_index, covariance_mode)


# --------------------------------------------------------------------------- Odometry <-> TrackEstimate / GroundTruth
def _odometry(stamp_ns: int, pos: Any, vel: Any) -> Any:
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header = _header(stamp_ns, FRAME_MAP)
    msg.child_frame_id = FRAME_CRU
    p = msg.pose.pose.position
    p.x, p.y, p.z = (float(v) for v in pos)
    msg.pose.pose.orientation.w = 1.0
    t = msg.twist.twist.linear
    t.x, t.y, t.z = (float(v) for v in vel)
    return msg


def _odometry_arrays(msg: Any) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    if str(msg.header.frame_id) != FRAME_MAP:
        raise EncodingError(f"Odometry.header.frame_id={msg.header.frame_id!r}, expected {FRAME_MAP!r}")
    p = msg.pose.pose.position
    t = msg.twist.twist.linear
    pos = np.array([p.x, p.y, p.z], dtype=np.float64)
    vel = np.array([t.x, t.y, t.z], dtype=np.float64)
    _require_finite("pose.pose.position", pos)
    _require_finite("twist.twist.linear", vel)
    return pos, vel


def track_to_ros(track: TrackEstimate) -> Any:
    """nav_msgs/Odometry (frame map, child cru, child axes aligned with map so that the twist
    is the map-frame velocity): pose x-y block = P[0:2, 0:2], twist x-y block = P[2:4, 2:4]."""
    x, y, vx, vy = (float(v) for v in track.state)
    msg = _odometry(track.stamp_ns, (x, y, track.height_m), (vx, vy, 0.0))
    msg.pose.covariance = _pose_cov(track.covariance[:2, :2])
    msg.twist.covariance = _pose_cov(track.covariance[2:, 2:])
    return msg


def track_from_ros(msg: Any, *, updated: bool = True) -> TrackEstimate:
    pos, vel = _odometry_arrays(msg)
    pc = _cov6(msg.pose.covariance, "pose.covariance")
    tc = _cov6(msg.twist.covariance, "twist.covariance")
    cov = np.zeros((4, 4))
    cov[:2, :2] = pc[:2, :2]
    cov[2:, 2:] = tc[:2, :2]
    state = np.array([pos[0], pos[1], vel[0], vel[1]])
    return TrackEstimate(stamp_from_ros(msg.header.stamp), state, cov, float(pos[2]), updated)


def truth_to_ros(truth: GroundTruth) -> Any:
    """nav_msgs/Odometry of the true state (zero covariance)."""
    return _odometry(truth.stamp_ns, truth.position_m, truth.velocity_mps)


def truth_from_ros(msg: Any, *, exchange_index: int = -1, clock_bias_s: float = 0.0) -> GroundTruth:
    pos, vel = _odometry_arrays(msg)
    return GroundTruth(stamp_from_ros(msg.header.stamp), pos, vel, exchange_index, clock_bias_s)


# --------------------------------------------------------------------------- DiagnosticArray
def _level_byte(level: DiagnosticLevel) -> bytes:
    return bytes([int(level)])


def _level_from(raw: Any) -> DiagnosticLevel:
    value = raw[0] if isinstance(raw, (bytes, bytearray)) else int(raw)
    try:
        return DiagnosticLevel(value)
    except ValueError as exc:
        raise FieldError(f"DiagnosticStatus.level={value!r} is not 0..3") from exc


def diagnostics_to_ros(stamp_ns: int, reports: list[DiagnosticReport] | tuple[DiagnosticReport, ...]) -> Any:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    msg = DiagnosticArray()
    msg.header = _header(stamp_ns, "")
    msg.status = [
        DiagnosticStatus(
            level=_level_byte(r.level),
            name=r.name,
            message=r.message,
            hardware_id=r.hardware_id,
            values=[KeyValue(key=k, value=v) for k, v in r.values],
        )
        for r in reports
    ]
    return msg


def diagnostics_from_ros(msg: Any) -> tuple[int, list[DiagnosticReport]]:
    reports = [
        DiagnosticReport(
            name=str(s.name),
            level=_level_from(s.level),
            message=str(s.message),
            values=tuple((str(kv.key), str(kv.value)) for kv in s.values),
            hardware_id=str(s.hardware_id),
        )
        for s in msg.status
    ]
    return stamp_from_ros(msg.header.stamp), reports


# --------------------------------------------------------------------------- MarkerArray <-> SceneMarkers
_NS_BUILDINGS, _NS_RSU, _NS_LANE = "buildings", "rsu", "lane"


def scene_to_ros(scene: SceneMarkers, stamp_ns: int = 0) -> Any:
    """visualization_msgs/MarkerArray: one CUBE per building, a SPHERE at the RSU, a
    LINE_STRIP for the lane, all in ``map``."""
    from geometry_msgs.msg import Point
    from visualization_msgs.msg import Marker, MarkerArray

    markers = []
    for i, (c, s) in enumerate(zip(scene.centres_m, scene.sizes_m, strict=True)):
        m = Marker(header=_header(stamp_ns, FRAME_MAP), ns=_NS_BUILDINGS, id=i, type=Marker.CUBE, action=Marker.ADD)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in c)
        m.pose.orientation.w = 1.0
        m.scale.x, m.scale.y, m.scale.z = (float(v) for v in s)
        m.color.r, m.color.g, m.color.b, m.color.a = 0.7, 0.35, 0.25, 0.6
        markers.append(m)
    m = Marker(header=_header(stamp_ns, FRAME_MAP), ns=_NS_RSU, id=0, type=Marker.SPHERE, action=Marker.ADD)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in scene.rsu_position_m)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 1.0
    m.color.r, m.color.g, m.color.b, m.color.a = 0.1, 0.3, 0.9, 1.0
    markers.append(m)
    m = Marker(header=_header(stamp_ns, FRAME_MAP), ns=_NS_LANE, id=0, type=Marker.LINE_STRIP, action=Marker.ADD)
    m.pose.orientation.w = 1.0
    m.scale.x = 0.2
    m.color.r, m.color.g, m.color.b, m.color.a = 1.0, 1.0, 1.0, 1.0
    m.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in scene.lane_points_m]
    markers.append(m)
    return MarkerArray(markers=markers)


def scene_from_ros(msg: Any) -> SceneMarkers:
    buildings: dict[int, tuple[list[float], list[float]]] = {}
    rsu: list[float] | None = None
    lane: list[list[float]] = []
    for m in msg.markers:
        p = m.pose.position
        if m.ns == _NS_BUILDINGS:
            buildings[int(m.id)] = ([p.x, p.y, p.z], [m.scale.x, m.scale.y, m.scale.z])
        elif m.ns == _NS_RSU:
            rsu = [p.x, p.y, p.z]
        elif m.ns == _NS_LANE:
            lane = [[q.x, q.y, q.z] for q in m.points]
    if rsu is None:
        raise FieldError(f"MarkerArray has no marker in namespace {_NS_RSU!r}")
    ids = sorted(buildings)
    return SceneMarkers(
        np.array([buildings[i][0] for i in ids], dtype=np.float64).reshape(-1, 3),
        np.array([buildings[i][1] for i in ids], dtype=np.float64).reshape(-1, 3),
        np.array(rsu, dtype=np.float64),
        np.array(lane, dtype=np.float64).reshape(-1, 3),
    )


__all__ = [
    "IMAGE_ENCODING",
    "PATH_FIELDS",
    "MessageError",
    "diagnostics_from_ros",
    "diagnostics_to_ros",
    "fix_from_ros",
    "fix_to_ros",
    "observation_from_ros",
    "observation_to_ros",
    "paths_from_ros",
    "paths_to_ros",
    "scene_from_ros",
    "scene_to_ros",
    "stamp_from_ros",
    "stamp_to_ros",
    "track_from_ros",
    "track_to_ros",
    "truth_from_ros",
    "truth_to_ros",
]
