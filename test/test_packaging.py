"""Every package builds with colcon (ament_python) and installs its declared executables
under install/<pkg>/lib/<pkg>/, which is where ``ros2 run <pkg> <exe>`` looks."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["v2x_msgs_py", "v2x_channel_sim", "v2x_estimator", "v2x_tracker", "v2x_bringup"]


def _console_scripts(pkg: str) -> list[tuple[str, str]]:
    tree = ast.parse((ROOT / "src" / pkg / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == "entry_points":
            entry = ast.literal_eval(node.value)
            return [tuple(s.replace(" ", "").split("=", 1)) for s in entry.get("console_scripts", [])]  # type: ignore[misc]
    return []


@pytest.mark.parametrize("pkg", PACKAGES)
def test_package_is_ament_python(pkg: str) -> None:
    base = ROOT / "src" / pkg
    root = ET.parse(base / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == pkg
    assert root.findtext("export/build_type") == "ament_python"
    assert (base / "resource" / pkg).is_file()
    assert f"install_scripts=$base/lib/{pkg}" in (base / "setup.cfg").read_text()
    assert (base / pkg / "__init__.py").is_file()


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    colcon = shutil.which("colcon", path=str(Path(sys.executable).parent)) or shutil.which("colcon")
    assert colcon, "colcon is not installed (requirements.txt pins colcon-common-extensions)"
    work = tmp_path_factory.mktemp("colcon")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}")
    result = subprocess.run(
        [
            colcon,
            "--log-base",
            str(work / "log"),
            "build",
            "--base-paths",
            str(ROOT / "src"),
            "--build-base",
            str(work / "build"),
            "--install-base",
            str(work / "install"),
        ],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=170,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "5 packages finished" in result.stdout
    return work / "install"


@pytest.mark.parametrize("pkg", PACKAGES)
def test_colcon_installs_declared_executables(colcon_install: Path, pkg: str) -> None:
    assert (colcon_install / pkg / "share" / "ament_index" / "resource_index" / "packages" / pkg).is_file()
    assert (colcon_install / pkg / "share" / pkg / "package.xml").is_file()
    for exe, _target in _console_scripts(pkg):
        path = colcon_install / pkg / "lib" / pkg / exe
        assert path.is_file(), f"{exe} missing under install/{pkg}/lib/{pkg}/"
        assert os.access(path, os.X_OK)


def test_required_executables_are_declared() -> None:
    """The executables the project promises (README), by package."""
    declared = {pkg: {exe for exe, _ in _console_scripts(pkg)} for pkg in PACKAGES}
    promised = {
        "v2x_channel_sim": {"channel_sim_node", "v2x-trace"},
        "v2x_estimator": {"estimator_node"},
        "v2x_tracker": {"tracker_node"},
        "v2x_bringup": {"recorder_node", "player_node", "v2x-pipeline", "v2x-score", "v2x-study"},
    }
    missing = {pkg: sorted(exes - declared[pkg]) for pkg, exes in promised.items() if exes - declared[pkg]}
    assert not missing, f"not declared yet: {missing}"


@pytest.mark.parametrize("pkg", PACKAGES)
def test_console_scripts_name_functions_that_exist(pkg: str) -> None:
    """Each entry point ``exe = module:function`` names a module of the package that defines
    ``function`` (read from its source: no ROS is imported here)."""
    for exe, target in _console_scripts(pkg):
        module, _, function = target.partition(":")
        path = ROOT / "src" / pkg / Path(*module.split(".")).with_suffix(".py")
        assert path.is_file(), f"{exe}: {module} is not {path.relative_to(ROOT)}"
        defined = {n.name for n in ast.parse(path.read_text()).body if isinstance(n, ast.FunctionDef)}
        assert function in defined, f"{exe}: {module} defines no {function}()"
