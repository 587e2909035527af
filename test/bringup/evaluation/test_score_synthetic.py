"""v2x-score on synthetic bags with known errors: exact RMSE, percentiles, rates; valid PNGs;
error cases exit 2 with one line; no rclpy in the scorer."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import bags as bag_helpers

N = 40
RSU = np.array([0.0, 0.0, 10.0])
FIX_SIGMA_M = 0.5
NO_FIX = (7, 21, 33)  # exchanges without a fix
NLOS = (3, 11)  # fixes 12 m too far from the RSU (a wrong path)


def _truth_pos(k: int) -> np.ndarray:
    return np.array([1.6, -60.0 + 3.0 * k, 1.5])


def _track_err(k: int) -> np.ndarray:
    # magnitudes 0.1 k / N ... in a rotating direction: |e| = 0.05 + 0.01 k
    a = 0.7 * k
    return (0.05 + 0.01 * k) * np.array([math.cos(a), math.sin(a)])


def _fix_offset(k: int, truth: np.ndarray) -> np.ndarray:
    """3-D offset of the fix: radial error r_k (so the range error is exactly r_k)."""
    u = (truth - RSU) / np.linalg.norm(truth - RSU)
    r = 12.0 if k in NLOS else 0.2 * math.sin(k)
    return r * u


def _write(bag: Path, *, with_truth: bool = True, with_scene: bool = True, with_track: bool = True) -> None:
    from rclpy.serialization import serialize_message
    from v2x_bringup.recording import qos_to_rosbags
    from v2x_bringup.recording.bagtool import BagWriter
    from v2x_msgs_py.types import GroundTruth, PositionFix, TrackEstimate

    from v2x_msgs_py import conversions, qos, topics

    w = BagWriter(bag)
    w.open()
    c = {t: w.add_topic(t, topics.TOPIC_TYPES[t], [qos_to_rosbags(qos.profile_for(t))]) for t in topics.TOPIC_TYPES}
    if with_scene:
        w.write(c[topics.SCENE], 1, serialize_message(bag_helpers.scene_message()))
    for k in range(N):
        stamp = 10**9 + k * 10**8
        truth = _truth_pos(k)
        if with_truth:
            w.write(
                c[topics.TRUTH],
                stamp,
                serialize_message(conversions.truth_to_ros(GroundTruth(stamp, truth, [0, 14.0, 0], k))),
            )
        if k not in NO_FIX:
            fix = PositionFix(stamp, truth + _fix_offset(k, truth), FIX_SIGMA_M**2 * np.eye(2))
            w.write(c[topics.FIX], stamp + 1, serialize_message(conversions.fix_to_ros(fix)))
        if with_track:
            xy = truth[:2] + _track_err(k)
            track = TrackEstimate(stamp, np.array([xy[0], xy[1], 0.0, 14.0]), np.diag([0.01, 0.04, 0.1, 0.1]), 1.5)
            w.write(c[topics.TRACK], stamp + 2, serialize_message(conversions.track_to_ros(track)))
    w.close()


def _expected() -> dict[str, Any]:
    track_e = np.array([np.linalg.norm(_track_err(k)) for k in range(N)])
    fix_e, range_e, nees_fix = [], [], []
    for k in range(N):
        if k in NO_FIX:
            continue
        t = _truth_pos(k)
        off = _fix_offset(k, t)
        fix_e.append(np.hypot(off[0], off[1]))
        range_e.append(12.0 if k in NLOS else 0.2 * math.sin(k))
        nees_fix.append((off[0] ** 2 + off[1] ** 2) / FIX_SIGMA_M**2)
    return {"track": track_e, "fix": np.array(fix_e), "range": np.array(range_e), "fix_nees": np.array(nees_fix)}


def test_score_gives_the_known_numbers(tmp_path: Path) -> None:
    from v2x_bringup.evaluation.score import score_bag

    bag = tmp_path / "synthetic"
    _write(bag)
    s = score_bag(bag)
    want = _expected()
    assert s["scored_against_truth"] and s["n_exchanges"] == N
    assert s["rsu_position_source"] == "/v2x/scene rsu marker"
    for key in ("track", "fix"):
        e = want[key]
        assert s[key]["n"] == e.size
        assert s[key]["rmse_m"] == pytest.approx(math.sqrt(np.mean(e**2)), rel=1e-12)
        assert s[key]["mean_m"] == pytest.approx(np.mean(e), rel=1e-12)
        for p in (68, 90, 95):
            assert s[key][f"p{p}_m"] == pytest.approx(np.percentile(e, p), rel=1e-12)
    # Track errors are 0.05 + 0.01 k exactly: RMSE in closed form.
    k = np.arange(N)
    assert s["track"]["rmse_m"] == pytest.approx(math.sqrt(np.mean((0.05 + 0.01 * k) ** 2)), rel=1e-12)
    assert s["track"]["max_m"] == pytest.approx(0.05 + 0.01 * (N - 1), rel=1e-12)
    assert s["fix"]["n_missing"] == len(NO_FIX)
    assert s["los_range"]["rmse_m"] == pytest.approx(math.sqrt(np.mean(want["range"] ** 2)), rel=1e-9)
    assert s["los_range"]["mean_m"] == pytest.approx(np.mean(want["range"]), rel=1e-9, abs=1e-12)
    li = s["los_identification"]
    assert li["tolerance_m"] == pytest.approx(299_792_458.0 / (2 * 288 * 60e3))
    assert li["n_identified"] == N - len(NO_FIX) - len(NLOS)
    assert li["rate"] == pytest.approx((N - len(NO_FIX) - len(NLOS)) / N)
    assert s["no_update_fraction"] == pytest.approx(len(NO_FIX) / N)
    assert s["fix_nees"]["mean"] == pytest.approx(np.mean(want["fix_nees"]), rel=1e-9)
    assert s["fix_nees"]["n"] == N - len(NO_FIX) and s["fix_nees"]["dof"] == 2


def test_cli_writes_valid_outputs_and_refuses_to_overwrite(tmp_path: Path) -> None:
    import matplotlib.image

    bag = tmp_path / "synthetic"
    _write(bag)
    cmd = [sys.executable, "-m", "v2x_bringup.evaluation.score", str(bag)]
    rc = subprocess.run(cmd, capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
    assert "track" in rc.stdout and "LoS identification rate" in rc.stdout
    out = bag / "score"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_exchanges"] == N
    rows = (out / "per_exchange.csv").read_text().strip().splitlines()
    assert len(rows) == N + 1 and rows[0].startswith("stamp_ns,exchange")
    header = rows[0].split(",")
    first = dict(zip(header, rows[1].split(","), strict=True))
    assert float(first["track_err_m"]) == pytest.approx(0.05, rel=1e-12)
    no_fix_row = dict(zip(header, rows[1 + NO_FIX[0]].split(","), strict=True))
    assert no_fix_row["fix_err_m"] == "" and no_fix_row["los_identified"] == "0"
    for name in ("trajectory.png", "error_along_lane.png", "error_cdf.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        img = matplotlib.image.imread(out / name)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
        assert float(np.std(img)) > 0.01, f"{name} is blank"
    before = (out / "summary.json").read_bytes()
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 2 and "--force" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert (out / "summary.json").read_bytes() == before
    forced = subprocess.run([*cmd, "--force", "--out", str(out)], capture_output=True, text=True)
    assert forced.returncode == 0, forced.stderr


def test_bag_without_truth_is_scored_for_consistency(tmp_path: Path) -> None:
    from v2x_bringup.evaluation.score import score_run, write_outputs

    bag = tmp_path / "notruth"
    _write(bag, with_truth=False, with_scene=False)
    r = score_run(bag)
    s = r.summary
    assert not s["scored_against_truth"] and "consistency only" in s["note"]
    assert "track" not in s and s["rsu_position_source"] == "SystemConfig() default"
    assert s["n_exchanges"] == N and s["no_update_fraction"] == pytest.approx(len(NO_FIX) / N)
    assert s["fix_minus_track"]["n"] == N - len(NO_FIX)
    paths = write_outputs(s, r.per_exchange, tmp_path / "out", scene=r.scene)
    assert all(p.exists() for p in paths)


def test_errors_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from rclpy.serialization import serialize_message
    from v2x_bringup.recording.bagtool import BagWriter

    from v2x_msgs_py import topics

    only_scene = tmp_path / "only_scene"
    w = BagWriter(only_scene)
    w.open()
    w.write(
        w.add_topic(topics.SCENE, topics.TOPIC_TYPES[topics.SCENE]), 5, serialize_message(bag_helpers.scene_message())
    )
    w.close()
    empty = tmp_path / "empty"
    w = BagWriter(empty)
    w.open()
    w.add_topic(topics.TRUTH, topics.TOPIC_TYPES[topics.TRUTH])
    w.close()
    corrupt = tmp_path / "corrupt"
    _write(corrupt)
    mcap = corrupt / "corrupt.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    unfinished = tmp_path / "unfinished"
    _write(unfinished)
    (unfinished / "metadata.yaml").unlink()
    for bag, what in [
        (tmp_path / "missing", "does not exist"),
        (empty, "holds no messages"),
        (only_scene, f"missing topics {topics.TRACK} and {topics.FIX}"),
        (corrupt, "cannot be read"),
        (unfinished, "missing metadata.yaml"),
    ]:
        from v2x_bringup.evaluation.score import main

        assert main([str(bag)]) == 2
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and str(bag) in lines[0] and what in lines[0], err
        assert not (bag / "score").exists()


def test_scorer_and_core_import_no_rclpy() -> None:
    code = (
        "import sys; import v2x_bringup.evaluation.score, v2x_bringup.recording.bagtool, "
        "v2x_bringup.evaluation.core.metrics, v2x_bringup.recording.core.bagio; "
        "from v2x_bringup.evaluation import score_run; from v2x_bringup.recording import iter_decoded; "
        "bad = [m for m in sys.modules if m.split('.')[0] in "
        "('rclpy', 'rosidl_runtime_py', 'sensor_msgs', 'nav_msgs')]; assert not bad, bad"
    )
    rc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr


def test_nis_recovered_from_the_bag_equals_the_filter_nis(tmp_path: Path) -> None:
    """A hand-written Joseph-form KF (CV model, H = [I 0]) runs on noisy fixes; its posterior,
    fixes and the tracker-style /diagnostics (updated, nis) go to a bag. The scorer's NIS,
    recovered from fix and posterior alone, equals the filter's innovation NIS."""
    from rclpy.serialization import serialize_message
    from v2x_bringup.evaluation.score import score_run
    from v2x_bringup.recording.bagtool import BagWriter
    from v2x_msgs_py.types import DiagnosticReport, GroundTruth, PositionFix, TrackEstimate

    from v2x_msgs_py import conversions, topics

    rng = np.random.default_rng(11)
    dt, q_acc = 0.1, 0.1
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    g = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
    q = q_acc**2 * g @ g.T
    h = np.hstack([np.eye(2), np.zeros((2, 2))])
    x = np.array([1.6, -60.0, 0.0, 14.0])
    p = np.diag([1.0, 1.0, 1.0, 1.0])
    skipped = {5, 6, 17}
    bag = tmp_path / "kf"
    w = BagWriter(bag)
    w.open()
    c = {t: w.add_topic(t, topics.TOPIC_TYPES[t]) for t in (topics.TRUTH, topics.FIX, topics.TRACK, topics.DIAGNOSTICS)}
    want_nis = []
    for k in range(30):
        stamp = 10**9 + k * 10**8
        truth = np.array([1.6, -60.0 + 1.4 * k, 1.5])
        r = np.diag([0.3, 0.6]) ** 2
        z = truth[:2] + rng.multivariate_normal(np.zeros(2), r)
        if k:
            x = f @ x
            p = f @ p @ f.T + q
        nis_k = math.nan
        if k not in skipped:
            s = h @ p @ h.T + r
            nu = z - h @ x
            gain = p @ h.T @ np.linalg.inv(s)
            x = x + gain @ nu
            ikh = np.eye(4) - gain @ h
            p = ikh @ p @ ikh.T + gain @ r @ gain.T
            nis_k = float(nu @ np.linalg.solve(s, nu))
        want_nis.append(nis_k)
        p = 0.5 * (p + p.T)
        w.write(
            c[topics.TRUTH], stamp, serialize_message(conversions.truth_to_ros(GroundTruth(stamp, truth, [0, 14, 0])))
        )
        fix = PositionFix(stamp, np.array([z[0], z[1], 1.5]), r)
        w.write(c[topics.FIX], stamp, serialize_message(conversions.fix_to_ros(fix)))
        track = TrackEstimate(stamp, x, p, 1.5, k not in skipped)
        w.write(c[topics.TRACK], stamp, serialize_message(conversions.track_to_ros(track)))
        report = DiagnosticReport(
            "tracker", values=(("updated", str(k not in skipped).lower()), ("nis", repr(nis_k))), hardware_id="rsu"
        )
        w.write(c[topics.DIAGNOSTICS], stamp, serialize_message(conversions.diagnostics_to_ros(stamp, [report])))
    w.close()
    result = score_run(bag)
    s = result.summary
    assert s["no_update_source"].startswith("tracker /diagnostics")
    assert s["no_update_fraction"] == pytest.approx(len(skipped) / 30)
    got = result.per_exchange["nis"]
    want = np.array(want_nis)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)], rtol=1e-8)
    np.testing.assert_allclose(result.per_exchange["nis_reported"], want, rtol=1e-15)
    assert s["nis"]["n"] == 30 - len(skipped) and s["nis_reported"]["n"] == 30 - len(skipped)


