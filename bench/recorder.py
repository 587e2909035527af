"""Recorder throughput at 10x the nominal topic rates, a back-to-back CSI burst, and what a
SIGKILL loses.

Throughput: a recorder_node subprocess records while this process publishes pre-serialized
contract messages: every exchange topic at 10x 10 Hz = 100 Hz (the UL CSI Image is 2x4x288
complex128, 36.9 kB), /clock at 10x 100 Hz, /diagnostics at 10x 4 nodes x 10 Hz. Then a burst of
CSI images published as fast as Python can. Counts published vs. found in the finished bag give
the drops; the bag size over the recording time the sustained write rate.

Crash loss (docs/reliability.md, issue 13 part 4): ``--kills`` times, a fresh recorder records
the graph's traffic at the nominal 10 Hz (per exchange /clock, both CSI, the truth, both path
sets, fix, track and four /diagnostics reports: 12 messages) and is killed with SIGKILL at a
uniformly random moment 1-3 s into the run; ``v2x-bag repair`` rebuilds the bag, and the
messages published before the kill but missing from it are the loss of that kill. Measured with
the default flush period and with the previous default (1 s) beside it.

Writes bench/results/recorder.json and prints tables.
Usage: python bench/recorder.py [--seconds S] [--kills N]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bag_helpers", ROOT / "test" / "support" / "bags.py")
assert _spec and _spec.loader
bag_helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bag_helpers)

EXCHANGE_HZ = 10.0 * 10  # 10x the 10 Hz exchange rate
CLOCK_PER_TICK = 10  # /clock at 10x 100 Hz
DIAG_PER_TICK = 4  # four nodes report per exchange


def run(seconds: float, burst: int, flush_period_s: float | None = None) -> dict[str, Any]:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import Reader
    from v2x_bringup.recording import message_class

    from v2x_msgs_py import qos, topics

    with TemporaryDirectory() as tmp:
        bag = Path(tmp) / "bench"
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "v2x_bringup.recording.recorder",
                "--ros-args",
                "-p",
                f"bag_path:={bag}",
                "-p",
                "diagnostics_period_s:=0.2",
                *(["-p", f"flush_period_s:={flush_period_s!r}"] if flush_period_s is not None else []),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        rclpy.init()
        node = Node("recorder_bench")
        pubs = {
            t: node.create_publisher(message_class(mt), t, qos.profile_for(t)) for t, mt in topics.TOPIC_TYPES.items()
        }
        received: dict[str, int] = {}
        gaps: dict[str, int] = {}

        def on_diag(msg: Any) -> None:
            for st in msg.status:
                if st.hardware_id == "recorder":
                    for kv in st.values:
                        if kv.key.startswith("received:"):
                            received[kv.key.removeprefix("received:")] = int(kv.value)
                        elif kv.key.startswith("sequence_gaps:"):
                            gaps[kv.key.removeprefix("sequence_gaps:")] = int(kv.value)

        node.create_subscription(
            message_class(topics.TOPIC_TYPES[topics.DIAGNOSTICS]), "/diagnostics", on_diag, qos.DATA
        )
        ex = SingleThreadedExecutor()
        ex.add_node(node)

        def drained(want: dict[str, int]) -> dict[str, int]:
            """Spin until the recorder reports what was sent (or 5 s pass); the shortfall."""
            bag_helpers.spin_until(
                ex, lambda: all(received.get(t, 0) >= n for t, n in want.items() if t != topics.DIAGNOSTICS), 5.0
            )
            return {t: n - received.get(t, 0) for t, n in want.items() if t != topics.DIAGNOSTICS}

        sent: dict[str, int] = dict.fromkeys(pubs, 0)
        nbytes = 0
        try:
            if not bag_helpers.spin_until(
                ex, lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), 30.0
            ):
                raise RuntimeError("recorder did not subscribe within 30 s")
            rng = np.random.default_rng(0)
            pool = [
                {t: serialize_message(m) for t, m in bag_helpers.contract_messages(k, rng).items()} for k in range(20)
            ]
            period = 1.0 / EXCHANGE_HZ
            n_ticks = round(seconds * EXCHANGE_HZ)
            late = 0
            t_start = time.monotonic()
            for i in range(n_ticks):
                msgs = pool[i % len(pool)]
                for t, raw in msgs.items():
                    reps = CLOCK_PER_TICK if t == topics.CLOCK else DIAG_PER_TICK if t == topics.DIAGNOSTICS else 1
                    for _ in range(reps):
                        pubs[t].publish(raw)
                        sent[t] += 1
                        nbytes += len(raw)
                ex.spin_once(timeout_sec=0.0)
                wait = t_start + (i + 1) * period - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                else:
                    late += 1
            t_rate = time.monotonic() - t_start
            sustained_drops = drained(dict(sent))
            csi = pool[0][topics.RSU_CSI]
            t_b = time.monotonic()
            for _ in range(burst):
                pubs[topics.RSU_CSI].publish(csi)
            t_burst = time.monotonic() - t_b
            sent[topics.RSU_CSI] += burst
            nbytes += burst * len(csi)
            burst_drops = drained(dict(sent))
        finally:
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
            ex.remove_node(node)
            node.destroy_node()
            rclpy.shutdown()
        if proc.returncode != 0:
            raise RuntimeError(f"recorder exited with {proc.returncode}: {err.decode()[-2000:]}")
        with Reader(bag) as reader:
            got = {c.topic: c.msgcount for c in reader.connections}
        (mcap,) = bag.glob("*.mcap")
        bag_bytes = mcap.stat().st_size
    drops = {t: sent[t] - got.get(t, 0) for t in sent if t != "/diagnostics"}
    total_msgs = sum(sent.values())
    return {
        "seconds_at_10x": round(t_rate, 3),
        "late_ticks": late,
        "messages_published": total_msgs,
        "messages_recorded": sum(got.values()),
        "drops_per_topic": drops,
        "total_drops": int(sum(drops.values())),
        "sustained_10x_drops": int(sum(sustained_drops.values())),
        "burst_drops": int(sum(burst_drops.values()) - sum(sustained_drops.values())),
        "note": "/diagnostics counts include the recorder's own reports; sustained/burst drops exclude that topic. "
        "Burst drops are KEEP_LAST history overflow (the contract's depth 200) at the publisher: "
        "1000 images in a few ms outrun any subscriber.",
        "payload_bytes_published": nbytes,
        "bag_bytes": bag_bytes,
        "sustained_rate_msgs_per_s": round((total_msgs - burst) / t_rate, 1),
        "sustained_write_rate_MB_per_s": round((bag_bytes / 1e6) / (t_rate + t_burst), 2),
        "recorder_sequence_gaps": gaps,
        "burst_csi_images": burst,
        "burst_publish_rate_hz": round(burst / t_burst, 1),
        "recorder_stdout_tail": out.decode().strip().splitlines()[-3:],
    }


AB_KEYS = ("late_ticks", "sustained_10x_drops", "burst_drops", "sustained_write_rate_MB_per_s", "drops_per_topic")
#: The graph's messages of one exchange, in the order the nodes publish them (12 messages).
EXCHANGE_TOPICS = ("/clock", "/v2x/cru/csi", "/v2x/rsu/csi", "/v2x/truth", "/diagnostics", "/v2x/cru/paths",
                   "/diagnostics", "/v2x/rsu/paths", "/diagnostics", "/v2x/fix", "/v2x/track", "/diagnostics")


def _kill_once(tmp: Path, flush_period_s: float, kill_after_s: float, rng: np.random.Generator) -> dict[str, Any]:
    """One recorder, the nominal traffic, a SIGKILL after ``kill_after_s``; the loss."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    from v2x_bringup.recording import message_class
    from v2x_bringup.recording.bagtool import iter_decoded, repair

    from v2x_msgs_py import qos, topics

    bag = tmp / "kill"
    cmd = [sys.executable, "-m", "v2x_bringup.recording.recorder", "--ros-args", "-p", f"bag_path:={bag}",
           "-p", f"flush_period_s:={flush_period_s!r}"]  # fmt: skip
    shm_before = bag_helpers.shm_snapshot()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rclpy.init()
    node = Node("recorder_kill_bench")
    pubs = {t: node.create_publisher(message_class(mt), t, qos.profile_for(t)) for t, mt in topics.TOPIC_TYPES.items()
            if t != topics.SCENE}  # fmt: skip
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    sent = 0
    owned: set[str] = set()
    try:
        if not bag_helpers.spin_until(ex, lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), 30.0):
            raise RuntimeError("recorder did not subscribe within 30 s")
        pool = [{t: serialize_message(m) for t, m in bag_helpers.contract_messages(k, rng).items()} for k in range(20)]
        owned = bag_helpers.shm_mapped_by(proc.pid)
        t0 = time.monotonic()
        t_kill = t0 + kill_after_s
        k = 0
        while True:
            t_next = t0 + k * 0.1
            while time.monotonic() < min(t_next, t_kill):
                ex.spin_once(timeout_sec=max(0.0, min(t_next, t_kill) - time.monotonic()))
            if time.monotonic() >= t_kill:
                break
            msgs = pool[k % len(pool)]
            for t in EXCHANGE_TOPICS:
                pubs[t].publish(msgs[t])
                sent += 1
            k += 1
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ex.remove_node(node)
        node.destroy_node()
        rclpy.shutdown()
        bag_helpers.cleanup_shm(shm_before, owned)
    report = repair(bag, backup=False)
    kept = sum(1 for topic, _t, msg in iter_decoded(bag) if topic != "/diagnostics"
               or all(st.hardware_id != "recorder" for st in msg.status))  # fmt: skip
    lost = sent - kept
    return {"kill_after_s": round(kill_after_s, 3), "published": sent, "kept": kept, "lost": lost,
            "lost_exchanges": round(lost / len(EXCHANGE_TOPICS), 3), "chunks": report["chunks"]}  # fmt: skip


