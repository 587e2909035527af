"""Benchmark of the graph end to end (issue 7), written to bench/results/pipeline.json.

1. Latency per exchange at 10 Hz (real time): from the simulator publishing the exchange's
   observations to the tracker publishing its track, one process (publishers instrumented)
   and one process per node (a probe subscriber in this process; DDS on the loopback).
2. Accelerated mode on simulated time: the whole 101-exchange pass at increasing rate
   factors; the achieved factor is (simulated span) / (wall time from the first to the last
   track), "sustained" when every track arrives, the tracker made as many updates (fixes) as
   in the slowest in-process run (the graph is deterministic; a graph that falls behind
   loses pairs: with one process per node the DL paths run ahead of the UL ones and the
   tracker's pairing buffer overflows), and the achieved factor is >= 90 % of the requested
   one. The ladder stops at the first factor not sustained; in one process the CPU time per
   exchange (first observation to last track) is recorded too.
3. The wall time of ``v2x-study --runs 100`` (all methods, both identifications, 2 workers).

Run: ``python bench/pipeline.py [--quick]`` (about 4 minutes; --quick skips the study).
"""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(60 + os.getpid() % 30))
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import struct  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from machine_speed import reference_ms  # noqa: E402  (bench/ is on sys.path)
from v2x_bringup.pipeline.pipeline import RunOptions, run_in_process, run_processes, study_prior_params  # noqa: E402
from v2x_msgs_py.conversions import stamp_from_ros  # noqa: E402

from v2x_msgs_py import topics  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / "config" / "intersection.yaml"
OUT = ROOT / "bench" / "results" / "pipeline.json"


