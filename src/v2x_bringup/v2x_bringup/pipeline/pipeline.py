"""``v2x-pipeline``: the whole graph without ros2 launch.

channel_sim_node -> estimator_node (UL) + estimator_node (DL) -> tracker_node, with
recorder_node writing every topic to an MCAP bag. Either all nodes in this process on one
SingleThreadedExecutor (default) or one process per node talking over DDS on the loopback
(``--processes``), exactly as ``ros2 run`` would start them. It stops when the trajectory
ends, closes the bag and prints the score. Ctrl-C stops everything with the bag finished.
"""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import datetime as _dt  # noqa: E402
import math  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from v2x_msgs_py.errors import SettingError, V2xError  # noqa: E402
from v2x_msgs_py.startup import ArgumentParser, quiet_interrupts_in_finalizers  # noqa: E402

from v2x_msgs_py import topics  # noqa: E402

from .. import paramfile  # noqa: E402
from ..errors import PipelineError  # noqa: E402


class StartError(PipelineError):
    """The graph could not start: a node refused its configuration (exit code 2)."""

#: Node name -> (package, executable, remappings). The names are the sections of the
#: parameter file (config/intersection.yaml).
GRAPH: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "channel_sim": ("v2x_channel_sim", "channel_sim_node", ()),
    "estimator_ul": ("v2x_estimator", "estimator_node", ("csi:=/v2x/rsu/csi", "paths:=/v2x/rsu/paths")),
    "estimator_dl": ("v2x_estimator", "estimator_node",
                     ("csi:=/v2x/cru/csi", "paths:=/v2x/cru/paths", "ul_paths:=/v2x/rsu/paths")),
    "tracker": ("v2x_tracker", "tracker_node", ()),
    "recorder": ("v2x_bringup", "recorder_node", ()),
}
DEFAULT_PARAMS = Path("config/intersection.yaml")
#: A run is complete when every exchange has both links' paths, the truth and a track, or when
#: the tracker has processed every exchange (no track exists before a first-fix start or after a
#: dropped track, docs/tracker.md "Track initiation"; one tracker /diagnostics report per exchange).
DONE_TOPICS = (topics.RSU_PATHS, topics.CRU_PATHS, topics.TRUTH, topics.TRACK)
#: Name of tracker_node's per-exchange /diagnostics status (v2x_tracker.node.DIAG_NAME) and a
#: key only its per-exchange reports carry.
TRACKER_STATUS = ("tracker", "updated")


def _tracker_exchange_reports(msg: Any) -> int:
    """Per-exchange tracker reports in a DiagnosticArray (rejections carry no ``updated``)."""
    name, key = TRACKER_STATUS
    return sum(1 for st in msg.status if st.name == name and any(kv.key == key for kv in st.values))


def _recorder_received(msg: Any, into: dict[str, int]) -> None:
    """The recorder's per-topic ``received:<topic>`` counts of a DiagnosticArray, into ``into``."""
    for st in msg.status:
        if st.hardware_id == "recorder" and st.name.endswith(": bag"):
            for kv in st.values:
                if kv.key.startswith("received:"):
                    into[kv.key.removeprefix("received:")] = int(kv.value)


#: Nodes that consume stamped data and run on the simulator's /clock (use_sim_time).
SIM_TIME_NODES = ("estimator_ul", "estimator_dl", "tracker")

#: One process: the order in which the executor serves the ready callbacks of a wait. The
#: chain first (observation -> paths -> track: the latency), then the recorder, whose messages
#: wait in its reader queue for a few milliseconds (their log time is the take time), then
#: the simulator's timer.
SERVING_ORDER = ("estimator_ul", "estimator_dl", "tracker", "recorder", "channel_sim")


