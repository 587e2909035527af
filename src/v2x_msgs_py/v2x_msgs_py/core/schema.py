"""Settings schema: one typed dataclass per block, each field carrying its default, unit, range
and description as metadata (docs/parameters.md).

A block's settings are a frozen dataclass whose fields are declared with :func:`setting`::

    @dataclass(frozen=True)
    class MotionSettings:
        sigma_a_mps2: float = setting(0.1, "acceleration noise std sigma_a", unit="m/s^2", lo=1e-6, hi=100.0)

Everything else is generated from that one place: the ROS parameters of a node with their
descriptors (:mod:`v2x_msgs_py.params`), reading them back, building the dataclass from a
section of a parameter file (:func:`build`, :func:`values`), checking one dotted setting of a
sweep grid (:func:`check`), and the parameter tables of docs/parameters.md (:func:`describe`).
Every error is one line naming the setting, where it came from and the value.

Value representations: a setting has a *core* value (what the dataclass holds: float, int,
str, bool, tuple of floats, a numpy matrix, or None) and a *file* value (what a YAML file or a
ROS parameter holds: a scalar or a flat list). :func:`check` takes either and returns the core
value; :func:`to_file` maps a core value back. ``none_as`` names the file value that stands for
None (e.g. ``0.0`` = off), ``shape`` a matrix stored row-major, ``codec="diagonal"`` a matrix
stored as its diagonal.

No ROS import here (functional core).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, dataclass
from enum import StrEnum
from functools import cache
from typing import Any

import numpy as np

from ..errors import SettingError

#: Key of the field metadata that holds a :class:`Spec`.
SCHEMA_KEY = "v2x_setting"


class _Unset:
    """Marks a Spec attribute that was not given (None is a meaningful value)."""

    def __repr__(self) -> str:
        return "UNSET"


UNSET: Any = _Unset()


class Kind(StrEnum):
    """Value kinds of a setting (the ROS parameter type follows from it)."""

    BOOL = "bool"
    INT = "int"
    FLOAT = "float"
    STR = "str"
    FLOATS = "float[]"
    STRS = "str[]"


@dataclass(frozen=True)
class Spec:
    """What a setting means and which values it takes (the metadata of one field).

    description: one line; unit: "m", "s", "Hz", "dB", "rad", "1" (a count or ratio), "" (none);
    lo / hi: inclusive bounds (``lo_open`` / ``hi_open`` make them exclusive; for arrays they
    apply to every element); choices: the allowed strings; length: exact number of elements of
    an array; none_as: the file value that stands for None; shape / codec: a matrix stored
    row-major (``shape``) or as its diagonal (``codec="diagonal"``); when: (other setting, value):
    the setting applies only when the other one has that value (else the dataclass default is
    used); group: what the setting belongs to (docs, and the selections of the study); ros:
    False for a setting that is not a ROS parameter of the node (set by code only); ros_name:
    the parameter's name when it differs from the field's; ros_default: the parameter's default
    (file representation) when the node's default differs from the dataclass's.
    """

    description: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] | None = None
    length: int | None = None
    none_as: Any = None
    shape: tuple[int, ...] | None = None
    codec: str = ""
    when: tuple[str, Any] | None = None
    group: str = ""
    ros: bool = True
    ros_name: str = ""
    ros_default: Any = UNSET
    kind: Kind | None = None


def setting(
    default: Any = MISSING,
    description: str = "",
    *,
    default_factory: Any = MISSING,
    **spec: Any,
) -> Any:
    """A dataclass field with its :class:`Spec` as metadata (keyword arguments of Spec)."""
    if not description:
        raise TypeError("setting() needs a description")
    meta = {SCHEMA_KEY: Spec(description, **spec)}
    if default_factory is not MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclass(frozen=True)
class Setting:
    """One setting of a schema: field name, kind, whether None is allowed, default, spec."""

    name: str
    kind: Kind
    optional: bool
    default: Any
    spec: Spec

    @property
    def ros_name(self) -> str:
        return self.spec.ros_name or self.name

    def file_default(self) -> Any:
        """Default in the file/ROS representation (the node's default)."""
        if self.spec.ros_default is not UNSET:
            return self.spec.ros_default
        return to_file(self, self.default)

    def bounds_text(self) -> str:
        """``[lo, hi]``, ``(0, inf)``, ``one of [...]``... ('' when unconstrained)."""
        s = self.spec
        if s.choices:
            return f"one of {list(s.choices)}"
        if s.lo is None and s.hi is None:
            return ""
        lo = "-inf" if s.lo is None else _bound(s.lo, self.kind)
        hi = "inf" if s.hi is None else _bound(s.hi, self.kind)
        return f"{'(' if s.lo_open or s.lo is None else '['}{lo}, {hi}{')' if s.hi_open or s.hi is None else ']'}"


def _bound(x: float, kind: Kind) -> str:
    """A bound as the user writes it: integers in full (1048576), floats short (1e-06)."""
    if kind is Kind.INT and float(x).is_integer():
        return str(int(x))
    return f"{x:g}"


def _kind_of(annotation: Any, spec: Spec, name: str) -> tuple[Kind, bool]:
    """(kind, optional) from a field's type annotation (or ``spec.kind`` for ``Any`` fields)."""
    optional = False
    ann = annotation
    origin = typing.get_origin(ann)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(ann) if a is not type(None)]
        optional = len(args) < len(typing.get_args(ann))
        ann = args[0] if len(args) == 1 else Any
        origin = typing.get_origin(ann)
    if spec.kind is not None:
        return spec.kind, optional or spec.none_as is not None
    simple = {bool: Kind.BOOL, int: Kind.INT, float: Kind.FLOAT, str: Kind.STR}
    if ann in simple:
        return simple[ann], optional
    if origin is tuple:
        items = {a for a in typing.get_args(ann) if a is not Ellipsis}
        if items <= {float, int}:
            return Kind.FLOATS, optional
        if items == {str}:
            return Kind.STRS, optional
    raise TypeError(f"setting {name}: type {annotation!r} needs Spec(kind=...)")


