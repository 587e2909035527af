"""Start-up errors (docs/reliability.md, "Start-up errors"): every executable and CLI refuses a
bad parameter (range, type, unknown name), a missing or malformed parameter file or a bad
remapping with ONE line on stderr naming the parameter or file and the value, exit code 2, no
traceback. The matrix runs the entry points in this process (fd-level capture: rcl writes from
C); one case per executable also runs the installed console script as a subprocess."""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "intersection.yaml"

EXECUTABLES = {
    "estimator_node": "v2x_estimator.node",
    "tracker_node": "v2x_tracker.node",
    "channel_sim_node": "v2x_channel_sim.node",
    "recorder_node": "v2x_bringup.recording.recorder",
    "player_node": "v2x_bringup.recording.player",
}


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("params")
    out = {
        "garbage": d / "garbage.yaml",
        "noros": d / "noros.yaml",
        "binary": d / "binary.yaml",
        "bad_value": d / "bad_value.yaml",
        "unknown_section": d / "unknown_section.yaml",
        "unknown_key": d / "unknown_key.yaml",
        "bad_grid": d / "bad_grid.yaml",
    }
    out["garbage"].write_text("tracker:\n  ros__parameters: [1, 2\n")
    out["noros"].write_text("tracker:\n  sigma_a_mps2: 0.1\n")
    out["binary"].write_bytes(b"\xff\xfe\x00garbage")
    out["bad_value"].write_text(CONFIG.read_text().replace("sigma_a_mps2: 0.1 ", "sigma_a_mps2: -1.0"))
    out["unknown_section"].write_text("trackr:\n  ros__parameters:\n    sigma_a_mps2: 0.1\n")
    out["unknown_key"].write_text(CONFIG.read_text().replace("pairing_timeout_s: 0.5", "pairing_timout_s: 0.5"))
    out["bad_grid"].write_text("grid:\n  tracker.sigma_a_mps2: [-1.0]\n")
    return out


def _run_main(exe: str, argv: list[str], capfd: pytest.CaptureFixture[str]) -> tuple[int, str]:
    main = importlib.import_module(EXECUTABLES[exe]).main
    capfd.readouterr()
    code: Any = 0
    try:
        code = main([exe, *argv])
    except SystemExit as exc:
        code = exc.code
    return int(code or 0), capfd.readouterr().err


#: (case, arguments after --ros-args, words of the one line); {garbage} etc. name files above.
COMMON: list[tuple[str, list[str], tuple[str, ...]]] = [
    ("unknown-name", ["-p", "bogus_name:=1"], ("bogus_name=1", "is not a setting")),
    ("missing-file", ["--params-file", "/nonexistent/p.yaml"], ("/nonexistent/p.yaml", "does not exist")),
    ("malformed-yaml", ["--params-file", "{garbage}"], ("garbage.yaml", "not valid YAML", "line 3")),
    ("no-ros-parameters", ["--params-file", "{noros}"], ("noros.yaml", "tracker.sigma_a_mps2=0.1",
                                                          "ros__parameters")),
    ("binary-file", ["--params-file", "{binary}"], ("binary.yaml", "cannot be read")),
    ("malformed-p", ["-p", "max_paths"], ("'-p max_paths'", "name:=value")),
    ("malformed-remap", ["-r", "csi"], ("'-r csi'", "from:=to")),
    ("bad-remap-name", ["-r", "csi:=a b"], ("'a b'", "not a valid topic name")),
    ("bad-node-name", ["-r", "__node:=my-node"], ("'my-node'", "node name")),
    ("value-missing", ["--params-file"], ("--params-file needs a value",)),
]