@dataclass
class RunOptions:
    params_file: Path | None
    bag_path: Path
    rate_factor: float
    seed: int | None = None
    max_exchanges: int = 0
    study_prior: bool = False
    processes: bool = False
    drain_timeout_s: float = 10.0
    extra: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: Set by the run functions when SIGINT (Ctrl-C) stopped the run.
    interrupted: bool = False

    def overrides(self) -> dict[str, dict[str, Any]]:
        """Per-node parameters set by the harness (they beat the parameter file)."""
        # The simulator waits until its own publishers have matched the estimator and the
        # recorder on each CSI topic (and the recorder on the truth): graph-level subscription
        # counts do not prove that discovery has completed between two processes.
        # The graph runs on the simulator's clock (/clock = the exchange stamps) at every rate
        # factor, and the consumers of stamped data with use_sim_time, so that the time policy
        # judges stamps against the clock they were made on (docs/reliability.md). The recorder
        # logs receive times on the wall clock, as `ros2 bag record` does by default.
        sim: dict[str, Any] = {"loop": False, "wait_for_subscribers": 2}
        if self.rate_factor > 0:
            sim.update(use_sim_clock=True, rate_factor=float(self.rate_factor))
        if self.seed is not None:
            sim["seed"] = int(self.seed)
        if self.max_exchanges:
            sim["max_exchanges"] = int(self.max_exchanges)
        out: dict[str, dict[str, Any]] = {"channel_sim": sim, "recorder": {"bag_path": str(self.bag_path)}}
        for node in SIM_TIME_NODES:
            out[node] = {"use_sim_time": True}
        if self.rate_factor > 1.0:
            out["tracker"]["buffer_size"] = self.pairing_buffer_size()
            out["estimator_dl"]["ul_paths_buffer"] = self.pairing_buffer_size("estimator_dl", "ul_paths_buffer")
        for node, params in self.extra.items():
            out.setdefault(node, {}).update(params)
        return out

    def pairing_buffer_size(self, node: str = "tracker", key: str = "buffer_size") -> int:
        """A pairing buffer at this rate factor (the tracker's ``buffer_size``, or estimator_dl's
        ``ul_paths_buffer``: its observations waiting for their UL paths): the parameter file's
        (16 by default) times the factor, so that it spans the same wall time as at 10 Hz
        (1.6 s). With one process per node the DL paths (about 1 ms of estimation) run ahead of
        the UL paths (about 4.5 ms) whenever the chain is near its capacity; once 16 exchanges
        wait for their UL half, the tracker would give up every pair from then on. (The pairing
        timeouts are on the steady wall clock and need no scaling.)"""
        from v2x_estimator.core.settings import EstimatorNodeSettings
        from v2x_tracker.core.settings import TrackerNodeSettings

        default = getattr(TrackerNodeSettings() if node == "tracker" else EstimatorNodeSettings(), key)
        base = int(paramfile.section(self.params_file, node).get(key, default))
        return min(10_000, math.ceil(base * max(1.0, self.rate_factor)))


def expected_exchanges(opts: RunOptions) -> int:
    """How many exchanges the simulator will publish (trajectory length, capped)."""
    sim = paramfile.section(opts.params_file, "channel_sim")
    n = paramfile.scene(opts.params_file).build_trajectory().n_exchanges
    cap = opts.max_exchanges or int(sim.get("max_exchanges", 0) or 0)
    return min(n, cap) if cap else n


def study_prior_params(opts: RunOptions) -> dict[str, Any]:
    """Tracker prior equal to the Monte Carlo study's for this seed, and no re-initialisation
    (the study's trackers have none, as in the paper): batch == graph."""
    from v2x_channel_sim.core.simulate import RunSimulator

    from ..study import prior_for_run

    sim_sec = paramfile.section(opts.params_file, "channel_sim")
    scene = paramfile.scene(opts.params_file)
    seed = int(opts.seed if opts.seed is not None else sim_sec.get("seed", 1))
    t0 = RunSimulator(scene, seed=seed).truth(0)
    mean, cov = prior_for_run([t0.position_m[0], t0.position_m[1], t0.velocity_mps[0], t0.velocity_mps[1]], seed)
    return {
        "prior": "parameters",
        "prior_mean": [float(v) for v in mean],
        "prior_covariance_diag": [float(cov[i, i]) for i in range(4)],
        "reinit_after_misses": 0,
    }


