"""ROS 2 parameters generated from settings schemas (:mod:`v2x_msgs_py.core.schema`).

:func:`declare_settings` declares every setting of the given schema dataclasses on a node as a
read-only parameter with a ``ParameterDescriptor`` (type, description with unit, range,
choices), after checking the node's overrides (``-p``, ``--params-file``,
``parameter_overrides``) with the schema, and returns one dataclass instance per schema;
:func:`read_settings` reads a schema back from a node's parameters. An
override that is ill-typed, out of range or names no setting raises one error naming the
parameter and the value, before anything else of the node exists. An integer given for a
float setting (``-p sigma_a_mps2:=1``) is taken as that float. The schema is the one source
of truth: a field added to a schema dataclass with :func:`~v2x_msgs_py.core.schema.setting`
metadata is a parameter of every node that declares the schema. (docs/parameters.md)
"""

from __future__ import annotations

import math
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from .core import schema
from .core.schema import Kind, Setting
from .errors import SettingError, V2xError

_ROS_TYPES = {
    Kind.BOOL: ParameterType.PARAMETER_BOOL,
    Kind.INT: ParameterType.PARAMETER_INTEGER,
    Kind.FLOAT: ParameterType.PARAMETER_DOUBLE,
    Kind.STR: ParameterType.PARAMETER_STRING,
    Kind.FLOATS: ParameterType.PARAMETER_DOUBLE_ARRAY,
    Kind.STRS: ParameterType.PARAMETER_STRING_ARRAY,
}
_INT64 = 2**63 - 1
#: Parameters rclpy declares on every node itself.
ROS_OWN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})


def descriptor(item: Setting) -> ParameterDescriptor:
    """The read-only ParameterDescriptor of a setting (description carries unit and range)."""
    spec = item.spec
    text = spec.description
    if spec.unit:
        text += f" [{spec.unit}]"
    bounds = item.bounds_text()
    if bounds:
        text += f"; {bounds}"
    desc = ParameterDescriptor(name=item.ros_name, type=_ROS_TYPES[item.kind], description=text, read_only=True)
    if spec.choices:
        desc.additional_constraints = f"one of {list(spec.choices)}"
    scalar_range = item.kind in (Kind.INT, Kind.FLOAT) and spec.none_as is None
    if scalar_range and (spec.lo is not None or spec.hi is not None):
        if item.kind is Kind.INT:
            lo = -_INT64 if spec.lo is None else math.ceil(spec.lo)
            hi = _INT64 if spec.hi is None else math.floor(spec.hi)
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            lo_f = -math.inf if spec.lo is None else float(spec.lo)
            hi_f = math.inf if spec.hi is None else float(spec.hi)
            desc.floating_point_range = [FloatingPointRange(from_value=lo_f, to_value=hi_f, step=0.0)]
    return desc


def _override_value(param: Parameter, item: Setting) -> Any:
    value = param.value
    if value is None and item.kind in (Kind.FLOATS, Kind.STRS):
        return []  # `-p name:=[]` parses as NOT_SET
    return value


def declare_settings(node: Node, *schemas: type, error: type[V2xError] = SettingError) -> list[Any]:
    """Declare every setting of ``schemas`` on ``node`` and return one instance of each,
    built with the node's defaults (:attr:`~v2x_msgs_py.core.schema.Spec.ros_default`) and its
    checked overrides. Raises ``error`` (one line naming the parameter and the value) for an
    override that is ill-typed, out of range or unknown, or when a schema refuses the values.
    """
    overrides: dict[str, Parameter] = dict(getattr(node, "_parameter_overrides", {}))
    seen: dict[str, str] = {}
    checked: list[dict[str, Any]] = []
    for cls in schemas:
        given: dict[str, Any] = {}
        for item in schema.settings_of(cls).values():
            if not item.spec.ros:
                continue
            name = item.ros_name
            if name in seen:
                raise TypeError(f"parameter {name!r} is declared by both {seen[name]} and {cls.__name__}")
            seen[name] = cls.__name__
            if name in overrides:
                try:
                    value = schema.check(item, _override_value(overrides[name], item), source="parameter ")
                except SettingError as exc:
                    raise error(str(exc)) from None
                given[item.name] = value
            else:
                value = schema.check(item, item.file_default())
            file_value = schema.to_file(item, value)
            if file_value == [] or file_value is None:
                file_value = schema.to_file(item, item.default)  # ROS cannot declare an empty array
            try:
                node.declare_parameter(name, file_value, descriptor(item), ignore_override=True)
            except (ParameterException, TypeError, ValueError) as exc:
                raise error(f"parameter {name}: {exc}") from None
        checked.append(given)
    unknown = [n for n in overrides if n not in seen and n not in ROS_OWN_PARAMETERS]
    if unknown:
        name = unknown[0]
        raise error(str(schema.unknown_key_error(name, overrides[name].value, seen, source="parameter ")))
    out = []
    for cls, given in zip(schemas, checked, strict=True):
        try:
            out.append(schema.build(cls, given, node_defaults=True))
        except V2xError as exc:
            if isinstance(exc, error):
                raise
            raise error(f"parameters: {exc}") from None
    return out


def read_settings(node: Node, cls: type, *, error: type[V2xError] = SettingError) -> Any:
    """The schema ``cls`` built from the node's current parameter values (read back), e.g. to
    report a running node's configuration; settings the node did not declare take the node
    defaults."""
    given: dict[str, Any] = {}
    for item in schema.settings_of(cls).values():
        if item.spec.ros and node.has_parameter(item.ros_name):
            try:
                given[item.name] = schema.check(item, node.get_parameter(item.ros_name).value, source="parameter ")
            except SettingError as exc:
                raise error(str(exc)) from None
    return schema.build(cls, given, node_defaults=True)


__all__ = ["ROS_OWN_PARAMETERS", "declare_settings", "descriptor", "read_settings"]