SPECIFIC: list[tuple[str, str, list[str], tuple[str, ...]]] = [
    ("estimator_node", "range", ["-p", "max_paths:=0"], ("max_paths=0", "outside [1, 32]")),
    ("estimator_node", "type", ["-p", "max_paths:=abc"], ("max_paths='abc'", "integer")),
    ("estimator_node", "choice", ["-p", "link:=xx"], ("link='xx'", "one of ['ul', 'dl']")),
    ("estimator_node", "length", ["-p", "rsu_rpy_rad:=[0.0]"], ("rsu_rpy_rad=[0.0]", "3 elements")),
    ("estimator_node", "nan", ["-p", "glrt_threshold:=.nan"], ("glrt_threshold=nan", "finite")),
    ("estimator_node", "bool", ["-p", "warm_start:=1"], ("warm_start=1", "true or false")),
    ("tracker_node", "range", ["-p", "sigma_a_mps2:=-1.0"], ("sigma_a_mps2=-1.0", "outside", "m/s^2")),
    ("tracker_node", "refused-mode", ["-p", "covariance_mode:=per-exchange"], ("covariance_mode='per-exchange'",)),
    ("tracker_node", "length", ["-p", "gate_floor_std:=[0.5, 0.1]"], ("gate_floor_std=[0.5, 0.1]", "3 elements")),
    ("tracker_node", "element-range", ["-p", "prior_covariance_diag:=[1.0, 1.0, -1.0, 1.0]"],
     ("prior_covariance_diag=", "outside (0, inf)")),
    ("tracker_node", "int-range", ["-p", "buffer_size:=0"], ("buffer_size=0", "outside [1, 10000]")),
    ("tracker_node", "file-value", ["--params-file", "{bad_value}", "-r", "__node:=tracker"],
     ("sigma_a_mps2=-1.0", "outside")),
    ("tracker_node", "file-key", ["--params-file", "{unknown_key}", "-r", "__node:=tracker"],
     ("pairing_timout_s=0.5", "did you mean pairing_timeout_s")),
    ("channel_sim_node", "open-bound", ["-p", "rate_hz:=0.0"], ("rate_hz=0.0", "outside (0, 1000]")),
    ("channel_sim_node", "range", ["-p", "seed:=-3"], ("seed=-3", "outside")),
    ("channel_sim_node", "scene-file", ["-p", "scene_file:=/nonexistent/scene.yaml"],
     ("scene_file='/nonexistent/scene.yaml'",)),
    ("channel_sim_node", "max-order", ["-p", "max_order:=9"], ("max_order=9", "outside [0, 4]")),
    ("recorder_node", "chunk", ["-p", "chunk_size_bytes:=5"], ("chunk_size_bytes=5", "outside [1024, 1048576]")),
    ("recorder_node", "chunk-type", ["-p", "chunk_size_bytes:=abc"], ("chunk_size_bytes='abc'", "integer")),
    ("recorder_node", "flush", ["-p", "flush_period_s:=-1.0"], ("flush_period_s=-1.0", "outside")),
    ("recorder_node", "queue", ["-p", "queue_depth:=0"], ("queue_depth=0", "outside")),
    ("recorder_node", "no-topics", ["-p", "topics:=[]"], ("topics=[]", "no topic")),
    ("player_node", "rate", ["-p", "rate_factor:=0.0"], ("rate_factor=0.0", "outside [0.01, 100]")),
    ("player_node", "rate-type", ["-p", "rate_factor:=abc"], ("rate_factor='abc'", "number")),
    ("player_node", "bag", ["-p", "bag_path:=/nonexistent/bag"], ("/nonexistent/bag", "no such bag")),
]

MATRIX = [(exe, case, argv, words) for exe in EXECUTABLES for case, argv, words in COMMON] + SPECIFIC


@pytest.mark.parametrize(("exe", "case", "argv", "words"), MATRIX, ids=[f"{m[0]}-{m[1]}" for m in MATRIX])
def test_bad_start_is_one_line_and_exit_2(
    exe: str, case: str, argv: list[str], words: tuple[str, ...], files: dict[str, Path],
    capfd: pytest.CaptureFixture[str], one_line: Callable[..., str], tmp_path: Path,
) -> None:
    args = ["--ros-args", *[a.format(**files) for a in argv]]
    if exe == "recorder_node" and case != "no-topics":
        args += ["-p", f"bag_path:={tmp_path / 'bag'}"]
    code, err = _run_main(exe, args, capfd)
    assert code == 2, (exe, case, err)
    line = one_line(err, *words)
    assert line.startswith(f"{exe}: refuses to start: "), line
    assert not (tmp_path / "bag").exists()  # a refused recorder leaves no bag behind


@pytest.mark.parametrize("exe", list(EXECUTABLES))
def test_installed_executable_refuses_with_one_line(exe: str, files: dict[str, Path],
                                                    one_line: Callable[..., str]) -> None:
    path = shutil.which(exe, path=str(Path(sys.executable).parent))
    assert path is not None, exe
    res = subprocess.run([path, "--ros-args", "-p", "no_such_parameter:=3.0", "--params-file", str(CONFIG)],
                         capture_output=True, text=True, timeout=60, check=False, env=dict(os.environ))
    assert res.returncode == 2, res.stderr
    one_line(res.stderr, exe, "no_such_parameter=3.0", "is not a setting")
    assert res.stdout == ""


