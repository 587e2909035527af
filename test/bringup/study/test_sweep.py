"""v2x-sweep: the same table serial, on a 2-worker LocalCluster, with a worker killed
mid-sweep, and resumed from the cache without running a finished task again; the outputs;
the loopback-only cluster."""

from __future__ import annotations

import json
import math
import os
import re
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest
from v2x_bringup.study.cluster import WORKER_ENV, DaskEngine, open_engine
from v2x_bringup.study.core import sweep as table
from v2x_bringup.study.core.engine import SerialEngine, StudyJob, TaskCounts, run_studies
from v2x_bringup.study.core.grid import Cell
from v2x_bringup.study.sweep import load_grid, main

GRID = """
name: test
runs: 3
max_exchanges: 6
grid:
  scene.trajectory.speed_mps: [14.0, 10.0]
  tracker.sigma_a_mps2: [0.1, 0.3]
"""


def _cells(tmp_path: Path, text: str = GRID) -> list[Cell]:
    f = tmp_path / "grid.yaml"
    f.write_text(text)
    return load_grid(f)[1]


def _jobs(cells: list[Cell]) -> list[StudyJob]:
    return [StudyJob(c.scene, c.cfg) for c in cells]


def _rows(cells: list[Cell], done: list[Any]) -> list[dict[str, Any]]:
    """The tidy table without the timing columns (they measure the machine)."""
    return [{k: v for k, v in r.items() if k not in table.TIMING_COLUMNS} for r in table.table_rows(cells, done)]


def _assert_same_table(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> None:
    assert len(a) == len(b) > 0
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for k in ra:
            va, vb = ra[k], rb[k]
            same = va == vb or (isinstance(va, float) and isinstance(vb, float) and math.isnan(va) and math.isnan(vb))
            assert same, f"cell {ra['cell']} {ra['method']}/{ra['identification']} {k}: {va!r} != {vb!r}"


@pytest.fixture(scope="module")
def engine() -> Iterator[DaskEngine]:
    with open_engine(workers=2, dashboard_address="127.0.0.1:0") as eng:
        assert isinstance(eng, DaskEngine)
        yield eng


@pytest.fixture(scope="module")
def serial(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Cell], list[dict[str, Any]], Path]:
    """The reference: the 2 x 2 grid x 3 runs in this process, cached in a directory."""
    tmp = tmp_path_factory.mktemp("serial")
    cells = _cells(tmp)
    cache = tmp / "cache"
    done = run_studies(SerialEngine(), _jobs(cells), cache_dir=cache)
    return cells, _rows(cells, done), cache


def test_grid_on_a_two_worker_local_cluster_equals_serial(
    engine: DaskEngine, serial: tuple[list[Cell], list[dict[str, Any]], Path], tmp_path: Path
) -> None:
    cells, reference, serial_cache = serial
    assert len(cells) == 4 and {c.cfg.runs for c in cells} == {3}
    assert len(engine.client.scheduler_info()["workers"]) == 2
    # half the pass-1 results already cached (they are scattered to the workers for the MSE
    # task), the rest computed there: the table must not depend on where a number came from
    cache = tmp_path / "cache"
    cache.mkdir()
    for f in sorted(serial_cache.glob("run_*.npz"))[::2]:
        (cache / f.name).write_bytes(f.read_bytes())
    counts: list[TaskCounts] = []
    done = run_studies(engine, _jobs(cells), cache_dir=cache, on_counts=counts.append)
    assert counts[0].submitted["pass1"] == 6 and counts[0].submitted["pass2"] == 12 and counts[0].cached == 6
    _assert_same_table(_rows(cells, done), reference)


def test_killing_a_worker_mid_sweep_gives_the_same_table(
    engine: DaskEngine, serial: tuple[list[Cell], list[dict[str, Any]], Path]
) -> None:
    cells, reference, _ = serial
    client = engine.client
    pids = client.run(os.getpid)
    victim = sorted(pids.values())[0]
    killed: list[int] = []

    def kill_one(done: int, total: int) -> None:
        if done == 3 and not killed:
            os.kill(victim, signal.SIGKILL)
            killed.append(done)

    done = run_studies(engine, _jobs(cells), cache_dir=None, progress=kill_one)
    assert killed == [3]
    assert victim not in client.run(os.getpid).values()  # the nanny started a new process
    _assert_same_table(_rows(cells, done), reference)


