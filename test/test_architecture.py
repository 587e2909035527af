"""Functional core, imperative shell: no module under any ``core/`` imports ROS."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
FORBIDDEN_ROOTS = {
    "rclpy",
    "rosbags",
    "mcap",
    "mcap_ros2",
    "builtin_interfaces",
    "std_msgs",
    "sensor_msgs",
    "geometry_msgs",
    "nav_msgs",
    "diagnostic_msgs",
    "visualization_msgs",
    "rosgraph_msgs",
}
CORE_FILES = sorted(p for p in SRC.rglob("*.py") if "core" in p.relative_to(SRC).parts)


def _imported_roots(path: Path) -> set[str]:
    roots: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_there_are_core_modules() -> None:
    assert len(CORE_FILES) >= 3


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: str(p.relative_to(SRC)))
def test_core_module_imports_no_ros(path: Path) -> None:
    bad = _imported_roots(path) & FORBIDDEN_ROOTS
    assert not bad, f"{path.relative_to(SRC)} imports {sorted(bad)}"


def test_the_checker_sees_a_forbidden_import(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text("import numpy\nfrom rclpy.node import Node\n")
    assert _imported_roots(probe) & FORBIDDEN_ROOTS == {"rclpy"}
