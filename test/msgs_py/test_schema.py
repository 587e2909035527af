"""The settings schema (docs/parameters.md): checking with one-line errors, file and core
representations, building with node defaults and conditions, selection by group."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from v2x_msgs_py.core import schema
from v2x_msgs_py.core.schema import Kind, setting
from v2x_msgs_py.errors import SettingError


@dataclass(frozen=True)
class Demo:
    rate_hz: float = setting(10.0, "rate", unit="Hz", lo=0.0, lo_open=True, hi=100.0)
    count: int = setting(3, "count", unit="1", lo=1, hi=9, group="g2")
    mode: str = setting("a", "mode", choices=("a", "b"), group="g1")
    on: bool = setting(True, "switch")
    off_m: float | None = setting(None, "0 = off", unit="m", lo=0.0, lo_open=True, none_as=0.0)
    triple: tuple[float, float, float] = setting((1.0, 2.0, 3.0), "three", length=3, lo=0.0)
    matrix: Any = setting(None, "2x2", kind=Kind.FLOATS, shape=(2, 2), ros_default=[1.0, 0.0, 0.0, 1.0],
                          when=("mode", "b"))
    diag: Any = setting(None, "diag", kind=Kind.FLOATS, length=2, codec="diagonal", ros_name="diag_values",
                        ros_default=[4.0, 9.0])
    names: tuple[str, ...] = setting(("x",), "names")
    internal: int = 0


S = schema.settings_of(Demo)


@pytest.mark.parametrize(
    ("name", "value", "words"),
    [
        ("rate_hz", 0.0, "outside (0, 100] [Hz]"),
        ("rate_hz", 100.5, "outside (0, 100]"),
        ("rate_hz", "fast", "must be a number"),
        ("rate_hz", math.inf, "finite"),
        ("rate_hz", True, "must be a number"),
        ("count", 2.0, "integer (no decimal point)"),
        ("count", 10, "outside [1, 9]"),
        ("mode", "c", "not one of ['a', 'b']"),
        ("on", 1, "true or false"),
        ("off_m", -1.0, "outside (0, inf)"),
        ("triple", [1.0, 2.0], "3 elements, not 2"),
        ("triple", [1.0, -2.0, 3.0], "outside [0, inf)"),
        ("triple", "abc", "list of numbers"),
        ("matrix", [1.0, 2.0, 3.0], "4 elements"),
        ("names", [1, 2], "list of strings"),
        ("diag", [[1.0, 2.0], [0.0, 1.0]], "diagonal"),
    ],
)
def test_check_names_the_setting_and_the_value(name: str, value: Any, words: str) -> None:
    with pytest.raises(SettingError) as exc:
        schema.check(S[name], value, source="f.yaml: demo.")
    text = str(exc.value)
    assert text.startswith(f"f.yaml: demo.{S[name].ros_name}=") and words in text, text
    assert "\n" not in text


def test_representations_round_trip() -> None:
    assert schema.check(S["rate_hz"], 20) == 20.0 and isinstance(schema.check(S["rate_hz"], 20), float)
    assert schema.check(S["off_m"], 0.0) is None and schema.check(S["off_m"], 0) is None
    assert schema.to_file(S["off_m"], None) == 0.0
    assert schema.check(S["triple"], [1, 2, 3]) == (1.0, 2.0, 3.0)
    m = schema.check(S["matrix"], [1.0, 2.0, 2.0, 5.0])
    np.testing.assert_array_equal(m, [[1.0, 2.0], [2.0, 5.0]])
    np.testing.assert_array_equal(schema.check(S["matrix"], m), m)  # a core value is accepted as is
    assert schema.to_file(S["matrix"], m) == [1.0, 2.0, 2.0, 5.0]
    d = schema.check(S["diag"], [4.0, 9.0])
    np.testing.assert_array_equal(d, np.diag([4.0, 9.0]))
    assert schema.to_file(S["diag"], d) == [4.0, 9.0]
    assert S["diag"].ros_name == "diag_values" and S["diag"].file_default() == [4.0, 9.0]
    assert schema.internal_fields(Demo) == ["internal"]
    for item in S.values():  # file default -> core -> file is the identity
        assert schema.to_file(item, schema.check(item, item.file_default())) == item.file_default()


def test_build_applies_node_defaults_and_when() -> None:
    plain = schema.build(Demo, {})
    assert plain.matrix is None and plain.diag is None  # library defaults
    node = schema.build(Demo, {}, node_defaults=True)
    assert node.matrix is None  # mode 'a': the matrix does not apply
    np.testing.assert_array_equal(node.diag, np.diag([4.0, 9.0]))
    node_b = schema.build(Demo, {"mode": "b"}, node_defaults=True)
    np.testing.assert_array_equal(node_b.matrix, np.eye(2))
    assert schema.build(Demo, {}, internal=5).internal == 5


def test_values_select_by_group_and_ignore_other_schemas() -> None:
    given = {"mode": "b", "count": 4, "rate_hz": 5, "pairing_timeout_s": 1.0}
    assert schema.values(Demo, given, groups=("g1", "g2")) == {"mode": "b", "count": 4}
    assert schema.values(Demo, given, exclude_groups=("g2",)) == {"mode": "b", "rate_hz": 5.0}
    assert schema.unknown_keys({"count": 1, "bogus": 2}, Demo) == ["bogus"]
    err = schema.unknown_key_error("rate", 1.0, schema.by_file_name(Demo), source="x: ")
    assert str(err).startswith("x: rate=1.0 is not a setting") and "did you mean rate_hz" in str(err)
