"""v2x-trace: table and JSON output at one receiver; core modules stay free of rclpy."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import default_scene
from v2x_channel_sim.trace_cli import main

SCENE_FILE = Path(__file__).resolve().parents[2] / "config" / "scenes" / "intersection.yaml"


def test_json_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--scene", str(SCENE_FILE), "--rx", "1.6", "50", "1.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    ref = trace(default_scene(), [0, 0, 10], [1.6, 50, 1.5])
    assert [o["type"] for o in out] == [p.type for p in ref]
    for o, p in zip(out, ref, strict=True):
        assert set(o) >= {"type", "length_m", "delay_s", "power_db", "departure_dir", "arrival_dir", "points"}
        assert o["length_m"] == p.length_m and o["power_db"] == pytest.approx(20 * np.log10(abs(p.gain)))
        assert np.linalg.norm(o["departure_dir"]) == pytest.approx(1.0) and len(o["points"]) == p.order
    assert out[0]["type"] == "los" and out[0]["arrival_dir"][1] < 0  # points back towards the RSU


def test_table_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--rx", "1.6", "0", "1.5", "--max-order", "1"]) == 0
    table = capsys.readouterr().out
    assert "los" in table and "ground" in table and "power_db" in table
    assert main(["--rx", "45", "45", "1"]) == 2
    assert "inside buildings[0]" in capsys.readouterr().err


def test_core_does_not_import_rclpy() -> None:
    code = (
        "import sys, v2x_channel_sim.core.simulate, v2x_channel_sim.core.raytrace, v2x_channel_sim.core.scene;"
        "bad = [m for m in sys.modules if m.startswith(('rclpy', 'sensor_msgs', 'nav_msgs', 'rosidl'))];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
