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
- ``estimator.<setting>``: an :class:`~v2x_estimator.core.estimator.EstimatorParams` setting,
  for both links (as ``v2x-study --params`` reads the ``estimator_ul`` section), except the
  geometry (heights), which the study takes from the scene;
- ``tracker.<setting>``: a :class:`~v2x_tracker.core.tracker.TrackerParams` setting of the
  motion model or the gate (the rest the study sets per method).

Which settings exist, of which type and range, is the parameter schema's
(v2x_msgs_py.core.schema, docs/parameters.md); :func:`setting` selects the study's by the groups
``v2x-study --params`` reads. Every error is one line naming the grid key, the offending value
and what was expected.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
import re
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
from v2x_msgs_py.core import schema
from v2x_msgs_py.core.schema import Setting
from v2x_msgs_py.errors import V2xError
from v2x_msgs_py.types import SystemConfig

from ...errors import StudyError
from .study import STUDY_SETTING_GROUPS, StudyConfig, estimator_params, prior_for_run, tracker_params

GRID_KEYS = frozenset({"scene", "params", "runs", "seed", "max_exchanges", "grid", "cells", "name", "description"})
_SCENE_POSE_FIELDS = {"n_z", "n_x", "spacing_z_m", "spacing_x_m", "rsu_position_m", "rsu_rpy_rad"}


class GridError(StudyError):
    """A grid file names an unknown setting, an empty list or a value of the wrong type."""


def error(key: str, message: str) -> GridError:
    return GridError(f"grid: {key}: {message}")


# --------------------------------------------------------------------------- settings
def setting(key: str) -> Setting | None:
    """The schema setting (docs/parameters.md) a grid key names: None for a scene path (the
    scene loader checks it); GridError for an unknown setting. The study's settings are those
    ``v2x-study --params`` reads (:data:`.study.STUDY_SETTING_GROUPS`)."""
    block, _, name = key.partition(".")
    if block == "scene" and name:
        return None
    if block not in STUDY_SETTING_GROUPS:
        raise error(key, "not a setting: settings start with scene., estimator. or tracker. (the radio: scene.radio.)")
    cls, groups, excluded = STUDY_SETTING_GROUPS[block]
    allowed = {
        n: item for n, item in schema.settings_of(cls).items()
        if item.spec.group not in excluded and (groups is None or item.spec.group in groups)
    }  # fmt: skip
    if name not in allowed:
        raise error(key, f"not {'an' if block == 'estimator' else 'a'} {block} setting (known: {', '.join(allowed)})")
    return allowed[name]


def check_value(key: str, value: Any, item: Setting | None) -> Any:
    """The core value of ``value`` for setting ``item`` (schema.check; a scene value as is);
    GridError naming ``key`` if it has the wrong type or lies out of range."""
    if item is None:
        return value
    try:
        return schema.check(item, value, source=f"{key}: ")
    except V2xError as exc:
        raise GridError(f"grid: {exc}") from None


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
    default_tracker: dict[str, Any] = dataclasses.field(default_factory=dict)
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
    dflt = dict(base.default_tracker)
    for key, value in settings.items():
        block, _, name = key.partition(".")
        if block == "scene":
            set_path(scene_data, key, copy.deepcopy(value))
        elif block == "estimator":
            est[name] = value
        else:  # the paper's rows and the default row alike
            trk[name] = value
            dflt[name] = value
    try:
        scene = scene_from_dict(scene_data)
    except V2xError as exc:
        raise GridError(f"grid: {label}: scene: {exc}") from None
    try:
        estimator_params(scene, est)  # constructing the settings validates them
        tracker_params(trk, scene, "eeclb-nlos", "gated", prior_for_run(np.zeros(4), 0))
        cfg = StudyConfig(runs=base.runs, seed=base.seed, max_exchanges=base.max_exchanges, estimator=est, tracker=trk,
                          default_tracker=dflt)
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
            item = setting(str(key))
            columns.append([check_value(f"{key}[{i}]", v, item) for i, v in enumerate(_values(str(key), raw))])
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
                row[str(key)] = check_value(f"cells[{n}].{key}", v, setting(str(key)))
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