@cache
def settings_of(cls: type) -> dict[str, Setting]:
    """The settings of a schema dataclass, in field order (fields without a Spec excluded)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    out: dict[str, Setting] = {}
    for f in dataclasses.fields(cls):
        spec = f.metadata.get(SCHEMA_KEY)
        if spec is None:
            continue
        kind, optional = _kind_of(hints[f.name], spec, f.name)
        if f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            raise TypeError(f"setting {cls.__name__}.{f.name} has no default")
        out[f.name] = Setting(f.name, kind, optional, default, spec)
    return out


def internal_fields(cls: type) -> list[str]:
    """Fields of ``cls`` that carry no Spec (not settings: set by code only)."""
    return [f.name for f in dataclasses.fields(cls) if SCHEMA_KEY not in f.metadata]


# --------------------------------------------------------------------------- checking one value
def _where(source: str, name: str) -> str:
    return f"{source}{name}" if source else name


def _fail(item: Setting, value: Any, problem: str, source: str) -> SettingError:
    unit = f" [{item.spec.unit}]" if item.spec.unit not in ("", "1") else ""
    return SettingError(f"{_where(source, item.ros_name)}={_show(value)} {problem}{unit}")


def _show(value: Any) -> str:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _in_range(item: Setting, x: float) -> bool:
    s = item.spec
    if s.lo is not None and (x < s.lo or (s.lo_open and x == s.lo)):
        return False
    return not (s.hi is not None and (x > s.hi or (s.hi_open and x == s.hi)))


def _number(item: Setting, value: Any, source: str, *, integer: bool, shown: Any = None) -> float | int:
    shown = value if shown is None else shown
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        what = "an integer" if integer else "a number"
        return _raise(_fail(item, shown, f"must be {what}", source))
    if integer:
        if not isinstance(value, (int, np.integer)):
            return _raise(_fail(item, shown, "must be an integer (no decimal point)", source))
        out: float | int = int(value)
    else:
        out = float(value)
        if not math.isfinite(out):
            return _raise(_fail(item, shown, "must be a finite number", source))
    if not _in_range(item, float(out)):
        return _raise(_fail(item, shown, f"is outside {item.bounds_text()}", source))
    return out


def _raise(exc: SettingError) -> Any:
    raise exc


def check(item: Setting, value: Any, *, source: str = "") -> Any:
    """The core value of ``value`` (file or core representation), or a :class:`SettingError`
    naming ``source`` + the setting and the value. ``source`` is a prefix such as
    ``"config/x.yaml: tracker."`` or ``"parameter "``."""
    s = item.spec
    if value is None or (s.none_as is not None and _equal(value, s.none_as)):
        if item.optional:
            return None
        return _raise(_fail(item, value, "must be given (no null)", source))
    if item.kind is Kind.BOOL:
        if not isinstance(value, (bool, np.bool_)):
            return _raise(_fail(item, value, "must be true or false", source))
        return bool(value)
    if item.kind is Kind.INT:
        return _number(item, value, source, integer=True)
    if item.kind is Kind.FLOAT:
        return _number(item, value, source, integer=False)
    if item.kind is Kind.STR:
        if not isinstance(value, str):
            return _raise(_fail(item, value, "must be a string", source))
        if s.choices is not None and value not in s.choices:
            return _raise(_fail(item, value, f"is not one of {list(s.choices)}", source))
        return value
    if item.kind is Kind.STRS:
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            return _raise(_fail(item, value, "must be a list of strings", source))
        if not all(isinstance(v, str) for v in value):
            return _raise(_fail(item, value, "must be a list of strings", source))
        return tuple(value)
    return _floats(item, value, source)


def _floats(item: Setting, value: Any, source: str) -> Any:
    s = item.spec
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple, np.ndarray)):
        return _raise(_fail(item, value, "must be a list of numbers", source))
    arr_in = np.asarray(value, dtype=object)
    if s.shape is not None and arr_in.shape == s.shape:
        flat = list(arr_in.ravel())
        matrix_given = True
    elif s.codec == "diagonal" and arr_in.ndim == 2:
        if arr_in.shape[0] != arr_in.shape[1] or np.any(arr_in.astype(np.float64) != np.diag(np.diag(arr_in))):
            return _raise(_fail(item, value, "must be a diagonal matrix or its diagonal", source))
        flat = list(np.diag(arr_in))
        matrix_given = False
    else:
        if arr_in.ndim != 1:
            return _raise(_fail(item, value, "must be a flat list of numbers", source))
        flat = list(arr_in)
        matrix_given = False
    numbers = [_number(item, v, source, integer=False, shown=value) for v in flat]
    want = s.length
    if s.shape is not None and not matrix_given:
        want = int(np.prod(s.shape))
    if want is not None and len(numbers) != want:
        return _raise(_fail(item, value, f"must have {want} elements, not {len(numbers)}", source))
    if s.shape is not None:
        return np.array(numbers, dtype=np.float64).reshape(s.shape)
    if s.codec == "diagonal":
        return np.diag(np.array(numbers, dtype=np.float64))
    return tuple(numbers)


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    try:
        return bool(a == b)
    except (TypeError, ValueError):
        return False


def to_file(item: Setting, value: Any) -> Any:
    """The file/ROS representation of a core value (None -> ``none_as``)."""
    if value is None:
        return item.spec.none_as
    if item.kind in (Kind.FLOATS, Kind.STRS):
        arr = np.asarray(value)
        if item.spec.codec == "diagonal" and arr.ndim == 2:
            arr = np.diag(arr)
        if item.kind is Kind.FLOATS:
            return [float(v) for v in arr.ravel()]
        return [str(v) for v in arr.ravel()]
    if item.kind is Kind.FLOAT:
        return float(value)
    if item.kind is Kind.INT:
        return int(value)
    return value


# --------------------------------------------------------------------------- mappings
def by_file_name(cls: type) -> dict[str, Setting]:
    """The settings of ``cls`` keyed by their file/ROS name."""
    return {item.ros_name: item for item in settings_of(cls).values()}


def unknown_key_error(key: str, value: Any, known: Iterable[str], *, source: str = "") -> SettingError:
    """'<source>key=value is not a setting (did you mean ...?)'."""
    names = sorted(known)
    close = difflib.get_close_matches(key, names, n=3)
    hint = f"did you mean {', '.join(close)}?" if close else f"{len(names)} known, see docs/parameters.md"
    return SettingError(f"{_where(source, key)}={_show(value)} is not a setting ({hint})")


def values(
    cls: type,
    mapping: Mapping[str, Any],
    *,
    source: str = "",
    groups: Iterable[str] | None = None,
    exclude_groups: Iterable[str] = (),
) -> dict[str, Any]:
    """Core values (by field name) of the keys of ``mapping`` that are settings of ``cls``,
    checked; keys of other schemas are ignored (use :func:`unknown_keys` to refuse them).
    ``groups`` / ``exclude_groups`` select settings by :attr:`Spec.group`."""
    wanted = None if groups is None else set(groups)
    excluded = set(exclude_groups)
    out: dict[str, Any] = {}
    for key, raw in mapping.items():
        item = by_file_name(cls).get(key)
        if item is None or item.spec.group in excluded:
            continue
        if wanted is not None and item.spec.group not in wanted:
            continue
        out[item.name] = check(item, raw, source=source)
    return out


def unknown_keys(mapping: Mapping[str, Any], *schemas: type, extra: Iterable[str] = ()) -> list[str]:
    """Keys of ``mapping`` that are no setting of any of ``schemas`` (nor in ``extra``)."""
    known = set(extra)
    for cls in schemas:
        known |= set(by_file_name(cls))
    return [k for k in mapping if k not in known]


def build(cls: type, given: Mapping[str, Any], *, node_defaults: bool = False, **fixed: Any) -> Any:
    """An instance of ``cls`` from checked core values ``given`` (by field name) plus ``fixed``
    (core values set by code). Settings not given take the dataclass default, or with
    ``node_defaults`` the node's default (:attr:`Spec.ros_default`). A setting whose
    :attr:`Spec.when` condition does not hold takes the dataclass default."""
    kwargs: dict[str, Any] = {}
    items = settings_of(cls)
    for name, item in items.items():
        if name in given:
            kwargs[name] = given[name]
        elif node_defaults and item.spec.ros and item.spec.ros_default is not UNSET:
            kwargs[name] = check(item, item.spec.ros_default)
    kwargs.update(fixed)
    for name, item in items.items():
        if item.spec.when is not None and name in kwargs:
            other, wanted = item.spec.when
            current = kwargs.get(other, items[other].default if other in items else None)
            if current != wanted:
                kwargs.pop(name)
    return cls(**kwargs)


def describe(cls: type) -> list[dict[str, str]]:
    """Rows (name, type, default, unit, range, description) for a documentation table."""
    rows = []
    for item in settings_of(cls).values():
        if not item.spec.ros:
            continue
        extra = []
        if item.spec.when is not None:
            extra.append(f"used when {item.spec.when[0]} = {item.spec.when[1]!r}")
        text = item.spec.description + (f" ({'; '.join(extra)})" if extra else "")
        rows.append(
            {
                "name": item.ros_name,
                "type": item.kind.value,
                "default": json.dumps(item.file_default()),
                "unit": item.spec.unit,
                "range": item.bounds_text(),
                "description": text,
            }
        )
    return rows


__all__ = [
    "SCHEMA_KEY",
    "Kind",
    "Setting",
    "Spec",
    "build",
    "by_file_name",
    "check",
    "describe",
    "internal_fields",
    "setting",
    "settings_of",
    "to_file",
    "unknown_key_error",
    "unknown_keys",
    "values",
]
