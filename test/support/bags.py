"""Shared helpers of the bag tests (no tests here): contract messages, bounded spinning, /dev/shm hygiene."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from v2x_msgs_py.types import (
    ChannelObservation,
    DiagnosticLevel,
    DiagnosticReport,
    GroundTruth,
    Link,
    PathSet,
    PositionFix,
    SceneMarkers,
    TrackEstimate,
)

from v2x_msgs_py import conversions


def unique_namespace(prefix: str = "bagtest") -> str:
    """A namespace no other process on the machine uses: the helpers' tests share DDS domains
    1..100 at random, so a test that counts messages must not see another test's topics."""
    import secrets

    return f"/{prefix}_{os.getpid()}_{secrets.token_hex(4)}"


def contract_messages(k: int, rng: np.random.Generator) -> dict[str, Any]:
    """One message of every non-latched topic of the contract (docs/conventions.md, "ROS 2
    contract") for exchange ``k``."""
    from rosgraph_msgs.msg import Clock

    stamp = 1_000_000_000 + k * 100_000_000
    ul = rng.normal(size=(2, 4, 288)) + 1j * rng.normal(size=(2, 4, 288))
    dl = rng.normal(size=(1, 1, 288)) + 1j * rng.normal(size=(1, 1, 288))
    paths = PathSet(Link.UL, stamp, rng.random(3) * 1e-7, rng.random(3), rng.random(3), rng.normal(size=3) + 0j)
    cru_paths = PathSet(Link.DL, stamp, rng.random(2) * 1e-7, np.zeros(2), np.zeros(2), rng.normal(size=2) + 1j)
    pos = np.array([1.6, -70.0 + 1.4 * k, 1.5])
    truth = GroundTruth(stamp, pos, np.array([0.0, 14.0, 0.0]), k)
    fix = PositionFix(stamp, pos + np.array([0.1, -0.2, 0.0]), np.array([[0.04, 0.01], [0.01, 0.09]]))
    track = TrackEstimate(stamp, np.array([pos[0], pos[1], 0.0, 14.0]), np.diag([0.02, 0.03, 0.1, 0.1]), 1.5)
    diag = [DiagnosticReport("test: pub", DiagnosticLevel.OK, f"exchange {k}", (("k", str(k)),))]
    return {
        "/v2x/rsu/csi": conversions.observation_to_ros(ChannelObservation(Link.UL, stamp, ul)),
        "/v2x/cru/csi": conversions.observation_to_ros(ChannelObservation(Link.DL, stamp, dl)),
        "/v2x/truth": conversions.truth_to_ros(truth),
        "/v2x/rsu/paths": conversions.paths_to_ros(paths),
        "/v2x/cru/paths": conversions.paths_to_ros(cru_paths),
        "/v2x/fix": conversions.fix_to_ros(fix),
        "/v2x/track": conversions.track_to_ros(track),
        "/diagnostics": conversions.diagnostics_to_ros(stamp, diag),
        "/clock": Clock(clock=conversions.stamp_to_ros(stamp)),
    }


def scene_message() -> Any:
    scene = SceneMarkers(
        np.array([[45.0, 45.0, 15.0], [-45.0, 45.0, 15.0], [45.0, -45.0, 15.0], [-45.0, -45.0, 15.0]]),
        np.full((4, 3), [50.0, 50.0, 30.0]),
        np.array([0.0, 0.0, 10.0]),
        np.array([[1.6, -70.0, 1.5], [1.6, 70.0, 1.5]]),
    )
    return conversions.scene_to_ros(scene)


def spin_until(executor: Any, done: Callable[[], bool], timeout_s: float = 10.0, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if done():
            return True
        executor.spin_once(timeout_sec=step_s)
    return done()


def teardown(executor: Any, *nodes: Any) -> None:
    """Remove and destroy the nodes, then shut the executor down (test clean-up)."""
    for node in nodes:
        executor.remove_node(node)
    for node in nodes:
        node.destroy_node()
    executor.shutdown()


def shm_mapped_by(pid: int) -> set[str]:
    """The Fast DDS /dev/shm files process ``pid`` maps or holds open."""
    return {p for p in _held_by(str(pid)) if "fastrtps" in p}


def _held_by(pid: str) -> set[str]:
    held: set[str] = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("/dev/shm/"):
                held.add(target)
        with open(f"/proc/{pid}/maps", encoding="utf-8", errors="replace") as maps:
            for line in maps:
                if "/dev/shm/" in line:
                    held.add(line[line.index("/dev/shm/") :].strip().removesuffix(" (deleted)"))
    except OSError:
        pass
    return held


def _held_by_others() -> set[str]:
    """Every /dev/shm path some live process other than this one maps or holds open."""
    me = str(os.getpid())
    held: set[str] = set()
    for pid in os.listdir("/proc"):
        if pid.isdigit() and pid != me:
            held |= _held_by(pid)
    return held


def shm_snapshot() -> set[str]:
    return {str(p) for p in Path("/dev/shm").glob("*fastrtps*")}


def cleanup_shm(before: set[str], dead_owner_files: set[str]) -> list[str]:
    """Remove the Fast DDS /dev/shm files of a killed process: those it mapped
    (``dead_owner_files``, read from its /proc maps before the kill), with their lock and
    semaphore companions, that appeared since ``before`` and no other live process holds.
    Call it after this process's own context is shut down."""
    bases = {Path(p).name for p in dead_owner_files}
    new = shm_snapshot() - before
    candidates = {p for p in new if any(b in Path(p).name for b in bases)}
    if not candidates:
        return []
    held = _held_by_others()
    removed = []
    for path in sorted(candidates - held):
        try:
            os.unlink(path)
            removed.append(path)
        except OSError:
            pass
    return removed


def finite(x: float) -> bool:
    return math.isfinite(x)
