"""The version of the code that computes a result, for cache keys (docs/sweeps.md, "Cache").

The package versions say nothing while the code is being developed, and a git commit is not
there in an installed package, so the version is a content hash: SHA-256 over the source of
every module that the numerical tasks import, found by following the ``import`` statements
(absolute ``v2x_*`` and relative ones; not those under ``if TYPE_CHECKING:``, which never
run, so a role's lazy API in its ``__init__`` adds nothing) from the tasks' modules (:data:`STUDY_ROOTS`,
:data:`MAP_ROOTS`) through the installed packages. A change to any of those files (the
simulator, the estimator, the tracker, the study) changes the version and so every cache key;
a change to a ROS node, a CLI, a document or the other graph's modules does not.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

#: Modules whose import closure computes a study's results (the tasks of core/engine.py).
STUDY_ROOTS: tuple[str, ...] = ("v2x_bringup.study.core.engine",)
#: ... and a bound map's (core/boundmap.py).
MAP_ROOTS: tuple[str, ...] = ("v2x_bringup.study.core.boundmap",)
#: Only modules of these top-level packages are followed (numpy & co are pinned elsewhere).
PACKAGES: tuple[str, ...] = ("v2x_msgs_py", "v2x_channel_sim", "v2x_estimator", "v2x_tracker", "v2x_bringup")


def _module_file(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
        return None
    return Path(spec.origin)


def _runtime_nodes(tree: ast.AST) -> Iterator[ast.AST]:
    """The nodes of ``tree`` but those under ``if TYPE_CHECKING:`` (never run)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            todo.extend(node.orelse)
        else:
            todo.extend(ast.iter_child_nodes(node))


def _imports(name: str, path: Path) -> set[str]:
    """Modules named by the import statements of ``name`` (at ``path``), resolved to absolute
    names; ``from a import b`` yields both ``a`` and ``a.b`` (b may be a submodule)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in _runtime_nodes(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            out.add(module)
            out.update(f"{module}.{alias.name}" for alias in node.names)
    return {m for m in out if m.split(".")[0] in PACKAGES}


def source_files(roots: tuple[str, ...] = STUDY_ROOTS) -> dict[str, Path]:
    """Module name -> source file of the import closure of ``roots`` (module doc)."""
    seen: dict[str, Path] = {}
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if path is None:
            continue
        seen[name] = path
        parent = name.rpartition(".")[0]
        todo.extend(m for m in _imports(name, path) | ({parent} if parent else set()) if m not in seen)
    return seen


@lru_cache(maxsize=4)
def code_version(roots: tuple[str, ...] = STUDY_ROOTS) -> str:
    """SHA-256 (hex, 16 digits) of the modules of :func:`source_files` of ``roots``, by name."""
    digest = hashlib.sha256()
    for name, path in sorted(source_files(roots).items()):
        digest.update(name.encode())
        digest.update(b"\0")
        digest.update(path.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()[:16]


def code_versions() -> tuple[str, str]:
    """(study, map) code versions: what a worker must share with the process driving it."""
    return code_version(STUDY_ROOTS), code_version(MAP_ROOTS)
