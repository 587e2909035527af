"""v2x-map on the one-wall scene: the LoS-free area is the wall's shadow, and the bound at a
few points equals a direct computation (Jacobian-form Fisher information of the model,
finite-difference geometry)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from v2x_bringup.core import boundmap as bm
from v2x_bringup.maps import main
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import load_scene
from v2x_channel_sim.core.simulate import path_sets
from v2x_msgs_py.core.geometry import los_channel_parameters
from v2x_msgs_py.core.model import fisher_information
from v2x_msgs_py.types import Link

ONE_WALL = Path(__file__).resolve().parents[2] / "config" / "scenes" / "one_wall.yaml"
#: The wall's footprint (config/scenes/one_wall.yaml) and the RSU's position [m].
WALL_X, WALL_Y = (29.5, 30.5), (0.0, 20.0)


@pytest.fixture(scope="module")
def one_wall_map(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    out = tmp_path_factory.mktemp("map")
    args = ["--scene", str(ONE_WALL), "--resolution", "2", "--extent", "-10", "60", "-30", "40", "--workers", "0"]
    assert main([*args, "--out", str(out)]) == 0
    with np.load(out / "bound_map.npz") as data:
        return out, {k: data[k] for k in data.files}


def _shadowed(x: float, y: float) -> bool | None:
    """Closed form of the wall's shadow from the RSU at the origin (the wall is taller than
    the RSU, so only its footprint matters): a point beyond the wall is hidden iff the line
    from the origin crosses the footprint between x = 29.5 and 30.5; None near an edge."""
    if x <= WALL_X[1] + 0.5:
        return False if x < WALL_X[0] - 0.5 else None
    y_near, y_far = y * WALL_X[0] / x, y * WALL_X[1] / x
    lo, hi = min(y_near, y_far), max(y_near, y_far)
    if min(abs(lo - WALL_Y[1]), abs(hi - WALL_Y[0])) < 0.05:
        return None
    return bool(hi >= WALL_Y[0] and lo <= WALL_Y[1])


def test_los_free_area_is_the_walls_shadow(one_wall_map: tuple[Path, dict[str, np.ndarray]]) -> None:
    _, m = one_wall_map
    xs, ys = m["x_m"], m["y_m"]
    assert xs[0] == -10.0 and xs[-1] == 60.0 and ys.shape == (36,)
    checked = hidden = 0
    for j, y in enumerate(ys):
        for i, x in enumerate(xs):
            if m["inside"][j, i]:
                assert WALL_X[0] - 1e-6 <= x <= WALL_X[1] + 1e-6 and WALL_Y[0] - 1e-6 <= y <= WALL_Y[1] + 1e-6
                continue
            want = _shadowed(float(x), float(y))
            if want is None:
                continue
            checked += 1
            hidden += want
            assert bool(m["los"][j, i]) == (not want), (x, y)
            if want:  # no LoS: the LoS-only bound is infinite
                assert np.isinf(m["bound_m"][j, i, 0])
    assert checked > 1100 and hidden > 60
    # boresight +x (yaw -90 deg): behind the array's plane is x < 0 (x = 0 is on the plane)
    off_plane = xs != 0.0
    np.testing.assert_array_equal(m["behind"][:, off_plane], np.broadcast_to(xs[off_plane] < 0, (36, 35)))


@pytest.mark.parametrize("xy", [(12.0, -6.0), (40.0, 30.0), (-8.0, 14.0), (2.0, 24.0)])
def test_bound_equals_a_direct_computation(
    one_wall_map: tuple[Path, dict[str, np.ndarray]], xy: tuple[float, float]
) -> None:
    """LoS-only bound: F_eta from the Jacobian-form Fisher information of each link's LoS path
    (v2x_msgs_py.core.model, gains by Schur complement), T = d eta / d(x, y, b) by central
    differences of the LoS geometry, J = Schur_b(T^T F_eta T); sqrt(trace J^-1)."""
    _, m = one_wall_map
    scene = load_scene(ONE_WALL)
    i, j = int(np.argmin(np.abs(m["x_m"] - xy[0]))), int(np.argmin(np.abs(m["y_m"] - xy[1])))
    p = np.array([m["x_m"][i], m["y_m"][j], float(m["height_m"])])
    paths = trace(scene, scene.rsu_position, p)
    assert paths[0].type == "los"
    dl, ul = path_sets(scene, paths, 0)
    sigma2 = scene.system.noise_variance_w
    f_eta = np.zeros((4, 4))
    for link, ps, sl in ((Link.DL, dl, slice(0, 1)), (Link.UL, ul, slice(1, 4))):
        fim = fisher_information(ps.delay_s[:1], ps.azimuth_rad[:1], ps.elevation_rad[:1], ps.gain[:1], scene.system,
                                 link, sigma2)
        n = fim.shape[0] - 2  # the gain's (Re, Im) are the last two
        f_eta[sl, sl] = fim[:n, :n] - fim[:n, n:] @ np.linalg.solve(fim[n:, n:], fim[n:, :n])
    h = np.array([1e-4, 1e-4, 1e-13])  # x, y [m], b [s]

    def eta(v: np.ndarray) -> np.ndarray:
        return los_channel_parameters([v[0], v[1], p[2]], scene.rsu_position, scene.rotation, v[2])

    x0 = np.array([p[0], p[1], 0.0])
    t = np.stack([(eta(x0 + h[k] * e) - eta(x0 - h[k] * e)) / (2 * h[k]) for k, e in enumerate(np.eye(3))], axis=1)
    full = t.T @ f_eta @ t
    info = full[:2, :2] - np.outer(full[:2, 2], full[2, :2]) / full[2, 2]
    want = math.sqrt(np.trace(np.linalg.inv(info)))
    assert m["bound_m"][j, i, 0] == pytest.approx(want, rel=1e-5)
    np.testing.assert_allclose(m["information"][j, i, 0], info, rtol=1e-5, atol=1e-8 * np.abs(info).max())
    u = bm.lane_direction(scene)
    assert m["along_m"][j, i, 0] == pytest.approx(math.sqrt(u @ np.linalg.inv(info) @ u), rel=1e-5)


def test_outputs_and_lane_statistics(one_wall_map: tuple[Path, dict[str, np.ndarray]]) -> None:
    out, m = one_wall_map
    for name in ("fig_bound_map.png", "bound_map.csv", "lane.csv", "summary.json", "report.md"):
        assert (out / name).is_file(), name
    assert (out / "fig_bound_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (out / "bound_map.csv").read_text().splitlines()
    assert len(rows) == 1 + 36 * 36 and rows[0].startswith("x_m,y_m,inside,los,behind,n_paths,bound_los_m")
    summary = json.loads((out / "summary.json").read_text())
    lane = m["lane_bound_m"][:, 0]
    assert lane.shape == (41,)
    stats = summary["lane"]["los"]
    assert stats["fraction_at_most_threshold"] == pytest.approx(np.mean(lane <= 0.5))
    assert stats["median_m"] == pytest.approx(np.median(lane))
    outdoor = ~m["inside"]
    assert summary["fraction_outdoor_without_los"] == pytest.approx(np.mean(~m["los"][outdoor]))


def test_bad_map_arguments_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--resolution", "0", "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert "resolution_m=0.0 must be a positive number" in capsys.readouterr().err
    assert main(["--scene", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert "cannot be read" in capsys.readouterr().err