def _percentiles(values_ms: list[float]) -> dict[str, float]:
    v = np.asarray(values_ms, dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {
        "n": int(v.size),
        "median_ms": float(np.median(v)),
        "p90_ms": float(np.percentile(v, 90)),
        "max_ms": float(v.max()),
    }


class _Clock:
    """Wall times of the first CSI and of the track, per exchange stamp."""

    def __init__(self) -> None:
        self.csi: dict[int, float] = {}
        self.track: dict[int, float] = {}
        self.lock = threading.Lock()
        self.cpu_first_csi_s = float("nan")  # process CPU time at the first CSI, the last track
        self.cpu_last_track_s = float("nan")
        self.thread_csi: dict[int, float] = {}  # CPU time of the marking thread
        self.thread_track: dict[int, float] = {}

    def mark(self, topic: str, stamp_ns: int) -> None:
        t = time.perf_counter()
        with self.lock:
            if topic == topics.TRACK:
                self.track.setdefault(stamp_ns, t)
                self.thread_track.setdefault(stamp_ns, time.thread_time())
                self.cpu_last_track_s = time.process_time()
            else:
                if not self.csi:
                    self.cpu_first_csi_s = time.process_time()
                self.csi.setdefault(stamp_ns, t)
                self.thread_csi.setdefault(stamp_ns, time.thread_time())

    def cpu_ms_per_exchange(self) -> float:
        """CPU time of this process per exchange from the first observation to the last
        track (one process: the whole graph, less noisy than wall time on a shared machine)."""
        n = len(self.track)
        return 1e3 * (self.cpu_last_track_s - self.cpu_first_csi_s) / n if n else float("nan")

    def latencies_ms(self) -> list[float]:
        return [1e3 * (self.track[s] - self.csi[s]) for s in sorted(self.track) if s in self.csi]

    def cpu_latencies_ms(self) -> list[float]:
        """One process: the executor thread's CPU time from observation to track (the work on
        the critical path, without the time other jobs of the machine took the core)."""
        common = sorted(set(self.thread_track) & set(self.thread_csi))
        return [1e3 * (self.thread_track[s] - self.thread_csi[s]) for s in common]

    def span_s(self) -> float:
        ts = sorted(self.track.values())
        return ts[-1] - ts[0] if len(ts) > 1 else float("nan")


def _cdr_stamp_ns(raw: bytes) -> int:
    """header.stamp of a serialized message that starts with a std_msgs/Header (Image,
    Odometry), read from the CDR bytes: the probe never deserializes a 37 kB observation."""
    if raw[1] != 1:  # encapsulation CDR_LE (every Fast DDS publisher on x86)
        raise ValueError(f"unexpected CDR encapsulation {raw[:4].hex()}")
    sec, nanosec = struct.unpack_from("<iI", raw, 4)
    return int(sec) * 1_000_000_000 + int(nanosec)


def _instrument(clock: _Clock) -> Any:
    def hook(nodes: dict[str, Any]) -> None:
        for node in nodes.values():
            for pub in node.publishers:
                name = pub.topic_name
                if name in (topics.RSU_CSI, topics.CRU_CSI, topics.TRACK):
                    original = pub.publish

                    def publish(msg: Any, _orig: Any = original, _name: str = name) -> None:
                        _orig(msg)  # the time is taken after the publish call returns
                        clock.mark(_name, stamp_from_ros(msg.header.stamp))

                    pub.publish = publish

    return hook


def core_floor(n: int = 101) -> dict[str, float]:
    """CPU time per exchange of the work without ROS (simulate, estimate UL and DL with the
    warm start, as the nodes do): the floor under the graph's CPU per exchange on this
    machine at this moment (the shared machine's speed varied by 2-3x within an hour)."""
    import dataclasses

    from v2x_bringup.study.core.study import METHODS, StudyConfig, prior_for_run, tracker_params
    from v2x_channel_sim.core.simulate import RunSimulator
    from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
    from v2x_estimator.core.warm import SequentialEstimator
    from v2x_msgs_py.types import SystemConfig
    from v2x_tracker.core.tracker import Tracker

    from v2x_bringup import paramfile

    scene = paramfile.scene(PARAMS)
    sim = RunSimulator(scene, seed=1)
    t0 = time.process_time()
    exchanges = [sim.exchange(k) for k in range(min(n, sim.n_exchanges))]
    out = {"simulate_ms": 1e3 * (time.process_time() - t0) / len(exchanges)}
    names = {f.name for f in dataclasses.fields(EstimatorParams)}
    paths: dict[str, list[Any]] = {}
    for link, node in (("ul", "estimator_ul"), ("dl", "estimator_dl")):
        section = paramfile.section(PARAMS, node)
        params = EstimatorParams(**{k: v for k, v in section.items() if k in names})
        seq = SequentialEstimator(
            ChannelEstimator(SystemConfig(), params), warm_start=bool(section.get("warm_start", True))
        )
        t0 = time.process_time()
        paths[link] = [seq.process(ex.ul if link == "ul" else ex.dl).paths for ex in exchanges]
        out[f"estimate_{link}_ms"] = 1e3 * (time.process_time() - t0) / len(exchanges)
    # the tracker's share (the graph's default, gated EECLB-NLOS, with the study's prior; its
    # code belongs to the tracker, timed here so that the budget per exchange is complete)
    t = exchanges[0].truth
    prior = prior_for_run([t.position_m[0], t.position_m[1], t.velocity_mps[0], t.velocity_mps[1]], 1)
    tparams = tracker_params(StudyConfig().tracker, scene, METHODS["eeclb-nlos"], "gated", prior)
    tracker = Tracker(scene.system, tparams)
    t0 = time.process_time()
    for k, ex in enumerate(exchanges):
        tracker.step(int(ex.truth.stamp_ns), paths["dl"][k], paths["ul"][k], exchange_index=k)
    out["track_eeclb_nlos_gated_ms"] = 1e3 * (time.process_time() - t0) / len(exchanges)
    return out


def in_process(rate_factor: float, n: int, work: Path) -> dict[str, Any]:
    clock = _Clock()
    bag = work / f"inproc_{rate_factor:g}"
    opts = RunOptions(PARAMS, bag, rate_factor, seed=1, max_exchanges=n, drain_timeout_s=5.0)
    opts.extra["tracker"] = study_prior_params(opts)  # a state from exchange 0: every exchange is timed
    t0 = time.perf_counter()
    counts = run_in_process(opts, on_nodes=_instrument(clock))
    wall = time.perf_counter() - t0
    return {
        "rate_factor": rate_factor,
        "exchanges": n,
        "tracks": counts.get(topics.TRACK, 0),
        "fixes": counts.get(topics.FIX, 0),
        "wall_s": wall,
        "cpu_ms_per_exchange": clock.cpu_ms_per_exchange(),
        "latency": _percentiles(clock.latencies_ms()),
        "latency_cpu": _percentiles(clock.cpu_latencies_ms()),
        "track_span_s": clock.span_s(),
    }


def processes(rate_factor: float, n: int, work: Path) -> dict[str, Any]:
    """One process per node; a probe in this process timestamps what it receives."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from v2x_msgs_py import qos

    clock = _Clock()
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_probe", context=context)
    for topic, cls in ((topics.RSU_CSI, Image), (topics.CRU_CSI, Image), (topics.TRACK, Odometry)):
        # raw: this process shares the two cores with the graph; deserializing every CSI
        # image here would cost the graph time
        node.create_subscription(cls, topic, lambda b, t=topic: clock.mark(t, _cdr_stamp_ns(b)), qos.DATA, raw=True)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.01)

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    try:
        bag = work / f"procs_{rate_factor:g}"
        t0 = time.perf_counter()
        opts = RunOptions(PARAMS, bag, rate_factor, seed=1, max_exchanges=n, processes=True, drain_timeout_s=5.0)
        opts.extra["tracker"] = study_prior_params(opts)
        # The probe is a third subscriber of each CSI topic: the simulator waits until it has
        # matched it too (discovery between two processes can take seconds on a loaded
        # machine; without this the probe once saw no observation at all).
        opts.extra["channel_sim"] = {"wait_for_subscribers": 3}
        counts = run_processes(opts)
        wall = time.perf_counter() - t0
    finally:
        stop.set()
        th.join()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    return {
        "rate_factor": rate_factor,
        "exchanges": n,
        "tracks": counts.get(topics.TRACK, 0),
        "fixes": counts.get(topics.FIX, 0),
        "wall_s": wall,
        "latency": _percentiles(clock.latencies_ms()),
        "track_span_s": clock.span_s(),
    }


def accelerated(kind: str, factors: list[float], work: Path, fixes_ref: list[int]) -> list[dict[str, Any]]:
    """``fixes_ref``: the fixes of the first in-process run (set by it when empty)."""
    out = []
    for f in factors:
        r = in_process(f, 101, work) if kind == "in-process" else processes(f, 101, work)
        if not fixes_ref:
            fixes_ref.append(r["fixes"])
        sim_span_s = 10.0  # 101 exchanges, 100 ms apart
        achieved = sim_span_s / r["track_span_s"] if r["track_span_s"] > 0 else float("nan")
        keeps_up = r["tracks"] >= 100 and r["fixes"] >= fixes_ref[0]
        sustained = bool(keeps_up and achieved >= 0.9 * f)
        r.update(achieved_factor=achieved, fixes_expected=fixes_ref[0], sustained=sustained)
        out.append(r)
        extra = f"  cpu {r['cpu_ms_per_exchange']:.2f} ms/exchange" if "cpu_ms_per_exchange" in r else ""
        print(
            f"  {kind:10s} x{f:<6g} achieved x{achieved:6.1f}  tracks {r['tracks']}/101  fixes {r['fixes']}/"
            f"{fixes_ref[0]}  latency median {r['latency'].get('median_ms', float('nan')):.2f} ms{extra}",
            flush=True,
        )
        if not r["sustained"]:
            break
    return out


def replay(bag: Path, factor: float, work: Path, n: int) -> dict[str, Any]:
    """Accelerated replay: player_node plays the recorded paths of a real-time run (log time =
    real time) at ``factor`` x real time through a fresh tracker_node into a recorder (one
    process, one executor); achieved = recorded span / replayed span of the tracks."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from v2x_bringup.recording.player import PlayerNode
    from v2x_bringup.recording.recorder import RecorderNode
    from v2x_tracker.node import TrackerNode

    clock = _Clock()
    context = Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    out_bag = work / f"replay_{factor:g}"
    rec = RecorderNode(
        context=context,
        parameter_overrides=[
            Parameter("bag_path", value=str(out_bag)),
            Parameter("topics", value=[topics.TRACK, topics.FIX]),
        ],
    )
    # The study prior, as in the recorded run: a track at every exchange (a first-fix start
    # publishes none before its start, and the count of tracks would never be reached).
    prior = study_prior_params(RunOptions(PARAMS, out_bag, 1.0, seed=1, max_exchanges=n))
    trk = TrackerNode(
        context=context,
        cli_args=["--ros-args", "--params-file", str(PARAMS)],
        parameter_overrides=[Parameter(k, value=v) for k, v in prior.items()],
    )
    player = PlayerNode(
        context=context,
        parameter_overrides=[
            Parameter("bag_path", value=str(bag)),
            Parameter("topics", value=[topics.RSU_PATHS, topics.CRU_PATHS]),
            Parameter("rate_factor", value=float(factor)),
            Parameter("publish_clock", value=False),
            Parameter("delay_s", value=1.0),
            Parameter("tick_period_s", value=0.0005),
        ],
    )
    nodes = [rec, trk, player]
    for node in nodes:
        executor.add_node(node)
    _instrument(clock)({"tracker": trk})
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and not (player.finished and rec.counts.get(topics.TRACK, 0) >= n):
        executor.spin_once(timeout_sec=0.001)
    if player.finished:
        t_drain = time.monotonic() + 2.0
        while time.monotonic() < t_drain and rec.counts.get(topics.TRACK, 0) < n:
            executor.spin_once(timeout_sec=0.01)
    counts = rec.close()
    for node in nodes:
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()
    rclpy.shutdown(context=context)
    from v2x_bringup.recording.bagtool import iter_raw

    log_ns = [t for _topic, t, _raw in iter_raw(bag, [topics.RSU_PATHS])]
    recorded_span_s = (max(log_ns) - min(log_ns)) / 1e9  # the player replays the log-time axis
    achieved = recorded_span_s / clock.span_s() if clock.span_s() > 0 else float("nan")
    return {
        "rate_factor": factor,
        "tracks": counts.get(topics.TRACK, 0),
        "achieved_factor": achieved,
        "recorded_span_s": recorded_span_s,
        "replayed_track_span_s": clock.span_s(),
        "sustained": bool(counts.get(topics.TRACK, 0) >= n and achieved >= 0.9 * factor),
    }


def _replays(work: Path) -> dict[str, Any]:
    print("accelerated replay of recorded paths through a fresh tracker", flush=True)
    source = work / "inproc_1"  # the real-time run of the latency measurement (40 exchanges)
    rows = []
    for f in (10.0, 25.0, 50.0, 100.0):  # player_node caps rate_factor at 100
        r = replay(source, f, work, 40)
        rows.append(r)
        print(f"  replay x{f:<6g} achieved x{r['achieved_factor']:6.1f} tracks {r['tracks']}", flush=True)
    ok = [r["achieved_factor"] for r in rows if r["sustained"]]
    return {"replay_paths_through_tracker": rows, "highest_sustained_replay": max(ok) if ok else None}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="skip the 100-run study")
    parser.add_argument(
        "--replay-only", action="store_true", help="redo only the replay section (merged into the JSON)"
    )
    args = parser.parse_args()
    if args.replay_only:
        result = json.loads(OUT.read_text()) if OUT.exists() else {}
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            in_process(1.0, 40, work)
            result.update(_replays(work))
        OUT.write_text(json.dumps(result, indent=2))
        print(f"written {OUT}")
        return 0
    result: dict[str, Any] = {
        "benchmark": "pipeline",
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        # bench/machine_speed.py: this VM's speed varies 2-3x; compare runs with it
        "reference_workload_ms": {"start": reference_ms()},
    }
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        result["core_floor_cpu_per_exchange"] = core_floor()
        print("without ROS, CPU ms per exchange:", result["core_floor_cpu_per_exchange"], flush=True)
        print("latency at 10 Hz (real time), 40 exchanges", flush=True)
        result["latency_10hz_in_process"] = in_process(1.0, 40, work)
        print("  in-process:", result["latency_10hz_in_process"]["latency"], flush=True)
        print("  in-process, CPU time on the path:", result["latency_10hz_in_process"]["latency_cpu"], flush=True)
        result["latency_10hz_processes"] = processes(1.0, 40, work)
        print("  processes: ", result["latency_10hz_processes"]["latency"], flush=True)
        print("accelerated, whole pass", flush=True)
        ladder = [5.0, 10.0, 12.5, 15.0, 20.0, 25.0, 50.0, 100.0]
        fixes_ref: list[int] = []
        result["accelerated_in_process"] = accelerated("in-process", ladder, work, fixes_ref)
        result["accelerated_processes"] = accelerated("processes", ladder, work, fixes_ref)
        result.update(_replays(work))
        for key in ("accelerated_in_process", "accelerated_processes"):
            ok = [r["achieved_factor"] for r in result[key] if r["sustained"]]
            result[f"highest_sustained_{key.split('_', 1)[1]}"] = max(ok) if ok else None
        if not args.quick:
            print("v2x-study --runs 100 --workers 2", flush=True)
            t0 = time.perf_counter()
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "v2x_bringup.study.study",
                    "--runs",
                    "100",
                    "--workers",
                    "2",
                    "--no-cache",
                    "--out",
                    str(work / "study"),
                ],
                capture_output=True,
                text=True,
            )
            result["study_100_runs"] = {"wall_s": time.perf_counter() - t0, "returncode": proc.returncode}
            print(f"  {result['study_100_runs']['wall_s']:.1f} s", flush=True)
    result["reference_workload_ms"]["end"] = reference_ms()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2))
    print(f"written {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
