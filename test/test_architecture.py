"""Functional core, imperative shell: no module under any ``core/`` imports ROS, directly or
through another module of the project (relative imports included: ``from ..node import X``
in a core module counts as importing whatever ``node`` imports). Imports under ``if TYPE_CHECKING:``
never run: outside a core they are not followed (a role's lazy API in its ``__init__``,
v2x_bringup.lazy), inside one they count (a core does not even name ROS types); and a core
module imports no lazily exported name, which the checker could not follow."""

from __future__ import annotations

import ast
from collections.abc import Iterator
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


def _is_type_checking(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"


def _nodes(tree: ast.AST, *, typing: bool) -> Iterator[ast.AST]:
    """The nodes of ``tree``; with ``typing=False`` not those under ``if TYPE_CHECKING:``."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        todo.extend(node.orelse if _is_type_checking(node) and not typing else ast.iter_child_nodes(node))


def _imports(path: Path, roots: dict[str, Path]) -> set[str]:
    """Absolute names of everything ``path`` imports (relative imports resolved; for
    ``from X import y`` both ``X`` and ``X.y``, since y may be a submodule); typing-only
    imports count in a core module only."""
    me = _module_name(path, roots)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out: set[str] = set()
    for node in _nodes(ast.parse(path.read_text(), filename=str(path)), typing="core" in me.split(".")):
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


def lazy_exports(path: Path) -> set[str]:
    """Names a package ``__init__`` exports lazily (its ``if TYPE_CHECKING:`` imports)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    return {alias.asname or alias.name for node in tree.body if _is_type_checking(node)
            for stmt in ast.walk(node) if isinstance(stmt, ast.ImportFrom) for alias in stmt.names}


def lazy_names_imported(path: Path, src: Path = SRC) -> list[str]:
    """``package.name`` for every lazily exported name that the module at ``path`` imports."""
    roots = _package_roots(src)
    found = []
    for name in sorted(_imports(path, roots)):
        package, _, attr = name.rpartition(".")
        init = _module_file(package, roots) if package else None
        if init is not None and init.name == "__init__.py" and _module_file(name, roots) is None \
                and attr in lazy_exports(init):
            found.append(name)
    return found


CORE_FILES = sorted(p for p in SRC.rglob("*.py") if "core" in p.relative_to(SRC).parts)


def test_there_are_core_modules() -> None:
    assert len(CORE_FILES) >= 3


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: str(p.relative_to(SRC)))
def test_core_module_reaches_no_ros(path: Path) -> None:
    bad = forbidden_reach(path)
    assert not bad, f"{path.relative_to(SRC)} reaches " + "; ".join(
        f"{root} via {' -> '.join(chain)}" for root, chain in sorted(bad.items()))


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: str(p.relative_to(SRC)))
def test_core_module_imports_no_lazy_export(path: Path) -> None:
    bad = lazy_names_imported(path)
    assert not bad, f"{path.relative_to(SRC)} imports lazily exported {bad}: import the defining core module by path"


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
    (pkg / "role").mkdir()
    (pkg / "role" / "__init__.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..node import Node\n")
    (pkg / "role" / "leaf.py").write_text("import math\n")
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
        ("from ..role import leaf\n", set()),  # a package whose lazy API names a node: typing-only
        ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from rclpy.node import Node\n", {"rclpy"}),
    ],
)
def test_the_checker_follows_every_import_form(tmp_path: Path, source: str, expected: set[str]) -> None:
    probe = _probe_tree(tmp_path, source)
    assert set(forbidden_reach(probe, tmp_path)) == expected


def test_the_checker_finds_a_lazy_export_imported_by_a_core(tmp_path: Path) -> None:
    probe = _probe_tree(tmp_path, "from ..role import Node\nfrom ..role import leaf\n")
    assert lazy_names_imported(probe, tmp_path) == ["pkg_a.role.Node"]
