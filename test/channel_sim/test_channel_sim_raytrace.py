"""Image-method ray tracer: the facts of issue 3 (lengths, path sets, powers, reciprocity)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from v2x_channel_sim.core.materials import ITU_MATERIALS
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import Box, default_scene, make_scene
from v2x_channel_sim.errors import TraceError

SCENE = default_scene()
TX = SCENE.rsu_position
LANE_Y = [-70.0, -50.0, -30.0, -10.0, 0.0, 10.0, 24.0, 30.0, 50.0, 70.0]


@pytest.mark.parametrize("y", LANE_Y)
def test_los_and_ground_lengths(y: float) -> None:
    paths = {p.type: p for p in trace(SCENE, TX, [1.6, y, 1.5])}
    assert paths["los"].length_m == pytest.approx(math.sqrt(1.6**2 + y**2 + 8.5**2), abs=1e-12)
    assert paths["ground"].length_m == pytest.approx(math.sqrt(1.6**2 + y**2 + 11.5**2), abs=1e-12)
    assert paths["los"].delay_s == pytest.approx(paths["los"].length_m / 299_792_458.0, rel=1e-15)
    # the ground point is where the image (0, 0, -10) -> rx line crosses z = 0
    q = paths["ground"].points[0]
    np.testing.assert_allclose(q, [1.6 * 10 / 11.5, y * 10 / 11.5, 0.0], atol=1e-12)


@pytest.mark.parametrize("y", LANE_Y)
def test_path_sets_along_the_lane(y: float) -> None:
    types = sorted(p.type for p in trace(SCENE, TX, [1.6, y, 1.5]))
    if abs(y) <= 30:
        assert types == ["ground", "los"]
    else:
        assert types == sorted(
            ["los", "ground", "wall(x=+20)", "wall(x=-20)", "wall(x=+20)+ground", "wall(x=-20)+ground"]
        )
    assert not any(t.startswith("ground+") for t in types)  # never ground then wall
    assert not any("y=" in t for t in types)


def test_powers_at_y_50() -> None:
    paths = {p.type: p for p in trace(SCENE, TX, [1.6, 50.0, 1.5])}
    assert paths["los"].power_db == pytest.approx(-82.0, abs=0.1)
    assert paths["ground"].power_db == pytest.approx(-93.2, abs=0.1)
    assert paths["wall(x=+20)"].power_db == pytest.approx(-90.0, abs=0.1)
    # LoS is free space exactly: lambda / (4 pi L), phase -2 pi L / lambda
    lam = 299_792_458.0 / 5.9e9
    los = paths["los"]
    assert abs(los.gain) == pytest.approx(lam / (4 * math.pi * los.length_m), rel=1e-13)
    assert np.angle(los.gain * np.exp(2j * np.pi * los.length_m / lam)) == pytest.approx(0.0, abs=1e-9)


def test_wall_reflection_geometry_y_50() -> None:
    p = next(p for p in trace(SCENE, TX, [1.6, 50.0, 1.5]) if p.type == "wall(x=+20)")
    image = np.array([40.0, 0.0, 10.0])
    rx = np.array([1.6, 50.0, 1.5])
    assert p.length_m == pytest.approx(np.linalg.norm(rx - image), abs=1e-12)
    assert p.points[0][0] == pytest.approx(20.0, abs=1e-12)
    np.testing.assert_allclose(p.departure_dir, (p.points[0] - TX) / np.linalg.norm(p.points[0] - TX), atol=1e-15)
    np.testing.assert_allclose(p.arrival_dir, (p.points[0] - rx) / np.linalg.norm(p.points[0] - rx), atol=1e-15)
    # specular: angle of incidence = angle of reflection about the wall normal (-x)
    d_in = p.points[0] - TX
    d_out = rx - p.points[0]
    assert d_in[0] / np.linalg.norm(d_in) == pytest.approx(-d_out[0] / np.linalg.norm(d_out), abs=1e-14)


@pytest.mark.parametrize("rx", [[1.6, 50.0, 1.5], [-8.0, 60.0, 4.0], [12.0, -45.0, 2.0], [5.0, 5.0, 1.5]])
def test_reciprocity_of_the_tracer(rx: list[float]) -> None:
    fwd = sorted(trace(SCENE, TX, rx), key=lambda p: p.length_m)
    bwd = sorted(trace(SCENE, rx, TX), key=lambda p: p.length_m)
    assert len(fwd) == len(bwd)
    for a, b in zip(fwd, bwd, strict=True):
        assert a.length_m == pytest.approx(b.length_m, abs=1e-9)
        assert a.gain == pytest.approx(b.gain, rel=1e-9, abs=1e-15)
        np.testing.assert_allclose(a.departure_dir, b.arrival_dir, atol=1e-12)
        assert tuple(reversed(a.faces)) == b.faces


def test_blocking_and_higher_order() -> None:
    # behind the corner of the north-east building: no LoS, reached over the roof? no (roof is 30 m)
    rx = [30.0, 15.0, 1.5]  # in the east street, LoS passes south of the building: visible
    assert trace(SCENE, TX, rx)[0].type == "los"
    hidden = [69.0, 75.0, 1.5]  # north of the north-east building, east part: LoS crosses the building
    assert all(p.type != "los" for p in trace(SCENE, TX, hidden))
    order3 = trace(SCENE, TX, [1.6, 60.0, 1.5], max_order=3)
    assert any(p.type.count("+") == 2 for p in order3)
    assert len(trace(SCENE, TX, [1.6, 60.0, 1.5], max_order=0)) == 1


def test_metal_wall_is_polarisation_exact() -> None:
    # horizontal propagation at a vertical PEC-like wall: vertical E is TE, Gamma_TE -> -1
    metal = Box((45.0, 0.0, 15.0), (50.0, 200.0, 30.0), ITU_MATERIALS["metal"])
    s = make_scene(ground_material=SCENE.ground_material, boxes=(metal,), trajectory=None)
    tx, rx = np.array([0.0, 0.0, 5.0]), np.array([0.0, 10.0, 5.0])
    wall = next(p for p in trace(s, tx, rx) if p.type == "wall(x=+20)")
    lam = 299_792_458.0 / 5.9e9
    expected = -lam / (4 * math.pi * wall.length_m) * np.exp(-2j * np.pi * wall.length_m / lam)
    # metal: eta = 1 - j 3.05e7, Gamma_TE = -1 + O(2 cos t / sqrt|eta|) = -1 + O(4e-4)
    assert wall.gain == pytest.approx(expected, rel=5e-4)


def test_bad_points_are_refused() -> None:
    with pytest.raises(TraceError, match=r"rx_m=\[45.0, 45.0, 1.0\] lies inside buildings\[0\]"):
        trace(SCENE, TX, [45.0, 45.0, 1.0])
    with pytest.raises(TraceError, match="not above the ground"):
        trace(SCENE, TX, [1.0, 1.0, -0.5])
    with pytest.raises(TraceError, match="max_order=7"):
        trace(SCENE, TX, [1.6, 0.0, 1.5], max_order=7)
    with pytest.raises(TraceError, match="three finite"):
        trace(SCENE, TX, [1.6, np.nan, 1.5])
