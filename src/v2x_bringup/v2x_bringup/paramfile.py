"""Reading the ROS parameter file of a scenario (config/intersection.yaml) outside ROS, so that
v2x-pipeline, v2x-study and a sweep configure themselves from the same file the nodes load and
check it against the same schemas (docs/parameters.md).

The file has one section per node of the graph (:data:`NODE_SCHEMAS`: channel_sim,
estimator_ul, estimator_dl, tracker, recorder, and player for a replay), each
``<node>: {ros__parameters: {name: value}}``. :func:`load` checks the whole file: YAML syntax,
the structure, every section and setting name, every value's type and range; each problem is
one :class:`~v2x_msgs_py.errors.SettingError` line naming the file, ``section.name`` and the
value. :func:`check_setting` checks one dotted setting (``tracker.sigma_a_mps2``) as a sweep
grid names it.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

import yaml
from v2x_channel_sim.core.scene import Scene, default_scene, load_scene
from v2x_channel_sim.core.settings import NODE_SCHEMAS as CHANNEL_SIM_SCHEMAS
from v2x_estimator.core.settings import NODE_SCHEMAS as ESTIMATOR_SCHEMAS
from v2x_msgs_py.core import schema
from v2x_msgs_py.errors import SettingError
from v2x_tracker.core.settings import NODE_SCHEMAS as TRACKER_SCHEMAS

from .recording import PlayerSettings, RecorderSettings

#: Section name (the node's name in v2x-pipeline's graph) -> the schemas of its parameters.
NODE_SCHEMAS: dict[str, tuple[type, ...]] = {
    "channel_sim": CHANNEL_SIM_SCHEMAS,
    "estimator_ul": ESTIMATOR_SCHEMAS,
    "estimator_dl": ESTIMATOR_SCHEMAS,
    "tracker": TRACKER_SCHEMAS,
    "recorder": (RecorderSettings,),
    "player": (PlayerSettings,),
}
#: Parameters every ROS node has (rclpy declares them).
ROS_PARAMETERS: dict[str, type] = {"use_sim_time": bool, "start_type_description_service": bool}
#: A section that applies to every node (ROS wildcard).
WILDCARD = "/**"


def _read(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise SettingError(f"parameter file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise SettingError(f"parameter file {path} cannot be read: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise SettingError(f"parameter file {path} is not valid YAML{where}: {problem}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise SettingError(f"parameter file {path} holds a {type(data).__name__}, expected node sections")
    return data


def _check_value(where: str, node: str, key: str, value: Any) -> Any:
    """The core value of one entry of a section (or a SettingError naming where, key, value)."""
    source = f"{where}{node}."
    if key in ROS_PARAMETERS:
        if not isinstance(value, ROS_PARAMETERS[key]):
            raise SettingError(f"{source}{key}={value!r} must be true or false")
        return value
    schemas = NODE_SCHEMAS[node] if node != WILDCARD else tuple({c for s in NODE_SCHEMAS.values() for c in s})
    for cls in schemas:
        item = schema.by_file_name(cls).get(key)
        if item is not None and item.spec.ros:
            return schema.check(item, value, source=source)
    known = {n for cls in schemas for n, it in schema.by_file_name(cls).items() if it.spec.ros} | set(ROS_PARAMETERS)
    raise schema.unknown_key_error(key, value, known, source=source)


@cache
def _load_cached(path: Path, mtime_ns: int) -> dict[str, dict[str, Any]]:
    data = _read(path)
    out: dict[str, dict[str, Any]] = {}
    for node, body in data.items():
        if node not in NODE_SCHEMAS and node != WILDCARD:
            raise SettingError(
                f"parameter file {path}: section {node!r} is no node of the graph (known: {sorted(NODE_SCHEMAS)})"
            )
        if not isinstance(body, dict) or not isinstance(body.get("ros__parameters"), dict) or len(body) != 1:
            raise SettingError(
                f"parameter file {path}: section {node!r} must hold exactly 'ros__parameters: {{name: value}}'"
                f" (found {sorted(body) if isinstance(body, dict) else repr(body)})"
            )
        params = body["ros__parameters"]
        for key, value in params.items():
            _check_value(f"{path}: ", node, str(key), value)
        out[node] = dict(params)
    return out


def load(params_file: Path | None) -> dict[str, dict[str, Any]]:
    """Every section's ``ros__parameters`` of a checked parameter file ({} without a file);
    raises :class:`SettingError` (one line naming file, section.key and value)."""
    if params_file is None:
        return {}
    path = Path(params_file)
    mtime = path.stat().st_mtime_ns if path.exists() else -1
    return _load_cached(path, mtime)


def section(params_file: Path | None, node: str) -> dict[str, Any]:
    """The checked ``ros__parameters`` of one node's section, wildcard entries first
    ({} without a file or section)."""
    data = load(params_file)
    return {**data.get(WILDCARD, {}), **data.get(node, {})}


def values(
    params_file: Path | None,
    node: str,
    cls: type,
    *,
    groups: tuple[str, ...] | None = None,
    exclude_groups: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Core values (by field name) of the settings of schema ``cls`` that the file's ``node``
    section gives, optionally selected by group (``v2x-study`` takes the tracker's ``motion``
    and ``gate`` groups)."""
    source = f"{params_file}: {node}."
    return schema.values(cls, section(params_file, node), source=source, groups=groups, exclude_groups=exclude_groups)


def check_setting(dotted: str, value: Any, *, source: str = "") -> Any:
    """Check ``<section>.<name>`` = value (a sweep grid entry); returns the core value or raises
    a one-line :class:`SettingError` naming the key and the value."""
    node, sep, key = dotted.partition(".")
    where = f"{source}: " if source else ""
    if not sep or node not in NODE_SCHEMAS:
        raise SettingError(f"{where}{dotted}={value!r}: expected <node>.<setting> with node one of "
                           f"{sorted(NODE_SCHEMAS)}")
    return _check_value(where, node, key, value)


def markdown_tables() -> str:
    """The parameter tables of docs/parameters.md, generated from the schemas (one table per
    schema, listed under the sections that use it)."""
    users: dict[type, list[str]] = {}
    for node, schemas in NODE_SCHEMAS.items():
        for cls in schemas:
            users.setdefault(cls, []).append(node)
    lines: list[str] = []
    for cls, nodes in users.items():
        module = cls.__module__
        lines += [f"### `{cls.__name__}` ({module}): {', '.join(nodes)}", ""]
        lines += ["| parameter | type | default | unit | range | description |", "|---|---|---|---|---|---|"]
        for row in schema.describe(cls):
            cells = [f"`{row['name']}`", row["type"], f"`{row['default']}`", row["unit"], row["range"],
                     row["description"]]  # fmt: skip
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
        internal = [n for n, it in schema.settings_of(cls).items() if not it.spec.ros]
        internal += schema.internal_fields(cls)
        if internal:
            lines += ["", f"Set by code only (no parameter): {', '.join(f'`{n}`' for n in internal)}."]
        lines.append("")
    return "\n".join(lines)


def scene(params_file: Path | None) -> Scene:
    """The scene channel_sim_node would load (its ``scene_file``, "" = the built-in one)."""
    scene_file = str(section(params_file, "channel_sim").get("scene_file", "") or "")
    return load_scene(Path(scene_file)) if scene_file else default_scene()


__all__ = ["NODE_SCHEMAS", "check_setting", "load", "markdown_tables", "scene", "section", "values"]


if __name__ == "__main__":
    print(markdown_tables())
