"""Scene as data: default scene equality, bad scenes refused naming key and value, trajectories."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from v2x_channel_sim.core.scene import default_scene, load_scene, scene_from_dict, scene_markers
from v2x_channel_sim.core.trajectory import lane_pass, random_acceleration, waypoints
from v2x_channel_sim.errors import SceneError
from v2x_msgs_py.types import SystemConfig

SCENE_FILE = Path(__file__).resolve().parents[2] / "config" / "scenes" / "intersection.yaml"


def _raw() -> dict[str, Any]:
    return yaml.safe_load(SCENE_FILE.read_text())


def test_default_scene_equals_the_file() -> None:
    assert default_scene() == load_scene(SCENE_FILE)
    assert hash(default_scene()) == hash(load_scene(SCENE_FILE))


def test_default_scene_is_spec_section_2() -> None:
    s = default_scene()
    assert s.system == SystemConfig()  # the radio, RSU pose and 2x4 array of docs/conventions.md
    assert s.ground_z_m == 0.0 and s.ground_material.name == "concrete"
    centres = sorted(b.centre_m for b in s.boxes)
    assert centres == sorted((x, y, 15.0) for x in (-45.0, 45.0) for y in (-45.0, 45.0))
    assert all(b.size_m == (50.0, 50.0, 30.0) and b.material.name == "brick" for b in s.boxes)
    assert s.rsu_pattern == "tr38901" and s.cru_pattern == "iso"
    np.testing.assert_allclose(s.rotation @ [0, 1, 0], [1, 0, 0], atol=1e-15)  # boresight faces +x


def test_scene_markers() -> None:
    m = scene_markers(default_scene())
    assert m.centres_m.shape == (4, 3) and m.sizes_m.shape == (4, 3)
    np.testing.assert_array_equal(m.rsu_position_m, [0.0, 0.0, 10.0])
    assert m.lane_points_m.shape == (101, 3)


def _set(raw: dict[str, Any], path: list[Any], value: Any) -> dict[str, Any]:
    out = copy.deepcopy(raw)
    node: Any = out
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return out


BAD = [
    (["buildings", 1, "size_m"], [50.0, -5.0, 30.0], r"buildings\[1\]\.size_m=\[50\.0, -5\.0, 30\.0\]"),
    (["buildings", 0, "material"], "unobtainium", r"buildings\[0\]\.material='unobtainium'"),
    (["ground", "material"], "floorboard", r"ground\.material='floorboard'.*50..100 GHz"),
    (["rsu", "position_m"], [45.0, 45.0, 10.0], r"rsu\.position_m=\[45\.0, 45\.0, 10\.0\] lies inside buildings\[0\]"),
    (["rsu", "position_m"], [0.0, 0.0, -1.0], r"rsu\.position_m=.*not above the ground"),
    (["trajectory", "x_m"], 25.0, r"trajectory: exchange 0 .*inside buildings\[3\]"),
    (["rsu", "array", "n_z"], 0, r"rsu\.array\.n_z=0 must be >= 1"),
    (["rsu", "array", "n_x"], 0, r"rsu\.array\.n_x=0"),
    (["rsu", "pattern"], "dipole", r"rsu\.pattern='dipole'"),
    (["cru", "pattern"], 3, r"cru\.pattern=3"),
    (["trajectory", "kind"], "teleport", r"trajectory\.kind='teleport'"),
    (["trajectory", "speed_mps"], 0.0, r"trajectory\.speed_mps=0\.0"),
    (["trajectory", "speed_mps"], 13.0, r"whole number of steps"),
    (["radio", "carrier_hz"], "five", r"radio\.carrier_hz='five'"),
    (["radio", "carrier_hz"], -1.0, r"radio\.carrier_hz=-1\.0"),
    (["radio", "n_symbols"], 1.5, r"radio\.n_symbols=1\.5 must be an integer"),
    (["radio", "bandwidth"], 1.0, r"radio\.bandwidth=1\.0 is not a known key"),
    (["buildings", 2, "centre_m"], [1.0, 2.0], r"buildings\[2\]\.centre_m=\[1\.0, 2\.0\]"),
    (["colour"], "red", r"scene\.colour='red' is not a known key"),
]


@pytest.mark.parametrize(("path", "value", "match"), BAD, ids=[".".join(map(str, b[0])) + f"={b[1]}" for b in BAD])
def test_bad_scene_is_refused(path: list[Any], value: Any, match: str) -> None:
    with pytest.raises(SceneError, match=match):
        scene_from_dict(_set(_raw(), path, value))


def test_missing_file_and_bad_yaml(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="nowhere.yaml"):
        load_scene(tmp_path / "nowhere.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("ground: [unclosed\n")
    with pytest.raises(SceneError, match="not valid YAML"):
        load_scene(bad)


def test_other_trajectories_load(tmp_path: Path) -> None:
    raw = _set(
        _raw(), ["trajectory"], {"kind": "waypoints", "points_m": [[1.6, -30, 1.5], [1.6, 30, 1.5]], "speed_mps": 10}
    )
    s = scene_from_dict(raw)
    assert s.build_trajectory().n_exchanges == 61
    raw = _set(
        _raw(), ["trajectory"],
        {"kind": "random_acceleration", "start_m": [1.6, -60, 1.5], "velocity_mps": [0, 10, 0], "accel_std_mps2": 0.1,
         "n_exchanges": 50, "seed": 4},
    )  # fmt: skip
    t1, t2 = scene_from_dict(raw).build_trajectory(), scene_from_dict(raw).build_trajectory()
    np.testing.assert_array_equal(t1.positions_m, t2.positions_m)


def test_lane_pass_default() -> None:
    t = lane_pass()
    assert t.n_exchanges == 101
    np.testing.assert_allclose(np.diff(t.positions_m[:, 1]), 1.4, rtol=1e-12)
    assert t.positions_m[0].tolist() == [1.6, -70.0, 1.5] and t.positions_m[-1].tolist() == [1.6, 70.0, 1.5]
    np.testing.assert_array_equal(t.velocities_mps, np.tile([0.0, 14.0, 0.0], (101, 1)))
    assert [t.stamp_offset_ns(k) for k in (0, 1, 100)] == [0, 100_000_000, 10_000_000_000]
    with pytest.raises(IndexError, match="101"):
        t.position_m(101)


def test_random_acceleration_is_consistent() -> None:
    t = random_acceleration([0, 0, 1.5], [0, 10, 0], 0.0, 11, np.random.default_rng(1))
    np.testing.assert_allclose(t.positions_m[:, 1], np.arange(11) * 1.0, atol=1e-12)
    t = random_acceleration([0, 0, 1.5], [0, 10, 0], 0.5, 200, np.random.default_rng(2))
    # exact integration: p_{k+1} - p_k = (v_k + v_{k+1}) T / 2 under piecewise-constant acceleration
    dp = np.diff(t.positions_m, axis=0)
    np.testing.assert_allclose(dp, 0.05 * (t.velocities_mps[:-1] + t.velocities_mps[1:]), atol=1e-12)
    assert np.all(t.positions_m[:, 2] == 1.5)
    acc = np.diff(t.velocities_mps[:, :2], axis=0) / 0.1
    assert 0.4 < acc.std() < 0.6


def test_waypoints_constant_speed() -> None:
    t = waypoints([[0, 0, 1.5], [0, 10, 1.5], [10, 10, 1.5]], 5.0)
    assert t.n_exchanges == 41
    steps = np.linalg.norm(np.diff(t.positions_m, axis=0), axis=1)
    # straight steps are exactly 0.5 m; the step round the corner is a chord (shorter)
    assert np.sum(np.abs(steps - 0.5) > 1e-12) <= 1 and np.all(steps <= 0.5 + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(t.velocities_mps, axis=1), 5.0)
    assert math.isclose(t.positions_m[-1, 0], 10.0)