# --------------------------------------------------------------------------- CLIs
CLI: list[tuple[str, str, list[str], tuple[str, ...]]] = [
    ("v2x-pipeline", "missing-file", ["--params", "/nonexistent/p.yaml"], ("/nonexistent/p.yaml", "does not exist")),
    ("v2x-pipeline", "malformed-yaml", ["--params", "{garbage}"], ("garbage.yaml", "not valid YAML")),
    ("v2x-pipeline", "no-ros-parameters", ["--params", "{noros}"], ("noros.yaml", "'tracker'", "ros__parameters")),
    ("v2x-pipeline", "binary-file", ["--params", "{binary}"], ("binary.yaml", "cannot be read")),
    ("v2x-pipeline", "bad-value", ["--params", "{bad_value}"], ("bad_value.yaml: tracker.sigma_a_mps2=-1.0",)),
    ("v2x-pipeline", "unknown-section", ["--params", "{unknown_section}"], ("'trackr'", "no node of the graph")),
    ("v2x-pipeline", "unknown-key", ["--params", "{unknown_key}"], ("tracker.pairing_timout_s=0.5",)),
    ("v2x-pipeline", "rate-factor", ["--rate-factor", "0"], ("--rate-factor=0.0",)),
    ("v2x-pipeline", "rate-factor-type", ["--rate-factor", "fast"], ("--rate-factor", "'fast'")),
    ("v2x-pipeline", "seed", ["--seed", "-3"], ("--seed: channel_sim.seed=-3", "outside")),
    ("v2x-pipeline", "max-exchanges", ["--max-exchanges", "-1"], ("--max-exchanges=-1",)),
    ("v2x-study", "malformed-yaml", ["--params", "{garbage}"], ("garbage.yaml", "not valid YAML")),
    ("v2x-study", "bad-value", ["--params", "{bad_value}"], ("tracker.sigma_a_mps2=-1.0",)),
    ("v2x-study", "runs", ["--runs", "0"], ("runs=0",)),
    ("v2x-study", "workers", ["--workers", "-1"], ("--workers=-1",)),  # 0: serial, in this process
    ("v2x-study", "scheduler", ["--scheduler", "127.0.0.1:8786"], ("--scheduler='127.0.0.1:8786'", "tcp://")),
    ("v2x-sweep", "missing-grid", ["/nonexistent/grid.yaml"], ("/nonexistent/grid.yaml", "cannot be read")),
    ("v2x-sweep", "bad-value", ["{bad_grid}"], ("grid: tracker.sigma_a_mps2[0]", "-1.0")),
    ("v2x-map", "resolution", ["--resolution", "0", "--workers", "0"], ("resolution_m=0.0",)),
    ("v2x-study", "scene", ["--scene", "/nonexistent/scene.yaml"], ("/nonexistent/scene.yaml",)),
    ("v2x-score", "missing-bag", ["/nonexistent/bag"], ("/nonexistent/bag", "no such bag")),
    ("v2x-bag", "info-missing", ["info", "/nonexistent/bag"], ("/nonexistent/bag",)),
    ("v2x-bag", "repair-missing", ["repair", "/nonexistent/bag"], ("/nonexistent/bag",)),
    ("v2x-bag", "no-command", [], ("the following arguments are required",)),
    ("v2x-trace", "scene", ["--scene", "/nonexistent/scene.yaml", "--rx", "1", "2", "3"], ("/nonexistent/scene.yaml",)),
    ("v2x-trace", "rx", ["--rx", "1", "two", "3"], ("--rx", "'two'")),
]
CLI_MAINS = {
    "v2x-pipeline": "v2x_bringup.pipeline.pipeline",
    "v2x-study": "v2x_bringup.study.study",
    "v2x-sweep": "v2x_bringup.study.sweep",
    "v2x-map": "v2x_bringup.study.maps",
    "v2x-score": "v2x_bringup.evaluation.score",
    "v2x-bag": "v2x_bringup.recording.bagtool",
    "v2x-trace": "v2x_channel_sim.trace_cli",
}


@pytest.mark.parametrize(("cli", "case", "argv", "words"), CLI, ids=[f"{c[0]}-{c[1]}" for c in CLI])
def test_cli_refuses_with_one_line_and_exit_2(
    cli: str, case: str, argv: list[str], words: tuple[str, ...], files: dict[str, Path],
    capfd: pytest.CaptureFixture[str], one_line: Callable[..., str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)  # v2x-pipeline would write bags/ here
    main = importlib.import_module(CLI_MAINS[cli]).main
    capfd.readouterr()
    try:
        code = main([a.format(**files) for a in argv])
    except SystemExit as exc:
        code = exc.code
    err = capfd.readouterr().err
    assert code == 2, (cli, case, err)
    line = one_line(err, *words)
    assert line.startswith(f"{cli}: "), line
    assert not (tmp_path / "bags").exists()
