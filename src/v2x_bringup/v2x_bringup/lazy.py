"""Lazy public APIs of the role subpackages (PEP 562 module ``__getattr__``).

A role's ``__init__`` names its public API as ``from .module import name`` statements under
``if TYPE_CHECKING:`` (what a type checker and a reader see) and in ``__all__``;
``__getattr__ = exports(__name__, __file__)`` imports a name's module on its first use. So
importing a role, or its ``core`` (whose parent package the role is), runs no node, CLI or
ROS import: the core stays free of ROS (test/test_architecture.py) and a study task's code
version covers only the numerics (``study/core/codeversion.py``). Modules under a ``core/``
import another role's core modules by their path, not through the role's package
(test/bringup/test_layout.py).
"""

from __future__ import annotations

import ast
import importlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


def declared(init_file: str | Path) -> dict[str, tuple[str, str]]:
    """Exported name -> (module relative to the package, "" for the package itself; attribute
    or submodule) from the ``from . import`` statements of the ``if TYPE_CHECKING:`` block of
    ``init_file``."""
    tree = ast.parse(Path(init_file).read_text(encoding="utf-8"), filename=str(init_file))
    out: dict[str, tuple[str, str]] = {}
    for node in tree.body:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            for stmt in node.body:
                if isinstance(stmt, ast.ImportFrom) and stmt.level == 1:
                    out.update({a.asname or a.name: (stmt.module or "", a.name) for a in stmt.names})
    return out


def exports(package: str, init_file: str) -> Callable[[str], Any]:
    """The module ``__getattr__`` of ``package`` that imports its declared names on first use."""
    where = declared(init_file)

    def __getattr__(name: str) -> Any:
        try:
            module, attr = where[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        owner = f"{package}.{module}" if module else package
        if module and hasattr(mod := importlib.import_module(owner), attr):
            value = getattr(mod, attr)
        else:  # a submodule
            value = importlib.import_module(f"{owner}.{attr}")
        setattr(sys.modules[package], name, value)  # the next lookup is a plain attribute
        return value

    return __getattr__