# --------------------------------------------------------------------------- one process
def run_in_process(
    opts: RunOptions,
    *,
    stop_after_s: float | None = None,
    on_nodes: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, int]:
    """All nodes on one SingleThreadedExecutor (:class:`~v2x_bringup.pipeline.executor.OrderedExecutor`,
    serving the nodes in :data:`SERVING_ORDER`); returns the recorder's per-topic counts.
    ``on_nodes`` is called with the nodes once they exist (benchmarks instrument them)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException
    from rclpy.parameter import Parameter
    from v2x_channel_sim.node import ChannelSimNode
    from v2x_estimator.node import EstimatorNode
    from v2x_msgs_py.startup import ended_by_interrupt
    from v2x_tracker.node import TrackerNode

    from ..recording import RecorderNode
    from .executor import OrderedExecutor

    classes = {
        "channel_sim": ChannelSimNode,
        "estimator_ul": EstimatorNode,
        "estimator_dl": EstimatorNode,
        "tracker": TrackerNode,
        "recorder": RecorderNode,
    }
    n_expected = expected_exchanges(opts)
    overrides = opts.overrides()
    context = Context()
    rclpy.init(context=context)
    executor = OrderedExecutor(SERVING_ORDER, context=context)
    nodes: dict[str, Any] = {}
    counts: dict[str, int] = {}
    try:
        # Recorder first so that it matches every publisher before data flows.
        for name in ("recorder", "tracker", "estimator_ul", "estimator_dl", "channel_sim"):
            if name == "channel_sim":
                wanted = subscribers_before_start(watcher=False)
                _wait_for_subscribers(executor, nodes["recorder"], wanted, 30.0, {})
            _pkg, _exe, remaps = GRAPH[name]
            cli = ["--ros-args", "-r", f"__node:={name}"]
            for r in remaps:
                cli += ["-r", r]
            if opts.params_file is not None:
                cli += ["--params-file", str(opts.params_file)]
            params = [Parameter(k, value=v) for k, v in overrides.get(name, {}).items()]
            try:
                nodes[name] = classes[name](context=context, cli_args=cli, parameter_overrides=params)
            except V2xError as exc:
                raise StartError(f"node {name} refuses to start: {exc}") from None
            executor.add_node(nodes[name])
        if on_nodes is not None:
            on_nodes(nodes)
        recorder, sim = nodes["recorder"], nodes["channel_sim"]
        t_start = time.monotonic()
        t_done: float | None = None
        while context.ok():
            executor.spin_once(timeout_sec=0.01)
            c = recorder.counts
            if all(c.get(t, 0) >= n_expected for t in DONE_TOPICS[:3]) and (
                c.get(topics.TRACK, 0) >= n_expected or nodes["tracker"].n_processed >= n_expected
            ):
                break
            if sim.finished and t_done is None:
                t_done = time.monotonic()
            if t_done is not None and time.monotonic() - t_done > opts.drain_timeout_s:
                print(
                    f"v2x-pipeline: {topics.TRACK} has {c.get(topics.TRACK, 0)} of {n_expected} messages "
                    f"{opts.drain_timeout_s:.0f} s after the last exchange; stopping",
                    file=sys.stderr,
                )
                break
            if stop_after_s is not None and time.monotonic() - t_start > stop_after_s:
                raise KeyboardInterrupt
        # Let everything still queued (the last diagnostics: the executor takes one message per
        # subscription per wait, and /diagnostics has four publishers) reach the recorder: spin
        # until its counts stop growing for 0.2 s (at most drain_timeout_s).
        _drain(executor, recorder, context, opts.drain_timeout_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        opts.interrupted = True
        print("v2x-pipeline: interrupted, finishing the bag", file=sys.stderr)
    except Exception as exc:
        if not ended_by_interrupt(exc, context.ok()):  # a genuine failure, not the SIGINT's doing
            raise
        opts.interrupted = True
        print("v2x-pipeline: interrupted, finishing the bag", file=sys.stderr)
    finally:
        if "recorder" in nodes:
            counts = nodes["recorder"].close()
        for node in nodes.values():
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        if context.ok():
            rclpy.shutdown(context=context)
    return counts


def _drain(executor: Any, recorder: Any, context: Any, timeout_s: float, quiet_s: float = 0.2) -> None:
    """Spin until the recorder's counts have not changed for ``quiet_s`` (or ``timeout_s``)."""
    t_end = time.monotonic() + timeout_s
    last = dict(recorder.counts)
    t_change = time.monotonic()
    while context.ok() and time.monotonic() < t_end and time.monotonic() - t_change < quiet_s:
        executor.spin_once(timeout_sec=0.01)
        now = recorder.counts
        if now != last:
            last, t_change = dict(now), time.monotonic()


