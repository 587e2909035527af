"""The scene as data (docs/conventions.md, "Frames and geometry"): ground plane, box buildings, RSU pose and array,
antenna patterns, CRU trajectory and the radio configuration.

A scene file is YAML with these keys (every unknown key is refused)::

    name: intersection                      # free text
    radio:                                  # SystemConfig fields (carrier_hz, subcarrier_spacing_hz,
      carrier_hz: 5.9e+9                    #   n_subcarriers, n_symbols, tx_power_dbm,
      ...                                   #   noise_psd_dbm_hz, noise_figure_db); defaults: docs/conventions.md
    ground: {z_m: 0.0, material: concrete}  # infinite plane, ITU-R P.2040-2 Table 3 material
    buildings:                              # axis-aligned boxes
      - {centre_m: [45, 45, 15], size_m: [50, 50, 30], material: brick}
    rsu:
      position_m: [0, 0, 10]                # array reference element (0, 0)
      rpy_deg: [0, 0, -90]                  # roll, pitch, yaw [deg], R = Rz Ry Rx (or rpy_rad)
      array: {n_z: 2, n_x: 4}               # optional spacing_z_m, spacing_x_m (default lambda/2)
      pattern: tr38901                      # iso | tr38901
    cru: {pattern: iso}
    trajectory:                             # kind: lane_pass | random_acceleration | waypoints
      kind: lane_pass
      x_m: 1.6
      height_m: 1.5
      y_start_m: -70
      y_end_m: 70
      speed_mps: 14

Every error raised while reading names the key path and the value (``buildings[1].size_m``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml
from v2x_msgs_py.core.geometry import rotation_matrix
from v2x_msgs_py.errors import ValueCheckError
from v2x_msgs_py.types import SceneMarkers, SystemConfig

from ..errors import SceneError
from .antenna import PATTERNS
from .materials import Material, material_by_name
from .trajectory import Trajectory, lane_pass, random_acceleration, waypoints

Vec3 = tuple[float, float, float]

#: A point closer than this to a building's interior counts as inside [m].
INSIDE_TOL_M = 1e-6


@dataclass(frozen=True)
class Box:
    """Axis-aligned box building: centre_m [m], size_m [m] (full extents along x, y, z)."""

    centre_m: Vec3
    size_m: Vec3
    material: Material

    @property
    def lo_m(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.centre_m) - 0.5 * np.asarray(self.size_m)

    @property
    def hi_m(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.centre_m) + 0.5 * np.asarray(self.size_m)

    def contains(self, point_m: npt.ArrayLike, tol_m: float = INSIDE_TOL_M) -> bool:
        """True if the point lies inside the box or within tol_m of its surface."""
        p = np.asarray(point_m, dtype=np.float64)
        return bool(np.all(p >= self.lo_m - tol_m) and np.all(p <= self.hi_m + tol_m))


@dataclass(frozen=True)
class LanePassSpec:
    """Straight lane pass along y (see :func:`trajectory.lane_pass`)."""

    x_m: float = 1.6
    height_m: float = 1.5
    y_start_m: float = -70.0
    y_end_m: float = 70.0
    speed_mps: float = 14.0
    kind: str = "lane_pass"

    def build(self) -> Trajectory:
        return lane_pass(
            x_m=self.x_m,
            height_m=self.height_m,
            y_start_m=self.y_start_m,
            y_end_m=self.y_end_m,
            speed_mps=self.speed_mps,
        )


@dataclass(frozen=True)
class RandomAccelerationSpec:
    """Constant velocity with random acceleration; ``seed`` seeds the trajectory's Generator."""

    start_m: Vec3
    velocity_mps: Vec3
    accel_std_mps2: float
    n_exchanges: int
    seed: int = 0
    kind: str = "random_acceleration"

    def build(self) -> Trajectory:
        rng = np.random.default_rng([self.seed, 0x7A])
        return random_acceleration(self.start_m, self.velocity_mps, self.accel_std_mps2, self.n_exchanges, rng)


@dataclass(frozen=True)
class WaypointSpec:
    """Constant speed along a polyline."""

    points_m: tuple[Vec3, ...]
    speed_mps: float
    kind: str = "waypoints"

    def build(self) -> Trajectory:
        return waypoints(self.points_m, self.speed_mps)


