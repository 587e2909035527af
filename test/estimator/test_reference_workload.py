"""The reference workload of the benchmarks (bench/machine_speed.py) is frozen: standalone
numpy code that imports nothing of the project and does not change (speed ratios recorded in
bench/results/ stay comparable)."""

from __future__ import annotations

import ast
import hashlib
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[2] / "bench" / "machine_speed.py"
#: sha256 of the workload's code (the source text of its functions and constants, docstring
#: and comments outside them excluded): change it only together with every recorded
#: reference time.
FROZEN_SHA256 = "85eed298309be96eb8c9d064594a616293332f3d44bf5a8cca6511620e5ce180"


def _tree() -> ast.Module:
    return ast.parse(SOURCE.read_text())


def test_reference_workload_imports_nothing_of_the_project() -> None:
    names: set[str] = set()
    for node in ast.walk(_tree()):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add((node.module or "").split(".")[0])
    assert names <= {"__future__", "os", "math", "time", "numpy"}, names


def test_reference_workload_is_unchanged() -> None:
    text = SOURCE.read_text()
    body = [ast.get_source_segment(text, n) or "" for n in _tree().body if isinstance(n, (ast.FunctionDef, ast.Assign))]
    assert hashlib.sha256("\n".join(body).encode()).hexdigest() == FROZEN_SHA256