# --------------------------------------------------------------------------- one process per node
def _executable(pkg: str, exe: str) -> list[str]:
    """The installed console script: ``<prefix>/lib/<pkg>/<exe>``, where ``ros2 run pkg exe``
    looks (ament_python's setup.cfg installs it there), else on the venv's bin/."""
    for candidate in (Path(sys.prefix) / "lib" / pkg / exe, Path(sys.executable).parent / exe):
        if candidate.exists():
            return [str(candidate)]
    raise PipelineError(f"executable {exe!r} of package {pkg!r} is not installed under {sys.prefix}")


def run_processes(opts: RunOptions, *, stop_after_s: float | None = None) -> dict[str, int]:
    """One OS process per node; this process watches /v2x/track and stops the graph."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from v2x_msgs_py import qos

    from ..recording import iter_raw

    n_expected = expected_exchanges(opts)
    overrides = opts.overrides()
    procs: dict[str, subprocess.Popen[bytes]] = {}
    env = dict(os.environ)
    context = Context()
    rclpy.init(context=context)
    watcher = Node("pipeline_watch", context=context)
    seen = {"track": 0, "truth": 0, topics.RSU_PATHS: 0, topics.CRU_PATHS: 0, "tracker_reports": 0, "diagnostics": 0}
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import PointCloud2

    def on_paths(topic: str) -> Callable[[Any], None]:
        def callback(_msg: Any) -> None:
            seen[topic] += 1

        return callback

    # The watcher only counts: raw subscriptions, nothing deserialized in this process.
    for topic in (topics.RSU_PATHS, topics.CRU_PATHS):
        watcher.create_subscription(PointCloud2, topic, on_paths(topic), qos.DATA, raw=True)

    watcher.create_subscription(
        Odometry, topics.TRACK, lambda _m: seen.__setitem__("track", seen["track"] + 1), qos.DATA, raw=True
    )
    recorded: dict[str, int] = {}  # the recorder's received counts, from its /diagnostics

    def on_diagnostics(msg: Any) -> None:
        seen["tracker_reports"] += _tracker_exchange_reports(msg)
        if not any(st.hardware_id == "recorder" for st in msg.status):
            seen["diagnostics"] += 1  # the nodes' reports; the recorder must have them all before it stops
        _recorder_received(msg, recorded)

    watcher.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diagnostics, qos.DATA)
    watcher.create_subscription(
        Odometry, topics.TRUTH, lambda _m: seen.__setitem__("truth", seen["truth"] + 1), qos.DATA, raw=True
    )
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(watcher)
    interrupted = False
    try:
        for name in ("recorder", "tracker", "estimator_ul", "estimator_dl", "channel_sim"):
            if name == "channel_sim":
                # Data flows only once every consumer is matched (the simulator does not wait).
                _wait_for_subscribers(executor, watcher, subscribers_before_start(watcher=True), 30.0, procs)
            pkg, exe, remaps = GRAPH[name]
            cmd = [*_executable(pkg, exe), "--ros-args", "-r", f"__node:={name}"]
            for r in remaps:
                cmd += ["-r", r]
            if opts.params_file is not None:
                cmd += ["--params-file", str(opts.params_file)]
            for k, v in overrides.get(name, {}).items():
                cmd += ["-p", f"{k}:={_param_text(v)}"]
            procs[name] = subprocess.Popen(cmd, env=env, preexec_fn=_sigint_default)
        t_start = time.monotonic()
        t_last_change = time.monotonic()
        last: tuple[int, ...] = ()
        while True:
            executor.spin_once(timeout_sec=0.05)
            if min(max(seen["track"], seen["tracker_reports"]), seen[topics.RSU_PATHS], seen[topics.CRU_PATHS]) >= (
                n_expected
            ):
                break
            now = tuple(seen.values())
            if now != last:
                last, t_last_change = now, time.monotonic()
            # channel_sim_node exits by itself (code 0) at the end of a non-looping pass.
            dead = [
                n for n, p in procs.items() if p.poll() is not None and not (n == "channel_sim" and p.returncode == 0)
            ]
            if dead:
                raise PipelineError(
                    f"node {', '.join(f'{n} {_exit_text(procs[n].returncode)}' for n in dead)} after "
                    f"{seen['truth']} of {n_expected} exchanges; the bag is finished, the run is incomplete"
                )
            if seen["truth"] and time.monotonic() - t_last_change > opts.drain_timeout_s:
                print(
                    f"v2x-pipeline: {seen['track']} of {n_expected} tracks after {opts.drain_timeout_s:.0f} s "
                    "without progress; stopping",
                    file=sys.stderr,
                )
                break
            if not seen["truth"] and time.monotonic() - t_start > 60.0:
                raise PipelineError("no exchange for 60 s after the simulator started: the graph is stalled")
            if stop_after_s is not None and time.monotonic() - t_start > stop_after_s:
                raise KeyboardInterrupt
        published = {
            topics.TRACK: seen["track"],
            topics.TRUTH: seen["truth"],
            topics.RSU_PATHS: seen[topics.RSU_PATHS],
            topics.CRU_PATHS: seen[topics.CRU_PATHS],
            topics.DIAGNOSTICS: seen["diagnostics"],
        }
        _wait_for_recorder(executor, recorded, published, opts.drain_timeout_s, procs.get("recorder"))
    except KeyboardInterrupt:
        interrupted = opts.interrupted = True
        print("v2x-pipeline: interrupted, finishing the bag", file=sys.stderr)
    finally:
        # The recorder first, with SIGINT, so that it finishes the bag; then everyone else.
        order = ["channel_sim", "estimator_ul", "estimator_dl", "tracker"]
        time.sleep(0.0 if interrupted else 0.3)
        _stop(procs.get("recorder"), "recorder")
        for name in order:
            _stop(procs.get(name), name)
        executor.remove_node(watcher)
        watcher.destroy_node()
        executor.shutdown()
        if context.ok():
            rclpy.shutdown(context=context)
    counts: dict[str, int] = {}
    for topic, _stamp, _raw in iter_raw(opts.bag_path):
        counts[topic] = counts.get(topic, 0) + 1
    return counts


def _exit_text(code: int | None) -> str:
    """'died (SIGKILL)' / 'exited with code 2'."""
    if code is not None and code < 0:
        try:
            return f"died ({signal.Signals(-code).name})"
        except ValueError:
            return f"died (signal {-code})"
    return f"exited with code {code}"


# --------------------------------------------------------------------------- verdict
@dataclass
class RunVerdict:
    """What the recorded bag says about a run: exchanges published and processed, inputs
    rejected (the /diagnostics reports carrying ``rejected``, per node)."""

    expected: int
    published: int = 0
    paths: dict[str, int] = field(default_factory=dict)
    tracker_reports: int = 0
    rejected: dict[str, list[str]] = field(default_factory=dict)

    @property
    def processed(self) -> int:
        return min([self.tracker_reports, *self.paths.values()])

    @property
    def lost(self) -> int:
        return max(0, self.expected - self.processed)

    def problems(self) -> list[str]:
        out = []
        if self.lost:
            detail = ", ".join(f"{t} {n}" for t, n in sorted(self.paths.items()))
            out.append(
                f"{self.lost} of {self.expected} exchanges lost (simulator published {self.published}, "
                f"tracker processed {self.tracker_reports}; {detail})"
            )
        n_rej = sum(len(v) for v in self.rejected.values())
        if n_rej:
            first = "; ".join(f"{node}: {msgs[0]}" for node, msgs in sorted(self.rejected.items()))
            per_node = ", ".join(f"{node} {len(msgs)}" for node, msgs in sorted(self.rejected.items()))
            out.append(f"{n_rej} inputs rejected ({per_node}; first: {first})")
        return out


def run_verdict(bag: Path, expected: int) -> RunVerdict:
    """Count, in the bag, the exchanges the chain processed and the inputs its nodes rejected."""
    from v2x_msgs_py.conversions import diagnostics_from_ros
    from v2x_msgs_py.types import REJECTED_KEY

    from ..recording import iter_decoded

    v = RunVerdict(expected, paths={topics.RSU_PATHS: 0, topics.CRU_PATHS: 0})
    wanted = [topics.TRUTH, topics.RSU_PATHS, topics.CRU_PATHS, topics.DIAGNOSTICS]
    for topic, _t, msg in iter_decoded(bag, [t for t in wanted if t in _bag_topics(bag)]):
        if topic == topics.TRUTH:
            v.published += 1
        elif topic in v.paths:
            v.paths[topic] += 1
        else:
            for report in diagnostics_from_ros(msg)[1]:
                kind = report.value(REJECTED_KEY)
                if kind is not None:
                    node = report.name.split(":")[0]
                    v.rejected.setdefault(node, []).append(report.message)
                elif report.name == TRACKER_STATUS[0] and report.value(TRACKER_STATUS[1]) is not None:
                    v.tracker_reports += 1
    return v


def _bag_topics(bag: Path) -> set[str]:
    from ..recording import open_reader

    reader = open_reader(bag)
    try:
        return {c.topic for c in reader.connections}
    finally:
        reader.close()


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # always with a decimal point (a float parameter refuses 20)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_param_text(v) for v in value) + "]"
    return str(value)


def subscribers_before_start(*, watcher: bool) -> dict[str, int]:
    """Subscriptions that must be matched before the simulator starts (topic -> count):
    estimator + recorder on each CSI, tracker + recorder on the paths, the recorder on the
    truth and the track; plus the harness's watcher (``--processes``) on paths, truth, track."""
    extra = 1 if watcher else 0
    return {
        topics.RSU_CSI: 2,
        topics.CRU_CSI: 2,
        topics.RSU_PATHS: 2 + extra,
        topics.CRU_PATHS: 2 + extra,
        topics.TRUTH: 1 + extra,
        topics.TRACK: 1 + extra,
    }