def test_interrupted_and_extended_sweeps_run_no_finished_task_again(
    serial: tuple[list[Cell], list[dict[str, Any]], Path], tmp_path: Path
) -> None:
    cells, reference, _ = serial
    cache = tmp_path / "cache"

    class Stop(Exception):
        pass

    def stop_after_5(done: int, total: int) -> None:
        if done == 5:
            raise Stop

    with pytest.raises(Stop):
        run_studies(SerialEngine(), _jobs(cells), cache_dir=cache, progress=stop_after_5)
    finished = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.npz")}
    assert len(finished) == 5
    counts: list[TaskCounts] = []
    done = run_studies(SerialEngine(), _jobs(cells), cache_dir=cache, on_counts=counts.append)
    # 4 cells x 3 runs x (pass 1 + pass 2) = 24 results, 5 of them from the interrupted sweep
    assert counts[0].cached == 5 and counts[0].submitted["pass1"] + counts[0].submitted["pass2"] == 19
    assert sum(d.computed_pass1 + d.computed_pass2 for d in done) == 19
    assert all((cache / n).stat().st_mtime_ns == t for n, t in finished.items())  # not written again
    _assert_same_table(_rows(cells, done), reference)
    # an extended grid (a third speed) and a resumed one: only the new cells' tasks run
    more = _cells(tmp_path, GRID.replace("[14.0, 10.0]", "[14.0, 10.0, 7.0]"))
    counts.clear()
    done = run_studies(SerialEngine(), _jobs(more), cache_dir=cache, on_counts=counts.append)
    assert counts[0].cached == 24 and counts[0].submitted["pass1"] == counts[0].submitted["pass2"] == 6
    assert [d.computed_pass1 for d in done] == [0, 0, 0, 0, 3, 3]
    old = [r for r in _rows(more, done) if r["scene.trajectory.speed_mps"] != 7.0]
    _assert_same_table(old, reference)


