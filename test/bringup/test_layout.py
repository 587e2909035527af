"""v2x_bringup by role: each role's API is its ``__init__`` (lazy, v2x_bringup.lazy), a role
reaches another only through that API (its core modules: another role's core modules, by path),
no module imports another's private names, and importing a role or a core loads no ROS."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest
from v2x_bringup.lazy import declared

PACKAGE = Path(__file__).resolve().parents[2] / "src" / "v2x_bringup" / "v2x_bringup"
ROLES = ("recording", "evaluation", "study", "pipeline")
SHARED = {"errors", "paramfile", "outputs", "lazy"}
MODULES = sorted(p for p in PACKAGE.rglob("*.py"))


def _name(path: Path) -> str:
    parts = ["v2x_bringup", *path.relative_to(PACKAGE).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _project_imports(path: Path) -> list[tuple[str, str | None]]:
    """(absolute module, imported name or None) of every v2x_bringup import of ``path``,
    typing-only ones included."""
    me = _name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out: list[tuple[str, str | None]] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, None) for a in node.names if a.name.split(".")[0] == "v2x_bringup"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(parts + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module.split(".")[0] == "v2x_bringup":
                out += [(module, a.name) for a in node.names]
    return out


def _role(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ROLES else None


@pytest.mark.parametrize("role", ROLES)
def test_a_role_exports_what_it_declares(role: str) -> None:
    package = importlib.import_module(f"v2x_bringup.{role}")
    names = declared(PACKAGE / role / "__init__.py")
    assert sorted(package.__all__) == sorted(names)
    for name in package.__all__:
        assert getattr(package, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        _ = package.nothing


def test_the_package_holds_the_roles_and_the_shared_modules_only() -> None:
    top = {p.stem for p in PACKAGE.glob("*.py")} - {"__init__"}
    assert top == SHARED
    assert {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()} == set(ROLES)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_a_module_reaches_another_role_through_its_api(path: Path) -> None:
    me = _name(path)
    mine, core = _role(me), ".core" in me
    bad = []
    for module, name in _project_imports(path):
        if name is not None and name.startswith("_"):
            bad.append(f"{module}.{name} is private")
        other = _role(module)
        if other is None or other == mine:
            continue
        if core and module.startswith(f"v2x_bringup.{other}.core"):
            continue  # a core module uses another role's core by path (the import checkers see it)
        api = importlib.import_module(f"v2x_bringup.{other}").__all__
        if core or module != f"v2x_bringup.{other}" or name not in api:
            bad.append(f"{module} import {name} is not the API of {other} ({'a core path' if core else api})")
    assert not bad, bad


def test_importing_a_role_or_a_core_loads_no_ros() -> None:
    modules = [f"v2x_bringup.{r}" for r in ROLES] + [_name(p) for p in MODULES if ".core" in _name(p)]
    code = (f"import sys, importlib\nfor m in {modules!r}:\n    importlib.import_module(m)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosbags', 'sensor_msgs'))\n"
            "assert not bad, bad\n")
    rc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