def _wait_for_subscribers(
    executor: Any, node: Any, wanted: dict[str, int], timeout_s: float, procs: dict[str, Any]
) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        missing = {t: n for t, n in wanted.items() if node.count_subscribers(t) < n}
        if not missing:
            return
        dead = [n for n, p in procs.items() if p.poll() is not None]
        if dead:
            codes = ", ".join(f"{n} {_exit_text(procs[n].returncode)}" for n in dead)
            raise StartError(f"node {codes} during start-up (its own message is above)")
        executor.spin_once(timeout_sec=0.05)
    raise PipelineError(f"subscriptions not matched within {timeout_s:.0f} s: {missing}")


def _sigint_default() -> None:
    """SIGINT back to its default in a node process (it is started with SIGINT ignored when
    v2x-pipeline itself runs as a background job), so that :func:`_stop` reaches it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for_recorder(
    executor: Any, got: dict[str, int], wanted: dict[str, int], timeout_s: float, proc: subprocess.Popen[bytes] | None
) -> None:
    """``--processes``: before the recorder is stopped, wait until its /diagnostics report
    (every ``diagnostics_period_s``, ``received:<topic>``; ``got`` is filled by the watcher's
    diagnostics subscription) counts what the watcher saw. On a loaded machine the recorder lags
    behind the chain, and SIGINT would cut the end of the bag off (a run on a loaded machine
    kept 74 of 101 tracks)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and (proc is None or proc.poll() is None):
        if proc is None or (got and all(got.get(t, 0) >= n for t, n in wanted.items())):
            return
        executor.spin_once(timeout_sec=0.05)
    if proc is not None and proc.poll() is None:
        behind = {t: f"{got.get(t, 0)}/{n}" for t, n in wanted.items() if got.get(t, 0) < n}
        print(f"v2x-pipeline: recorder behind after {timeout_s:.0f} s ({behind}); stopping it", file=sys.stderr)