def test_sweep_cli_writes_the_table_figures_and_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import pyarrow.parquet as pq

    grid = tmp_path / "grid.yaml"
    grid.write_text(GRID.replace("runs: 3", "runs: 2").replace("[0.1, 0.3]", "[0.1]"))
    out = tmp_path / "out"
    assert main([str(grid), "--workers", "0", "--out", str(out)]) == 0
    rows = (out / "table.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[:3] == ["cell", "scene.trajectory.speed_mps", "tracker.sigma_a_mps2"] and "rmse_m" in header
    assert len(rows) - 1 == 2 * 13  # 2 cells x (6 methods x 2 identifications + the default row)
    pt = pq.read_table(out / "table.parquet").to_pydict()
    assert pt["rmse_m"] == pytest.approx([float(r.split(",")[header.index("rmse_m")]) for r in rows[1:]], rel=1e-8)
    assert pt["scene.trajectory.speed_mps"][::13] == [14.0, 10.0]
    assert pt["identification"].count("shipped") == 2 and pt["method"].count("default") == 2
    # the lane columns: one value per cell; knowing the scene bounds the RMSE tighter than free
    # bounces (Y_scene - Y_free is PSD at every exchange, so P_scene <= P_free)
    for k in ("pcrb_scene_rms_m", "pcrb_free_rms_m", "lane_bound_scene_fraction"):
        assert len(set(pt[k][:13])) == 1 and len(set(pt[k][13:])) == 1, k
    assert all(0 < a <= b for a, b in zip(pt["pcrb_scene_rms_m"], pt["pcrb_free_rms_m"], strict=True))
    assert (out / "fig_scene_trajectory_speed_mps.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out / "fig_tracker_sigma_a_mps2.png").exists()  # one value: nothing to draw
    report = (out / "report.md").read_text()
    assert "2 cells x 2 runs" in report and "Tasks run: 4 pass 1, 4 pass 2" in report
    summary = json.loads((out / "summary.json").read_text())
    assert [c["settings"] for c in summary["cells"]] == [
        {"scene.trajectory.speed_mps": 14.0, "tracker.sigma_a_mps2": 0.1},
        {"scene.trajectory.speed_mps": 10.0, "tracker.sigma_a_mps2": 0.1},
    ]
    capsys.readouterr()
    assert main([str(grid), "--workers", "0", "--out", str(out)]) == 0  # resumed: every result cached
    assert "Tasks run: 0 pass 1, 0 pass 2 (0 MSE, 0 tracing); 8 results from the cache" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("grid", "needle"),
    [
        ("grid:\n  estimator.mdoe: [ml]\n", "grid: estimator.mdoe: not an estimator setting"),
        ("grid:\n  radio.tx_power_dbm: [10.0]\n", "grid: radio.tx_power_dbm: not a setting"),
        ("grid:\n  scene.rsu.yaw_deg: [10.0]\n", "yaw_deg[0]=10.0: scene: rsu.yaw_deg=10.0 is not a known key"),
        ("grid:\n  estimator.max_paths: []\n", "grid: estimator.max_paths: the list of values is empty"),
        ("grid:\n  estimator.max_paths: 6\n", "grid: estimator.max_paths: 6 must be a list of values"),
        ("grid:\n  estimator.max_paths: [4, six]\n", "max_paths[1]: max_paths='six' must be an integer"),
        ("grid:\n  tracker.gate_probability: [0.9, 1.5]\n", "gate_probability[1]: gate_probability=1.5 is outside"),
        ("grid:\n  scene.rsu.array.n_x: [4, 4.5]\n", "scene.rsu.array.n_x[1]=4.5: scene: rsu.array.n_x=4.5 must be"),
        ("cells:\n  - {tracker.covariance_mode: fixed}\n", "grid: tracker.covariance_mode: not a tracker setting"),
        ("cells: []\n", "grid: cells: [] must be a non-empty list"),
        ("grid: {a: 1}\ncells: []\n", "give exactly one of grid:"),
        ("grid:\n  estimator.mode: [ml]\nrunz: 3\n", "grid: runz: not a grid-file key"),
        ("grid: [\n", "is not valid YAML"),
    ],
)
def test_bad_grid_file_gets_one_line_naming_the_key_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], grid: str, needle: str
) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(grid)
    assert main([str(f), "--workers", "0", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert needle in err, err
    assert not (tmp_path / "out").exists()


def test_local_cluster_listens_on_the_loopback_only(engine: DaskEngine) -> None:
    """Scheduler, nannies, workers and both dashboards: every listening socket of this
    process and of the worker processes is bound to 127.0.0.1; BLAS on one thread there."""
    client = engine.client
    assert client.dashboard_link.startswith("http://127.0.0.1:")
    assert client.scheduler.address.startswith("tcp://127.0.0.1:")
    me = psutil.Process()
    procs = [me, *me.children(recursive=True)]
    listening = [(p.pid, c.laddr) for p in procs for c in p.net_connections(kind="inet") if c.status == "LISTEN"]
    worker_pids = set(client.run(os.getpid).values())
    assert worker_pids <= {pid for pid, _ in listening}  # the workers' own sockets are in the list
    assert len(listening) >= 2 + 2 * len(worker_pids)
    assert all(addr.ip == "127.0.0.1" for _, addr in listening), listening
    envs = client.run(lambda: {k: os.environ.get(k) for k in WORKER_ENV})
    assert all(e == WORKER_ENV for e in envs.values())


def test_bound_map_on_the_cluster_equals_serial(engine: DaskEngine) -> None:
    """v2x-map runs its rows on the same engine: the one-wall map is the same number for number."""
    import numpy as np
    from v2x_bringup.study.core.boundmap import map_grid
    from v2x_bringup.study.maps import compute_map
    from v2x_channel_sim.core.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parents[3] / "config" / "scenes" / "one_wall.yaml")
    grid = map_grid(scene, resolution_m=5.0, extent_m=(-10.0, 60.0, -30.0, 40.0))
    got, lane = compute_map(engine, scene, grid)
    want, lane_want = compute_map(SerialEngine(), scene, grid)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    np.testing.assert_array_equal(lane["bound_m"], lane_want["bound_m"])
    assert got["bound_m"].shape == (15, 15, 2) and 0 < np.sum(~got["los"]) < np.sum(~got["inside"])


def test_rmse_interval_is_the_bootstrap_over_runs() -> None:
    """Identical runs: no spread. 400 runs of one N(0, 1) error each: RMSE^2 has standard
    deviation sqrt(2 / 400), so the 95 % interval of the RMSE is about 2 x 1.96 x
    sqrt(2 / 400) / 2 = 0.139 wide (delta method), within 15 %."""
    import numpy as np

    same = np.tile([0.5, -1.0, 2.0], 7)
    lo, hi = table.rmse_interval(same, 7)
    assert lo == pytest.approx(hi) == pytest.approx(np.sqrt(np.mean(same**2)))
    e = np.random.default_rng(3).standard_normal(400)
    lo, hi = table.rmse_interval(e, 400)
    rmse = float(np.sqrt(np.mean(e**2)))
    assert lo < rmse < hi
    assert hi - lo == pytest.approx(1.96 * np.sqrt(2 / 400), rel=0.15)
    with_nan = np.array([1.0, np.nan, 1.0, 1.0])
    assert table.rmse_interval(with_nan, 2) == pytest.approx((1.0, 1.0))


def test_code_version_covers_the_numerics_and_nothing_else() -> None:
    from v2x_bringup.study.core.codeversion import MAP_ROOTS, STUDY_ROOTS, source_files

    study, bound = source_files(STUDY_ROOTS), source_files(MAP_ROOTS)
    for name in ("v2x_bringup.study.core.study", "v2x_bringup.evaluation.core.metrics",
                 "v2x_bringup.evaluation.core.bounds", "v2x_estimator.core.separable", "v2x_tracker.core.eeclb",
                 "v2x_channel_sim.core.raytrace", "v2x_msgs_py.core.model", "v2x_msgs_py.types"):
        assert name in study, name
    assert "v2x_channel_sim.core.raytrace" in bound and "v2x_bringup.study.core.boundmap" not in study
    # no node, no CLI, no shell module of a role (a role's __init__ only: its API is lazy)
    shell = [n for n in study | bound if n.startswith("v2x_bringup.") and ".core" not in n
             and n not in ("v2x_bringup", "v2x_bringup.errors", "v2x_bringup.lazy")
             and n.count(".") > 1]
    assert not shell, shell
    assert not any(n.endswith(".node") for n in study | bound)


def test_a_background_sweep_stops_on_sigint_and_resumes(tmp_path: Path) -> None:
    """v2x-sweep started with SIGINT ignored (as a shell's background job is) still stops on
    SIGINT: exit 130, the finished results in the cache; resumed, it runs only the rest."""
    import subprocess
    import sys
    import time

    grid = tmp_path / "grid.yaml"
    grid.write_text(GRID)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "v2x_bringup.study.sweep", str(grid), "--workers", "0", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))

    def finished_results() -> int:
        """Results written whole: a write in progress (or cut by the signal) is only its temporary
        file, which does not count (waiting on every *.npz raced with a write in progress)."""
        return len([f for f in (out / "cache").glob("*.npz") if not f.name.endswith(".tmp.npz")])

    deadline = time.monotonic() + 150
    while finished_results() < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()[-2000:]
    finished = finished_results()
    # the message counts this sweep's cached runs (pass-1 files; the pass-2 ones are beside them)
    m = re.search(r"interrupted; (\d+) of (\d+) runs are cached in .* and resume next time", err.decode())
    none = re.search(r"interrupted before any of the (\d+) runs finished", err.decode())
    assert (m is None) != (none is None), err.decode()[-2000:]
    cached, total = (int(m.group(1)), int(m.group(2))) if m else (0, int(none.group(1)))  # type: ignore[union-attr]
    assert cached <= min(finished, total)
    assert 3 <= finished < 24

    class Submitted(Exception):  # the graph as a resumed sweep submits it, then stop
        pass

    def check(counts: TaskCounts) -> None:
        assert counts.cached == finished and counts.submitted["pass1"] + counts.submitted["pass2"] == 24 - finished
        raise Submitted

    with pytest.raises(Submitted):
        run_studies(SerialEngine(), _jobs(_cells(tmp_path)), cache_dir=out / "cache", on_counts=check)
