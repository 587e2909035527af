"""Sweep grids: which settings a cell changes, validated before anything runs (docs/sweeps.md).

A grid file (YAML; ``config/sweeps/*.yaml``)::

    scene: ../scenes/intersection.yaml   # base scene (relative to this file); default built-in
    params: ../intersection.yaml         # base ROS parameter file; default: the study defaults
    runs: 20                             # runs per cell (``--runs`` overrides); default 100
    seed: 1                              # run i of every cell uses seed + i
    max_exchanges: null                  # truncate every run
    grid:                                # cartesian product of the listed values ...
      scene.rsu.rpy_deg[2]: [-90, -60, -30, 0]
      estimator.mode: [ml, sa-cpd]
    cells:                               # ... or an explicit list of cells (not both)
      - {scene.rsu.array.n_z: 2, scene.rsu.array.n_x: 4}

A setting is a dotted path:

- ``scene.<path>``: into the scene YAML (keys, ``[i]`` for a list element), e.g.
  ``scene.rsu.rpy_deg[2]`` (the yaw), ``scene.rsu.array.n_x``, ``scene.radio.tx_power_dbm``,
  ``scene.trajectory.speed_mps``; the scene loader validates the result (its message names
  the scene key);
- ``estimator.<field>``: an :class:`~v2x_estimator.core.estimator.EstimatorParams` field, for
  both links (as ``v2x-study --params`` reads the ``estimator_ul`` section), except the heights,
  which the study takes from the scene;
- ``tracker.<field>``: a :class:`~v2x_tracker.core.tracker.TrackerParams` field that the study
  does not set per method (:data:`STUDY_OWNED_TRACKER_FIELDS`).

:func:`setting_type` is the one place that says which settings exist and of which type.
Every error is one line naming the grid key, the offending value and what was expected.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
import re
import types
import typing
from dataclasses import dataclass
from typing import Any

import numpy as np
from v2x_channel_sim.core.scene import (
    LanePassSpec,
    RandomAccelerationSpec,
    Scene,
    WaypointSpec,
    scene_from_dict,
)
from v2x_estimator.core.estimator import EstimatorParams
from v2x_msgs_py.errors import V2xError
from v2x_msgs_py.types import SystemConfig
from v2x_tracker.core.tracker import TrackerParams

from ..errors import StudyError
from .study import StudyConfig, estimator_params, prior_for_run, tracker_params

#: Tracker fields the study sets itself for each method (and from the scene and the run).
STUDY_OWNED_TRACKER_FIELDS = frozenset(
    {
        "identification",
        "covariance_mode",
        "prior",
        "prior_mean",
        "prior_covariance",
        "prior_stamp_ns",
        "antenna_height_m",
        "fixed_covariance_m2",
        "per_exchange_covariance_m2",
    }
)
#: Estimator fields the study takes from the scene.
SCENE_OWNED_ESTIMATOR_FIELDS = frozenset({"rsu_height_m", "cru_height_m", "ground_z_m"})
GRID_KEYS = frozenset({"scene", "params", "runs", "seed", "max_exchanges", "grid", "cells", "name", "description"})
_SCENE_POSE_FIELDS = {"n_z", "n_x", "spacing_z_m", "spacing_x_m", "rsu_position_m", "rsu_rpy_rad"}


class GridError(StudyError):
    """A grid file names an unknown setting, an empty list or a value of the wrong type."""


def error(key: str, message: str) -> GridError:
    return GridError(f"grid: {key}: {message}")


# --------------------------------------------------------------------------- settings
def setting_type(key: str) -> Any:
    """The type a value of setting ``key`` must have (``typing`` form; ``Any`` for a scene
    path, which the scene loader checks). Raises GridError for an unknown setting."""
    block, _, name = key.partition(".")
    if block == "scene" and name:
        return Any
    if block == "estimator":
        hints = typing.get_type_hints(EstimatorParams)
        allowed = sorted(set(hints) - SCENE_OWNED_ESTIMATOR_FIELDS)
    elif block == "tracker":
        hints = typing.get_type_hints(TrackerParams)
        allowed = sorted(set(hints) - STUDY_OWNED_TRACKER_FIELDS)
    else:
        raise error(key, "not a setting: settings start with scene., estimator. or tracker. (the radio: scene.radio.)")
    if name not in allowed:
        raise error(key, f"not {'an' if block == 'estimator' else 'a'} {block} setting (known: {', '.join(allowed)})")
    return hints[name]


def _describe(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def check_value(key: str, value: Any, hint: Any) -> Any:
    """``value`` converted to ``hint`` (a YAML list -> tuple); GridError if it has the wrong type."""
    if hint is Any:
        return value
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return check_value(key, value, inner[0])
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise error(key, f"{value!r} must be a list of {len(args)} numbers")
        return tuple(check_value(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        str: isinstance(value, str),
    }.get(hint, True)
    if not ok:
        raise error(key, f"{value!r} must be {_describe(hint)}, not {type(value).__name__}")
    if hint is float:
        if not math.isfinite(float(value)):
            raise error(key, f"{value!r} must be a finite number")
        return float(value)
    return value


_PATH_TOKEN = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


def scene_path(key: str) -> list[str | int]:
    """``scene.rsu.rpy_deg[2]`` -> ["rsu", "rpy_deg", 2]."""
    rest = key.partition(".")[2]
    tokens: list[str | int] = []
    pos = 0
    for m in _PATH_TOKEN.finditer(rest):
        if m.start() != pos and rest[pos:m.start()] != ".":
            raise error(key, f"cannot read the path {rest!r}")
        tokens.append(m.group(1) if m.group(1) is not None else int(m.group(2)))
        pos = m.end()
    if pos != len(rest) or not tokens or not isinstance(tokens[0], str):
        raise error(key, f"cannot read the path {rest!r}")
    return tokens


def set_path(data: dict[str, Any], key: str, value: Any) -> None:
    """Set the scene setting ``key`` in the scene mapping ``data`` (in place); the mappings on
    the way are created, a list element must exist."""
    path = scene_path(key)
    node: Any = data
    for i, tok in enumerate(path):
        last = i == len(path) - 1
        where = key.partition(".")[0] + "." + ".".join(str(t) for t in path[: i + 1])
        if isinstance(tok, int):
            if not isinstance(node, list) or tok >= len(node):
                raise error(key, f"{where.rpartition('.')[0]} has no element [{tok}]")
            if last:
                node[tok] = value
            else:
                node = node[tok]
            continue
        if not isinstance(node, dict):
            raise error(key, f"{where.rpartition('.')[0]} is not a mapping")
        if last:
            node[tok] = value
        else:
            if node.get(tok) is None:
                node[tok] = {}
            node = node[tok]


# --------------------------------------------------------------------------- the scene as data
def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """The scene-file mapping of a scene (``scene_from_dict(scene_to_dict(s)) == s``)."""
    sys_ = scene.system
    radio = {
        f.name: getattr(sys_, f.name) for f in dataclasses.fields(SystemConfig) if f.name not in _SCENE_POSE_FIELDS
    }
    deg = [math.degrees(v) for v in scene.rsu_rpy_rad]
    exact = all(math.radians(d) == r for d, r in zip(deg, scene.rsu_rpy_rad, strict=True))
    array: dict[str, Any] = {"n_z": scene.n_z, "n_x": scene.n_x}
    for k in ("spacing_z_m", "spacing_x_m"):
        if getattr(sys_, k) is not None:
            array[k] = getattr(sys_, k)
    traj: dict[str, Any] = {
        f.name: _plain(getattr(scene.trajectory, f.name)) for f in dataclasses.fields(scene.trajectory)
    }
    assert isinstance(scene.trajectory, (LanePassSpec, RandomAccelerationSpec, WaypointSpec))
    return {
        "name": scene.name,
        "radio": radio,
        "ground": {"z_m": scene.ground_z_m, "material": scene.ground_material.name},
        "buildings": [
            {"centre_m": list(b.centre_m), "size_m": list(b.size_m), "material": b.material.name} for b in scene.boxes
        ],
        "rsu": {
            "position_m": list(scene.rsu_position_m),
            ("rpy_deg" if exact else "rpy_rad"): deg if exact else list(scene.rsu_rpy_rad),
            "array": array,
            "pattern": scene.rsu_pattern,
        },
        "cru": {"pattern": scene.cru_pattern},
        "trajectory": traj,
    }


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, (tuple, list)) else v


# --------------------------------------------------------------------------- grids
@dataclass(frozen=True)
class Base:
    """What every cell starts from: the scene mapping and the study settings."""

    scene: dict[str, Any]
    estimator: dict[str, Any]
    tracker: dict[str, Any]
    runs: int = 100
    seed: int = 1
    max_exchanges: int | None = None


@dataclass(frozen=True)
class Cell:
    """One cell: its settings (grid key -> value, in the grid's order) and the study job."""

    index: int
    settings: dict[str, Any]
    scene: Scene
    cfg: StudyConfig

    def label(self) -> str:
        return ", ".join(f"{k}={value_label(v)}" for k, v in self.settings.items())


def value_label(v: Any) -> str:
    """A setting value as text (mappings and lists as compact JSON)."""
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(_plain(v) if not isinstance(v, dict) else v, separators=(",", ":"))
    return str(v)


def _values(key: str, raw: Any) -> list[Any]:
    if not isinstance(raw, list):
        raise error(key, f"{raw!r} must be a list of values")
    if not raw:
        raise error(key, "the list of values is empty")
    return raw


def _build(base: Base, settings: dict[str, Any], index: int, label: str) -> Cell:
    scene_data = copy.deepcopy(base.scene)
    est = dict(base.estimator)
    trk = dict(base.tracker)
    for key, value in settings.items():
        block, _, name = key.partition(".")
        if block == "scene":
            set_path(scene_data, key, copy.deepcopy(value))
        elif block == "estimator":
            est[name] = value
        else:
            trk[name] = value
    try:
        scene = scene_from_dict(scene_data)
    except V2xError as exc:
        raise GridError(f"grid: {label}: scene: {exc}") from None
    try:
        estimator_params(scene, est)  # constructing the settings validates them
        tracker_params(trk, scene, "eeclb-nlos", "gated", prior_for_run(np.zeros(4), 0))
        cfg = StudyConfig(runs=base.runs, seed=base.seed, max_exchanges=base.max_exchanges, estimator=est, tracker=trk)
    except (V2xError, TypeError, ValueError) as exc:
        raise GridError(f"grid: {label}: {exc}") from None
    return Cell(index, dict(settings), scene, cfg)


def expand(data: Any, base: Base) -> list[Cell]:
    """The cells of a parsed grid file (module doc), every setting and cell validated."""
    if not isinstance(data, dict):
        raise GridError(f"grid file: {data!r} must be a mapping with a grid: or a cells: section")
    for k in data:
        if k not in GRID_KEYS:
            raise error(str(k), f"not a grid-file key (known: {', '.join(sorted(GRID_KEYS))})")
    if ("grid" in data) == ("cells" in data):
        raise GridError("grid file: give exactly one of grid: (a cartesian product) or cells: (a list of cells)")
    rows: list[dict[str, Any]] = []
    if "grid" in data:
        grid = data["grid"]
        if not isinstance(grid, dict) or not grid:
            raise error("grid", f"{grid!r} must be a non-empty mapping of setting -> list of values")
        columns: list[list[Any]] = []
        for key, raw in grid.items():
            hint = setting_type(str(key))
            columns.append([check_value(f"{key}[{i}]", v, hint) for i, v in enumerate(_values(str(key), raw))])
        rows = [dict(zip(map(str, grid), combo, strict=True)) for combo in itertools.product(*columns)]
        for key, column in zip(map(str, grid), columns, strict=True):
            for i, v in enumerate(column):  # each value alone on the base: the error names it
                _build(base, {key: v}, -1, f"{key}[{i}]={value_label(v)}")
    else:
        cells = data["cells"]
        if not isinstance(cells, list) or not cells:
            raise error("cells", f"{cells!r} must be a non-empty list of mappings setting -> value")
        for n, cell in enumerate(cells):
            if not isinstance(cell, dict) or not cell:
                raise error(f"cells[{n}]", f"{cell!r} must be a non-empty mapping setting -> value")
            row = {}
            for key, v in cell.items():
                row[str(key)] = check_value(f"cells[{n}].{key}", v, setting_type(str(key)))
            rows.append(row)
    out = []
    for index, row in enumerate(rows):
        label = "cells[{}] ({})".format(index, ", ".join(f"{k}={value_label(v)}" for k, v in row.items()))
        out.append(_build(base, row, index, label))
    return out


def swept_keys(cells: list[Cell]) -> list[str]:
    """Every setting some cell sets, in order of first appearance."""
    keys: dict[str, None] = {}
    for c in cells:
        keys.update(dict.fromkeys(c.settings))
    return list(keys)
