"""v2x-map on the one-wall scene: the LoS-free area is the wall's shadow, and the bound at a
few points equals a direct computation (Jacobian-form Fisher information of the model,
finite-difference geometry)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from v2x_bringup.study.core import boundmap as bm
from v2x_bringup.study.maps import main
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import load_scene
from v2x_channel_sim.core.simulate import path_sets
from v2x_msgs_py.core.model import fisher_information
from v2x_msgs_py.types import Link

ONE_WALL = Path(__file__).resolve().parents[3] / "config" / "scenes" / "one_wall.yaml"
#: The wall's footprint (config/scenes/one_wall.yaml) and the RSU's position [m].
WALL_X, WALL_Y = (29.5, 30.5), (0.0, 20.0)


@pytest.fixture(scope="module")
def one_wall_map(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    out = tmp_path_factory.mktemp("map")
    args = ["--scene", str(ONE_WALL), "--resolution", "2", "--extent", "-10", "60", "-30", "40", "--workers", "0",
            "--bounds", "los,scene,free"]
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


def _direct_information(scene: Any, p: np.ndarray, variant: str) -> np.ndarray:
    """J [2, 2] computed directly: every traced path's (tau, az, el) by central differences of
    the ray tracer's output in (x, y) (paths matched by their faces), the clock bias entering
    the DL delays as +b and the UL's as -b, the Jacobian-form Fisher information of each link
    (v2x_msgs_py.core.model.fisher_information: (tau, az, el, Re rho, Im rho) per path on the UL,
    (tau, Re rho, Im rho) on the DL), the gains (and in ``free`` every parameter of the paths but
    the LoS) nuisance on each link, Schur complement on (x, y)."""

    def params(q: np.ndarray) -> dict[tuple[int, ...], tuple[np.ndarray, np.ndarray, complex]]:
        paths = trace(scene, scene.rsu_position, q)
        dl, ul = path_sets(scene, paths, 0)
        out = {}
        for i, path in enumerate(paths):
            out[path.faces] = (np.array([dl.delay_s[i]]), np.array([ul.delay_s[i], ul.azimuth_rad[i],
                                                                     ul.elevation_rad[i]]), complex(ul.gain[i]))
        return out

    base = params(p)
    keys = [k for k in base if k == ()] + [k for k in base if k != ()] if variant != "los" else [()]
    h = 1e-4
    shifted = [(params(p + h * e), params(p - h * e)) for e in np.eye(3)[:2]]
    sigma2 = scene.system.noise_variance_w
    n_theta = 3  # x, y, b
    blocks = []
    for link, per, slot in ((Link.DL, 3, 0), (Link.UL, 5, 1)):
        geo = per - 2
        n = per * len(keys)
        t = np.zeros((n, n_theta))
        free_rows: list[int] = []
        for i, k in enumerate(keys):
            for c, (plus, minus) in enumerate(shifted):
                t[per * i:per * i + geo, c] = (plus[k][slot] - minus[k][slot]) / (2 * h)
            t[per * i, 2] = 1.0 if link is Link.DL else -1.0
            free_rows += [per * i + geo, per * i + geo + 1]
            if variant == "free" and k != ():
                free_rows += list(range(per * i, per * i + geo))
        delay = np.array([base[k][slot][0] for k in keys])
        az = np.array([base[k][1][1] for k in keys]) if link is Link.UL else np.zeros(len(keys))
        el = np.array([base[k][1][2] for k in keys]) if link is Link.UL else np.zeros(len(keys))
        gain = np.array([base[k][2] for k in keys])
        xi = fisher_information(delay, az, el, gain, scene.system, link, sigma2)
        blocks.append((t, free_rows, xi))
    size = n_theta + sum(len(fr) for _, fr, _ in blocks)
    info = np.zeros((size, size))
    col = n_theta
    for t, free_rows, xi in blocks:
        full = np.zeros((t.shape[0], size))
        full[:, :n_theta] = t
        full[free_rows, col + np.arange(len(free_rows))] = 1.0
        full[free_rows, :n_theta] = 0.0
        col += len(free_rows)
        info += full.T @ xi @ full
    a, b, d = info[:2, :2], info[:2, 2:], info[2:, 2:]
    return np.asarray(a - b @ np.linalg.solve(d, b.T))


@pytest.mark.parametrize("xy", [(12.0, -6.0), (40.0, 30.0), (-8.0, 14.0), (2.0, 24.0), (50.0, -20.0)])
def test_bound_equals_a_direct_computation(
    one_wall_map: tuple[Path, dict[str, np.ndarray]], xy: tuple[float, float]
) -> None:
    """Every bound at a few points (LoS only, the ground and wall bounces following the
    position, bounces as free nuisance) against :func:`_direct_information`: an independent
    route through the ray tracer's own output, finite differences and the Jacobian-form Fisher
    information. Tolerance 1e-4: the central differences (h = 0.1 mm) are good to about 1e-7 of
    the derivatives, and the complements at these points are conditioned to about 1e-3."""
    _, m = one_wall_map
    scene = load_scene(ONE_WALL)
    i, j = int(np.argmin(np.abs(m["x_m"] - xy[0]))), int(np.argmin(np.abs(m["y_m"] - xy[1])))
    p = np.array([m["x_m"][i], m["y_m"][j], float(m["height_m"])])
    assert m["los"][j, i] and m["n_paths"][j, i] >= 2  # a bounce at least (the ground)
    u = bm.lane_direction(scene)
    for b, variant in enumerate(str(v) for v in m["bounds"]):
        info = _direct_information(scene, p, variant)
        np.testing.assert_allclose(m["information"][j, i, b], info, rtol=1e-4, atol=1e-6 * np.abs(info).max())
        assert m["bound_m"][j, i, b] == pytest.approx(math.sqrt(np.trace(np.linalg.inv(info))), rel=1e-4)
        assert m["along_m"][j, i, b] == pytest.approx(math.sqrt(u @ np.linalg.inv(info) @ u), rel=1e-4)
    # knowing the scene never loses information against free bounces (PSD difference)
    scene_b, free_b = list(m["bounds"]).index("scene"), list(m["bounds"]).index("free")
    diff = m["information"][j, i, scene_b] - m["information"][j, i, free_b]
    assert np.linalg.eigvalsh(diff).min() >= -1e-9 * np.abs(diff).max()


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