def crash_loss(kills: int, flush_period_s: float, seed: int = 0) -> dict[str, Any]:
    """``kills`` SIGKILLs of a recorder at random moments: messages lost per kill."""
    rng = np.random.default_rng([seed, int(flush_period_s * 1000)])
    runs = []
    with TemporaryDirectory() as tmp:
        for _ in range(kills):
            d = Path(tmp) / f"k{len(runs)}"
            d.mkdir()
            runs.append(_kill_once(d, flush_period_s, float(rng.uniform(1.0, 3.0)), rng))
    lost = [r["lost"] for r in runs]
    return {
        "flush_period_s": flush_period_s,
        "kills": kills,
        "messages_per_exchange": len(EXCHANGE_TOPICS),
        "lost_per_kill_mean": round(float(np.mean(lost)), 2),
        "lost_per_kill_max": int(max(lost)),
        "lost_exchanges_per_kill_max": round(max(lost) / len(EXCHANGE_TOPICS), 3),
        "runs": runs,
    }


def main() -> None:
    from v2x_bringup.recording.core.settings import DEFAULT_FLUSH_PERIOD_S

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--burst", type=int, default=1000)
    parser.add_argument("--kills", type=int, default=20, help="SIGKILLs per flush period (0: skip)")
    args = parser.parse_args()
    from machine_speed import reference_ms  # bench/ is on sys.path

    ref_start = reference_ms()
    res = run(args.seconds, args.burst)
    # the flush period's cost on throughput: interleaved A/B, the default against the previous 1 s
    res["throughput_ab"] = [
        {k: v for k, v in run(args.seconds / 2, args.burst, f).items() if k in AB_KEYS} | {"flush_period_s": f}
        for f in (DEFAULT_FLUSH_PERIOD_S, 1.0, DEFAULT_FLUSH_PERIOD_S, 1.0)
    ]
    if args.kills:
        res["sigkill"] = [crash_loss(args.kills, DEFAULT_FLUSH_PERIOD_S), crash_loss(args.kills, 1.0)]
    # bench/machine_speed.py: this VM's speed varies 2-3x; compare runs with it
    res["reference_workload_ms"] = {"start": ref_start, "end": reference_ms()}
    out_dir = Path(__file__).resolve().parent / "results"
    out_dir.mkdir(exist_ok=True)
    (out_dir / "recorder.json").write_text(json.dumps(res, indent=2) + "\n")
    print(f"{'quantity':<36}{'value':>14}")
    for k in (
        "seconds_at_10x",
        "late_ticks",
        "messages_published",
        "messages_recorded",
        "sustained_10x_drops",
        "burst_drops",
        "sustained_rate_msgs_per_s",
        "sustained_write_rate_MB_per_s",
        "burst_csi_images",
        "burst_publish_rate_hz",
        "bag_bytes",
    ):
        print(f"{k:<36}{res[k]!s:>14}")
    print("recorder-reported sequence gaps:", res["recorder_sequence_gaps"])
    if res["total_drops"]:
        print("drops per topic:", {t: n for t, n in res["drops_per_topic"].items() if n})
    for c in res.get("sigkill", []):
        print(f"SIGKILL x{c['kills']} at random moments, flush period {c['flush_period_s']:g} s: messages lost per "
              f"kill mean {c['lost_per_kill_mean']}, max {c['lost_per_kill_max']} "
              f"(= {c['lost_exchanges_per_kill_max']} exchanges of {c['messages_per_exchange']} messages)")


if __name__ == "__main__":
    main()
