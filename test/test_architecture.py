"""Functional core, imperative shell: no module under any ``core/`` imports ROS, directly or
through another module of the project (relative imports included: ``from ..node import X``
in a core module counts as importing whatever ``node`` imports)."""

from __future__ import annotations

import ast
from functools import cache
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


def _package_roots(src: Path) -> dict[str, Path]:
    """Importable top-level package name -> its directory (src/<pkg>/<pkg>/__init__.py)."""
    return {p.parent.name: p.parent for p in src.glob("*/*/__init__.py")}


def _module_name(path: Path, roots: dict[str, Path]) -> str:
    for name, root in roots.items():
        if path.is_relative_to(root):
            rel = path.relative_to(root).with_suffix("")
            parts = [name, *rel.parts]
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    raise ValueError(f"{path} is not inside a package under {sorted(roots)}")


def _module_file(name: str, roots: dict[str, Path]) -> Path | None:
    """The source file of the project module ``name`` (None: not a project module)."""
    head, *rest = name.split(".")
    root = roots.get(head)
    if root is None:
        return None
    base = root.joinpath(*rest)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _imports(path: Path, roots: dict[str, Path]) -> set[str]:
    """Absolute names of everything ``path`` imports (relative imports resolved; for
    ``from X import y`` both ``X`` and ``X.y``, since y may be a submodule)."""
    me = _module_name(path, roots)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base_parts = parts[: len(parts) - (node.level - 1)]
                if len(base_parts) < 1:
                    raise ValueError(f"{path}: relative import beyond the top-level package")
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            out.add(base)
            out.update(f"{base}.{alias.name}" for alias in node.names)
    return out


def forbidden_reach(path: Path, src: Path = SRC) -> dict[str, list[str]]:
    """Forbidden root -> the chain of project modules through which ``path`` reaches it."""
    roots = _package_roots(src)

    @cache
    def direct(file: Path) -> frozenset[str]:
        return frozenset(_imports(file, roots))

    found: dict[str, list[str]] = {}
    start = _module_name(path, roots)
    seen = {path}
    stack: list[tuple[Path, list[str]]] = [(path, [start])]
    while stack:
        file, chain = stack.pop()
        for name in sorted(direct(file)):
            root = name.split(".")[0]
            if root in FORBIDDEN_ROOTS:
                found.setdefault(root, chain)
                continue
            # importing a.b.c runs a/__init__, a/b/__init__ and a/b/c
            parts = name.split(".")
            for depth in range(1, len(parts) + 1):
                sub = ".".join(parts[:depth])
                target = _module_file(sub, roots)
                if target is not None and target not in seen:
                    seen.add(target)
                    stack.append((target, [*chain, sub]))
    return found


CORE_FILES = sorted(p for p in SRC.rglob("*.py") if "core" in p.relative_to(SRC).parts)


def test_there_are_core_modules() -> None:
    assert len(CORE_FILES) >= 3


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: str(p.relative_to(SRC)))
def test_core_module_reaches_no_ros(path: Path) -> None:
    bad = forbidden_reach(path)
    assert not bad, f"{path.relative_to(SRC)} reaches " + "; ".join(
        f"{root} via {' -> '.join(chain)}" for root, chain in sorted(bad.items()))


def _probe_tree(tmp_path: Path, core_source: str) -> Path:
    pkg = tmp_path / "pkg_a" / "pkg_a"
    (pkg / "core").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "core" / "__init__.py").write_text("")
    (pkg / "sub").mkdir()
    (pkg / "sub" / "__init__.py").write_text("from ..node import Node\n")
    (pkg / "sub" / "leaf.py").write_text("import math\n")
    (pkg / "node.py").write_text("import numpy\nfrom rclpy.node import Node\n")
    (pkg / "helpers.py").write_text("from . import node\n")
    (pkg / "pure.py").write_text("import math\n")
    probe = pkg / "core" / "probe.py"
    probe.write_text(core_source)
    return probe


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("import numpy\nfrom rclpy.node import Node\n", {"rclpy"}),  # direct
        ("from ..node import Node\n", {"rclpy"}),  # relative, one level up
        ("from .. import helpers\n", {"rclpy"}),  # relative, through another module
        ("from pkg_a.helpers import node\n", {"rclpy"}),  # absolute, transitive
        ("from ..sub.leaf import math\n", {"rclpy"}),  # through a parent package's __init__
        ("from .. import pure\nimport numpy\n", set()),  # clean
    ],
)
def test_the_checker_follows_every_import_form(tmp_path: Path, source: str, expected: set[str]) -> None:
    probe = _probe_tree(tmp_path, source)
    assert set(forbidden_reach(probe, tmp_path)) == expected
