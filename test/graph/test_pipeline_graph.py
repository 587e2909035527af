"""The graph end to end: a short pass in both modes, Ctrl-C, and batch == graph."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from v2x_bringup.evaluation.score import score_bag
from v2x_bringup.pipeline.pipeline import RunOptions, run_in_process, run_processes, study_prior_params
from v2x_bringup.study import load_params
from v2x_bringup.study.core.study import StudyConfig, pass1
from v2x_channel_sim.core.scene import default_scene
from v2x_channel_sim.core.simulate import trace_trajectory

from v2x_msgs_py import conversions as cv
from v2x_msgs_py import topics

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / "config" / "intersection.yaml"
N = 6


def _read(bag: Path, topic: str) -> list[object]:
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:  # rosbags reads every connection for an empty list
            return []
        return [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=conns)]


@pytest.mark.parametrize("processes", [False, True], ids=["one-process", "processes"])
def test_short_pass_records_and_scores(tmp_path: Path, processes: bool) -> None:
    bag = tmp_path / "run"
    opts = RunOptions(PARAMS, bag, rate_factor=5.0, seed=3, max_exchanges=N, processes=processes)
    opts.extra["tracker"] = study_prior_params(opts)  # a state from the first exchange on
    opts.extra["tracker"]["pairing_timeout_s"] = 20.0  # a loaded CI machine must not split pairs
    # nor stop the harness early: with one process per node and the whole suite plus a CPU hog on
    # the 2 cores, no track had arrived 10 s (the default) after the last exchange once in 5 runs
    opts.drain_timeout_s = 60.0
    counts = run_processes(opts) if processes else run_in_process(opts)
    for topic in (topics.RSU_CSI, topics.CRU_CSI, topics.TRUTH, topics.RSU_PATHS, topics.CRU_PATHS, topics.TRACK):
        assert counts.get(topic, 0) == N, (topic, counts)
    assert counts.get(topics.SCENE, 0) == 1
    tracks = [cv.track_from_ros(m) for m in _read(bag, topics.TRACK)]
    truths = [cv.truth_from_ros(m) for m in _read(bag, topics.TRUTH)]
    assert [t.stamp_ns for t in tracks] == [t.stamp_ns for t in truths]
    summary = score_bag(bag)
    assert summary["track"]["n"] == N
    assert summary["track"]["rmse_m"] < 5.0  # a working chain, not a precision claim


def test_sigint_leaves_a_readable_bag(tmp_path: Path) -> None:
    env = dict(os.environ)
    cmd = [
        sys.executable,
        "-m",
        "v2x_bringup.pipeline.pipeline",
        "--params",
        str(PARAMS),
        "--bag",
        "cut",
        "--rate-factor",
        "0.5",  # 20 s for the pass: the SIGINT after 3 s lands mid-run however loaded the machine
        "--no-score",
    ]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    bag = tmp_path / "bags" / "cut"
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and not list(bag.glob("*.mcap")):
        time.sleep(0.2)
    # about 30 exchanges at half real time; on 2 loaded cores 3 s once gave 3 exchanges, fewer
    # than the first-fix start needs for a track
    time.sleep(6.0)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out.decode()[-2000:]
    tracks = _read(bag, topics.TRACK)
    truths = _read(bag, topics.TRUTH)
    assert 3 <= len(truths) < 101
    # the tracker processed (nearly) every exchange; a first-fix start (the parameter file)
    # publishes tracks only from its start on, each at an exchange stamp
    reports = [r for m in _read(bag, topics.DIAGNOSTICS) for r in cv.diagnostics_from_ros(m)[1]
               if r.name == "tracker" and r.value("updated") is not None]
    assert len(reports) >= len(truths) - 2
    truth_stamps = {cv.truth_from_ros(m).stamp_ns for m in truths}
    assert 0 < len(tracks) and {cv.track_from_ros(m).stamp_ns for m in tracks} <= truth_stamps


def test_batch_and_graph_give_identical_fixes_and_tracks(tmp_path: Path) -> None:
    seed, n = 11, 8
    scene = default_scene()
    bag = tmp_path / "same"
    opts = RunOptions(PARAMS, bag, rate_factor=5.0, seed=seed, max_exchanges=n)
    opts.extra["tracker"] = study_prior_params(opts)
    opts.extra["tracker"]["pairing_timeout_s"] = 20.0
    run_in_process(opts)
    batch = pass1(scene, StudyConfig(runs=1, seed=seed, max_exchanges=n, **load_params(PARAMS)), 0,
                  trace_trajectory(scene))
    ref = batch["default"]  # the study's row of the shipped tracker section: what the graph's tracker runs
    tracks = [cv.track_from_ros(m) for m in _read(bag, topics.TRACK)]
    assert len(tracks) == n
    np.testing.assert_array_equal(np.array([t.state for t in tracks]), ref.track_state)
    fixes = [cv.fix_from_ros(m) for m in _read(bag, topics.FIX)]
    have = np.isfinite(ref.fix_xy[:, 0])
    assert len(fixes) == int(have.sum())
    np.testing.assert_array_equal(np.array([f.position_m[:2] for f in fixes]), ref.fix_xy[have])
    np.testing.assert_array_equal(np.array([f.covariance_m2 for f in fixes]), ref.fix_cov[have])


def test_first_fix_start_of_the_parameter_file_equals_the_core_and_stops_promptly(tmp_path: Path) -> None:
    # No --study-prior: the tracker initiates from fixes (config: first-fix, init_max_std_m,
    # init_confirm_fixes), so the first exchanges have no track; the run must still end when
    # the tracker has processed the last exchange (not after the drain timeout), and the graph's
    # tracks equal the core tracker's on the same estimates.
    from v2x_tracker.core.tracker import Tracker, TrackerParams

    seed, n = 2, 12
    scene = default_scene()
    bag = tmp_path / "ff"
    opts = RunOptions(PARAMS, bag, rate_factor=5.0, seed=seed, max_exchanges=n, drain_timeout_s=30.0)
    opts.extra["tracker"] = {"pairing_timeout_s": 20.0}
    t0 = time.monotonic()
    run_in_process(opts)
    assert time.monotonic() - t0 < 25.0  # well before the 30 s drain timeout
    est = pass1(scene, StudyConfig(runs=1, seed=seed, max_exchanges=n), 0, trace_trajectory(scene))["run"]
    sec = yaml.safe_load(PARAMS.read_text())["tracker"]["ros__parameters"]
    assert sec["prior"] == "first-fix" and sec["init_confirm_fixes"] > 1
    keys = {f.name for f in dataclasses.fields(TrackerParams)} & set(sec)  # every tracker setting of the file
    assert {"covariance_mode", "eeclb_angles", "relinearise_updates", "init_confirm_fixes"} <= keys
    core = Tracker(scene.system, TrackerParams(**{k: sec[k] for k in keys}))
    want = [s.track for k in range(n) if (s := core.step(int(est.stamps_ns[k]), est.dl[k], est.ul[k])).track]
    tracks = [cv.track_from_ros(m) for m in _read(bag, topics.TRACK)]
    assert 0 < len(tracks) < n and len(tracks) == len(want)
    np.testing.assert_array_equal(np.array([t.state for t in tracks]), np.array([w.state for w in want]))
