"""Benchmark: ray tracing the default scene at one receiver position (issue 3: well under 1 ms).

Times trace(scene, rsu, rx, max_order=2) over the 101 lane positions (and max_order 1 and 3),
one BLAS thread, best of several repeats; writes bench/results/raytrace.json and prints a table.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from machine_speed import reference_ms  # bench/ is on sys.path when run as a script
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import default_scene
from v2x_channel_sim.core.simulate import RunSimulator

RESULTS = Path(__file__).resolve().parent / "results" / "raytrace.json"


def _time_per_position(max_order: int, repeats: int = 7) -> dict[str, float]:
    scene = default_scene()
    tx = scene.rsu_position
    positions = scene.build_trajectory().positions_m
    trace(scene, tx, positions[0], max_order=max_order)  # warm the per-scene caches
    per_pass = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for p in positions:
            trace(scene, tx, p, max_order=max_order)
        per_pass.append((time.perf_counter() - t0) / len(positions))
    n_paths = [len(trace(scene, tx, p, max_order=max_order)) for p in positions]
    return {
        "max_order": max_order,
        "positions": len(positions),
        "best_ms_per_position": min(per_pass) * 1e3,
        "median_ms_per_position": statistics.median(per_pass) * 1e3,
        "mean_paths_per_position": float(np.mean(n_paths)),
    }


def _time_exchange(repeats: int = 5) -> float:
    sim = RunSimulator(default_scene(), seed=0)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(sim.n_exchanges):
            sim.exchange(k)
        best = min(best, (time.perf_counter() - t0) / sim.n_exchanges)
    return best * 1e3


def main() -> None:
    ref_start = reference_ms()
    rows = [_time_per_position(m) for m in (1, 2, 3)]
    exchange_ms = _time_exchange()
    out = {
        "benchmark": "raytrace",
        "scene": "intersection (default)",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "trace": rows,
        "exchange_ms_per_exchange": exchange_ms,
        # bench/machine_speed.py: this VM's speed varies 2-3x; compare runs with it
        "reference_workload_ms": {"start": ref_start, "end": reference_ms()},
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{'max_order':>9} {'best ms/pos':>12} {'median ms/pos':>14} {'paths/pos':>10}")
    for r in rows:
        print(
            f"{r['max_order']:>9} {r['best_ms_per_position']:>12.3f} {r['median_ms_per_position']:>14.3f} "
            f"{r['mean_paths_per_position']:>10.2f}"
        )
    print(f"RunSimulator.exchange (both links, noise, traced geometry): {exchange_ms:.3f} ms per exchange")
    ref = out["reference_workload_ms"]
    print(f"reference workload {ref['start']:.3f} -> {ref['end']:.3f} ms")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