def test_bag_with_fixes_only_scores_the_fixes(tmp_path: Path) -> None:
    from v2x_bringup.evaluation.score import score_run, write_outputs

    bag = tmp_path / "fixes_only"
    _write(bag, with_track=False)
    r = score_run(bag)
    s = r.summary
    want = _expected()["fix"]
    assert s["fix"]["rmse_m"] == pytest.approx(math.sqrt(np.mean(want**2)), rel=1e-12)
    assert s["track"]["n"] == 0 and s["track"]["rmse_m"] != s["track"]["rmse_m"]  # NaN
    assert s["nis"]["n"] == 0
    paths = write_outputs(s, r.per_exchange, tmp_path / "out", scene=r.scene)
    summary = json.loads(paths[0].read_text())
    assert summary["track"]["rmse_m"] is None  # NaN -> null in the JSON


def test_score_draws_the_posterior_crb_of_the_recorded_pass(tmp_path: Path) -> None:
    """The bag shows the built-in intersection: the PCRB columns are the study's PCRB along the
    recorded truth (same trajectory_pcrb, the bag's stamps); --no-bound leaves them out; a
    scene the markers do not match gets no bound and says so."""
    from v2x_bringup.evaluation import trajectory_pcrb
    from v2x_bringup.evaluation.score import score_run
    from v2x_channel_sim.core.scene import default_scene

    bag = tmp_path / "b"
    _write(bag)
    r = score_run(bag)
    truth = np.array([_truth_pos(k) for k in range(N)])
    stamps = 10**9 + np.arange(N) * 10**8
    ref = trajectory_pcrb(default_scene(), truth, stamps, variant="scene")
    np.testing.assert_array_equal(r.per_exchange["pcrb_scene_m"], ref)
    assert np.all(r.per_exchange["pcrb_los_m"] > 0) and "built-in" in r.summary["pcrb_scene"]
    assert r.summary["track_rmse_over_pcrb"]["median"] > 0
    assert "pcrb_scene_m" not in score_run(bag, with_bound=False).per_exchange
    other = tmp_path / "nosc"
    _write(other, with_scene=False)
    s = score_run(other)
    assert "pcrb_scene_m" not in s.per_exchange and "no /v2x/scene" in s.summary["pcrb_scene"]