TrajectorySpec = LanePassSpec | RandomAccelerationSpec | WaypointSpec


@dataclass(frozen=True)
class Scene:
    """Everything the simulator needs, as immutable data (hashable, ``==`` by value).

    ``system`` is the radio configuration with the RSU pose and array of this scene; use
    :func:`make_scene` (or :func:`load_scene`) so that the two agree.
    """

    name: str
    ground_z_m: float
    ground_material: Material
    boxes: tuple[Box, ...]
    rsu_position_m: Vec3
    rsu_rpy_rad: Vec3
    n_z: int
    n_x: int
    rsu_pattern: str
    cru_pattern: str
    trajectory: TrajectorySpec
    system: SystemConfig

    def __post_init__(self) -> None:
        sys_ = self.system
        if (sys_.rsu_position_m, sys_.rsu_rpy_rad, sys_.n_z, sys_.n_x) != (
            self.rsu_position_m,
            self.rsu_rpy_rad,
            self.n_z,
            self.n_x,
        ):
            raise SceneError("system disagrees with the scene's RSU pose or array; build scenes with make_scene()")

    def __hash__(self) -> int:
        # the tracer's caches look the scene up on every call: hash the fields once
        cached = self.__dict__.get("_hash")
        if cached is None:
            cached = hash(tuple(getattr(self, f.name) for f in fields(self)))
            object.__setattr__(self, "_hash", cached)
        return int(cached)

    def __getstate__(self) -> dict[str, Any]:
        # str hashes differ between processes: never ship the cached hash to another one
        return {k: v for k, v in self.__dict__.items() if k != "_hash"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for k, v in state.items():
            object.__setattr__(self, k, v)

    @property
    def rotation(self) -> npt.NDArray[np.float64]:
        """RSU orientation R = Rz(yaw) Ry(pitch) Rx(roll), array local -> map [3, 3]."""
        return rotation_matrix(*self.rsu_rpy_rad)

    @property
    def rsu_position(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.rsu_position_m, dtype=np.float64)

    def build_trajectory(self) -> Trajectory:
        return self.trajectory.build()


# --------------------------------------------------------------------------- validation helpers
def _float(key: str, value: Any) -> float:
    if isinstance(value, bool):
        raise SceneError(f"{key}={value!r} must be a number")
    if isinstance(value, str):  # YAML 1.1 reads "5.9e9" (no exponent sign) as a string
        try:
            value = float(value)
        except ValueError:
            raise SceneError(f"{key}={value!r} must be a number") from None
    if not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise SceneError(f"{key}={value!r} must be a finite number")
    return float(value)


def _int(key: str, value: Any, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SceneError(f"{key}={value!r} must be an integer")
    if minimum is not None and value < minimum:
        raise SceneError(f"{key}={value!r} must be >= {minimum}")
    return int(value)


def _vec3(key: str, value: Any) -> Vec3:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise SceneError(f"{key}={value!r} must be a list of three numbers")
    x, y, z = (_float(f"{key}[{i}]", v) for i, v in enumerate(value))
    return (x, y, z)


def _mapping(key: str, value: Any, allowed: set[str], required: set[str] = frozenset()) -> dict[str, Any]:  # type: ignore[assignment]
    if not isinstance(value, dict):
        raise SceneError(f"{key}={value!r} must be a mapping")
    for k in value:
        if k not in allowed:
            raise SceneError(f"{key}.{k}={value[k]!r} is not a known key (known: {sorted(allowed)})")
    for k in sorted(required):
        if k not in value:
            raise SceneError(f"{key}.{k} is missing")
    return value


def _pattern(key: str, value: Any) -> str:
    if value not in PATTERNS:
        raise SceneError(f"{key}={value!r} is not an antenna pattern (known: {list(PATTERNS)})")
    return str(value)


def _material(key: str, value: Any, carrier_hz: float) -> Material:
    mat = material_by_name(str(value), key=key)
    f_ghz = carrier_hz / 1e9
    if not mat.f_min_ghz <= f_ghz <= mat.f_max_ghz:
        raise SceneError(
            f"{key}={value!r} is tabulated for {mat.f_min_ghz:g}..{mat.f_max_ghz:g} GHz, "
            f"not at the carrier {f_ghz:g} GHz"
        )
    return mat


def make_scene(
    *,
    name: str = "intersection",
    ground_z_m: float = 0.0,
    ground_material: Material,
    boxes: tuple[Box, ...],
    rsu_position_m: Vec3 = (0.0, 0.0, 10.0),
    rsu_rpy_rad: Vec3 = (0.0, 0.0, -math.pi / 2),
    n_z: int = 2,
    n_x: int = 4,
    spacing_z_m: float | None = None,
    spacing_x_m: float | None = None,
    rsu_pattern: str = "tr38901",
    cru_pattern: str = "iso",
    trajectory: TrajectorySpec | None = None,
    radio: dict[str, Any] | None = None,
) -> Scene:
    """Build and validate a scene (the checks of :func:`load_scene` on the geometry)."""
    radio = dict(radio or {})
    try:
        system = SystemConfig(
            **radio,
            n_z=n_z,
            n_x=n_x,
            spacing_z_m=spacing_z_m,
            spacing_x_m=spacing_x_m,
            rsu_position_m=rsu_position_m,
            rsu_rpy_rad=rsu_rpy_rad,
        )
    except ValueCheckError as exc:
        raise SceneError(f"radio/rsu: {exc}") from None
    traj_spec = trajectory if trajectory is not None else LanePassSpec()
    scene = Scene(
        name=name,
        ground_z_m=float(ground_z_m),
        ground_material=ground_material,
        boxes=tuple(boxes),
        rsu_position_m=system.rsu_position_m,
        rsu_rpy_rad=system.rsu_rpy_rad,
        n_z=int(n_z),
        n_x=int(n_x),
        rsu_pattern=rsu_pattern,
        cru_pattern=cru_pattern,
        trajectory=traj_spec,
        system=system,
    )
    _check_geometry(scene)
    return scene


def _check_geometry(scene: Scene) -> None:
    for i, box in enumerate(scene.boxes):
        if any(s <= 0 for s in box.size_m):
            raise SceneError(f"buildings[{i}].size_m={list(box.size_m)!r}: every size must be > 0")
        if box.hi_m[2] <= scene.ground_z_m:
            raise SceneError(
                f"buildings[{i}]: top z={box.hi_m[2]!r} m is not above the ground z_m={scene.ground_z_m!r}"
            )
    rsu = np.asarray(scene.rsu_position_m)
    if rsu[2] <= scene.ground_z_m:
        raise SceneError(
            f"rsu.position_m={list(scene.rsu_position_m)!r} is not above the ground z_m={scene.ground_z_m!r}"
        )
    for i, box in enumerate(scene.boxes):
        if box.contains(rsu):
            raise SceneError(f"rsu.position_m={list(scene.rsu_position_m)!r} lies inside buildings[{i}]")
    traj = scene.build_trajectory()
    for k in range(traj.n_exchanges):
        p = traj.positions_m[k]
        if p[2] <= scene.ground_z_m:
            raise SceneError(f"trajectory: exchange {k} position {p.tolist()!r} is not above the ground")
        for i, box in enumerate(scene.boxes):
            if box.contains(p):
                raise SceneError(
                    f"trajectory: exchange {k} position {p.tolist()!r} (the lane) lies inside buildings[{i}]"
                )


_TOP_KEYS = {"name", "radio", "ground", "buildings", "rsu", "cru", "trajectory", "source"}
_RADIO_KEYS = {
    "carrier_hz",
    "subcarrier_spacing_hz",
    "n_subcarriers",
    "n_symbols",
    "tx_power_dbm",
    "noise_psd_dbm_hz",
    "noise_figure_db",
}
_RADIO_INT = {"n_subcarriers", "n_symbols"}


def _radio(raw: Any) -> dict[str, Any]:
    data = _mapping("radio", raw if raw is not None else {}, _RADIO_KEYS)
    out: dict[str, Any] = {}
    for k, v in data.items():
        out[k] = _int(f"radio.{k}", v, minimum=1) if k in _RADIO_INT else _float(f"radio.{k}", v)
    for k in ("carrier_hz", "subcarrier_spacing_hz"):
        if k in out and out[k] <= 0:
            raise SceneError(f"radio.{k}={data[k]!r} must be > 0")
    return out


def _trajectory(raw: Any) -> TrajectorySpec:
    kinds = ("lane_pass", "random_acceleration", "waypoints")
    if raw is None:
        return LanePassSpec()
    if not isinstance(raw, dict) or raw.get("kind") not in kinds:
        got = raw.get("kind") if isinstance(raw, dict) else raw
        raise SceneError(f"trajectory.kind={got!r} must be one of {list(kinds)}")
    kind = raw["kind"]
    if kind == "lane_pass":
        d = _mapping("trajectory", raw, {"kind", "x_m", "height_m", "y_start_m", "y_end_m", "speed_mps"})
        kw = {k: _float(f"trajectory.{k}", v) for k, v in d.items() if k != "kind"}
        if kw.get("speed_mps", 14.0) <= 0:
            raise SceneError(f"trajectory.speed_mps={d['speed_mps']!r} must be > 0")
        return LanePassSpec(**kw)  # type: ignore[arg-type]
    if kind == "random_acceleration":
        d = _mapping(
            "trajectory",
            raw,
            {"kind", "start_m", "velocity_mps", "accel_std_mps2", "n_exchanges", "seed"},
            {"start_m", "velocity_mps", "accel_std_mps2", "n_exchanges"},
        )
        sigma = _float("trajectory.accel_std_mps2", d["accel_std_mps2"])
        if sigma < 0:
            raise SceneError(f"trajectory.accel_std_mps2={d['accel_std_mps2']!r} must be >= 0")
        return RandomAccelerationSpec(
            start_m=_vec3("trajectory.start_m", d["start_m"]),
            velocity_mps=_vec3("trajectory.velocity_mps", d["velocity_mps"]),
            accel_std_mps2=sigma,
            n_exchanges=_int("trajectory.n_exchanges", d["n_exchanges"], minimum=1),
            seed=_int("trajectory.seed", d.get("seed", 0), minimum=0),
        )
    d = _mapping("trajectory", raw, {"kind", "points_m", "speed_mps"}, {"points_m", "speed_mps"})
    pts = d["points_m"]
    if not isinstance(pts, list) or len(pts) < 2:
        raise SceneError(f"trajectory.points_m={pts!r} must be a list of at least two [x, y, z] points")
    speed = _float("trajectory.speed_mps", d["speed_mps"])
    if speed <= 0:
        raise SceneError(f"trajectory.speed_mps={d['speed_mps']!r} must be > 0")
    return WaypointSpec(
        points_m=tuple(_vec3(f"trajectory.points_m[{i}]", p) for i, p in enumerate(pts)), speed_mps=speed
    )


def scene_from_dict(data: Any) -> Scene:
    """Build a scene from the parsed YAML mapping (module doc); errors name key and value."""
    data = _mapping("scene", data, _TOP_KEYS, {"ground", "buildings", "rsu"})
    radio = _radio(data.get("radio"))
    carrier_hz = radio.get("carrier_hz", SystemConfig().carrier_hz)
    ground = _mapping("ground", data["ground"], {"z_m", "material"}, {"material"})
    ground_z = _float("ground.z_m", ground.get("z_m", 0.0))
    ground_mat = _material("ground.material", ground["material"], carrier_hz)
    raw_boxes = data["buildings"]
    if raw_boxes is None:
        raw_boxes = []
    if not isinstance(raw_boxes, list):
        raise SceneError(f"buildings={raw_boxes!r} must be a list")
    boxes = []
    for i, b in enumerate(raw_boxes):
        key = f"buildings[{i}]"
        bd = _mapping(key, b, {"centre_m", "size_m", "material", "name"}, {"centre_m", "size_m", "material"})
        size = _vec3(f"{key}.size_m", bd["size_m"])
        if any(s <= 0 for s in size):
            raise SceneError(f"{key}.size_m={bd['size_m']!r}: every size must be > 0")
        boxes.append(
            Box(
                _vec3(f"{key}.centre_m", bd["centre_m"]), size, _material(f"{key}.material", bd["material"], carrier_hz)
            )
        )
    rsu = _mapping("rsu", data["rsu"], {"position_m", "rpy_deg", "rpy_rad", "array", "pattern"}, {"position_m"})
    if "rpy_deg" in rsu and "rpy_rad" in rsu:
        raise SceneError(f"rsu: give rpy_deg={rsu['rpy_deg']!r} or rpy_rad={rsu['rpy_rad']!r}, not both")
    if "rpy_rad" in rsu:
        rpy = _vec3("rsu.rpy_rad", rsu["rpy_rad"])
    else:
        deg = _vec3("rsu.rpy_deg", rsu.get("rpy_deg", [0.0, 0.0, -90.0]))
        rpy = (math.radians(deg[0]), math.radians(deg[1]), math.radians(deg[2]))
    array = _mapping("rsu.array", rsu.get("array", {}), {"n_z", "n_x", "spacing_z_m", "spacing_x_m"})
    n_z = _int("rsu.array.n_z", array.get("n_z", 2), minimum=1)
    n_x = _int("rsu.array.n_x", array.get("n_x", 4), minimum=1)
    spacing: dict[str, float | None] = {}
    for k in ("spacing_z_m", "spacing_x_m"):
        v = array.get(k)
        spacing[k] = None if v is None else _float(f"rsu.array.{k}", v)
        if spacing[k] is not None and spacing[k] <= 0:  # type: ignore[operator]
            raise SceneError(f"rsu.array.{k}={v!r} must be > 0")
    cru = _mapping("cru", data.get("cru", {}) or {}, {"pattern"})
    name = data.get("name", "scene")
    if not isinstance(name, str):
        raise SceneError(f"name={name!r} must be a string")
    return make_scene(
        name=name,
        ground_z_m=ground_z,
        ground_material=ground_mat,
        boxes=tuple(boxes),
        rsu_position_m=_vec3("rsu.position_m", rsu["position_m"]),
        rsu_rpy_rad=rpy,
        n_z=n_z,
        n_x=n_x,
        spacing_z_m=spacing["spacing_z_m"],
        spacing_x_m=spacing["spacing_x_m"],
        rsu_pattern=_pattern("rsu.pattern", rsu.get("pattern", "tr38901")),
        cru_pattern=_pattern("cru.pattern", cru.get("pattern", "iso")),
        trajectory=_trajectory(data.get("trajectory")),
        radio=radio,
    )


def load_scene(path: str | Path) -> Scene:
    """Read a scene YAML file (module doc). Raises SceneError naming the key and the value."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SceneError(f"scene_file={str(path)!r} cannot be read: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SceneError(f"scene_file={str(path)!r} is not valid YAML: {exc}") from None
    return scene_from_dict(data)


def default_scene() -> Scene:
    """The paper's intersection (docs/conventions.md, "Frames and geometry"); equal to
    load_scene(config/scenes/intersection.yaml)."""
    brick = material_by_name("brick")
    boxes = tuple(
        Box((sx * 45.0, sy * 45.0, 15.0), (50.0, 50.0, 30.0), brick) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    )
    return make_scene(
        name="intersection",
        ground_z_m=0.0,
        ground_material=material_by_name("concrete"),
        boxes=boxes,
        rsu_position_m=(0.0, 0.0, 10.0),
        rsu_rpy_rad=(0.0, 0.0, math.radians(-90.0)),
        n_z=2,
        n_x=4,
        rsu_pattern="tr38901",
        cru_pattern="iso",
        trajectory=LanePassSpec(),
        radio={f.name: getattr(SystemConfig(), f.name) for f in fields(SystemConfig) if f.name in _RADIO_KEYS},
    )


def scene_markers(scene: Scene) -> SceneMarkers:
    """What /v2x/scene shows: the boxes, the RSU reference point and the trajectory polyline."""
    return SceneMarkers(
        centres_m=np.array([b.centre_m for b in scene.boxes], dtype=np.float64).reshape(-1, 3),
        sizes_m=np.array([b.size_m for b in scene.boxes], dtype=np.float64).reshape(-1, 3),
        rsu_position_m=np.asarray(scene.rsu_position_m, dtype=np.float64),
        lane_points_m=scene.build_trajectory().positions_m,
    )