def _stop(proc: subprocess.Popen[bytes] | None, name: str, timeout_s: float = 10.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        print(f"v2x-pipeline: {name} ignored SIGINT for {timeout_s:.0f} s; terminating it", file=sys.stderr)
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# --------------------------------------------------------------------------- command line
def default_bag_path(name: str | None) -> Path:
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("bags") / (name or f"run_{stamp}")


def main(argv: list[str] | None = None) -> int:
    """Exit code 0: every exchange processed and no input rejected (or interrupted by the user);
    1: exchanges lost or inputs rejected, or a node died (named); 2: a usage or configuration
    error (one line)."""
    parser = ArgumentParser(prog="v2x-pipeline", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--params", type=Path, default=None, help=f"ROS parameter file (default {DEFAULT_PARAMS} when it exists)"
    )
    parser.add_argument("--bag", default=None, help="bag name under bags/ (default: UTC timestamp)")
    parser.add_argument(
        "--rate-factor",
        type=float,
        default=1.0,
        help="simulated time runs this many times faster than real time (1 = 10 Hz)",
    )
    parser.add_argument("--processes", action="store_true", help="one process per node over DDS (loopback)")
    parser.add_argument("--seed", type=int, default=None, help="simulator seed (overrides the parameter file)")
    parser.add_argument("--max-exchanges", type=int, default=0, help="stop after N exchanges (0 = whole pass)")
    parser.add_argument(
        "--study-prior", action="store_true", help="tracker prior as v2x-study draws it for this seed (batch == graph)"
    )
    parser.add_argument("--no-score", action="store_true", help="do not score the bag at the end")
    parser.add_argument("--force", action="store_true", help="overwrite an existing bag of that name")
    args = parser.parse_args(argv)
    # Ctrl-C / SIGINT finishes the bag even when the harness was started as a background job
    # (which inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    quiet_interrupts_in_finalizers()
    params = args.params if args.params is not None else (DEFAULT_PARAMS if DEFAULT_PARAMS.exists() else None)
    bag = default_bag_path(args.bag)
    if not (math.isfinite(args.rate_factor) and args.rate_factor > 0):
        return _usage(f"--rate-factor={args.rate_factor} must be a positive number")
    if args.max_exchanges < 0:
        return _usage(f"--max-exchanges={args.max_exchanges} must be >= 0")
    try:
        paramfile.load(params)  # the whole file, against every node's schema
        if args.seed is not None:
            paramfile.check_setting("channel_sim.seed", args.seed, source="--seed")
        n_expected = expected_exchanges(RunOptions(params, bag, args.rate_factor, max_exchanges=args.max_exchanges))
    except (SettingError, V2xError, OSError) as exc:
        return _usage(str(exc))
    if bag.exists():
        if not args.force:
            return _usage(f"{bag} exists; choose another --bag or pass --force")
        import shutil

        shutil.rmtree(bag)
    bag.parent.mkdir(parents=True, exist_ok=True)
    opts = RunOptions(params, bag, args.rate_factor, args.seed, args.max_exchanges, args.study_prior, args.processes)
    if args.study_prior:
        opts.extra["tracker"] = study_prior_params(opts)
    mode = "one process per node" if args.processes else "one process, one executor"
    print(f"v2x-pipeline: {n_expected} exchanges, {mode}, rate factor {args.rate_factor:g}, params {params}, bag {bag}")
    try:
        counts = run_processes(opts) if args.processes else run_in_process(opts)
    except StartError as exc:
        return _usage(str(exc))
    except PipelineError as exc:
        print(f"v2x-pipeline: FAILED: {exc}", file=sys.stderr)
        return 1
    print("v2x-pipeline: bag written: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())))
    verdict = run_verdict(bag, n_expected)
    code = 0
    if not args.no_score:
        from ..evaluation import score_main

        code = score_main([str(bag), "--force"])
    if opts.interrupted:
        print(f"v2x-pipeline: interrupted after {verdict.published} of {n_expected} exchanges", file=sys.stderr)
        return code
    problems = verdict.problems()
    for line in problems:
        print(f"v2x-pipeline: FAILED: {line}", file=sys.stderr)
    if problems:
        return 1
    print(f"v2x-pipeline: all {n_expected} exchanges processed, no input rejected")
    return code


def _usage(message: str) -> int:
    print(f"v2x-pipeline: error: {' '.join(message.split())}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
