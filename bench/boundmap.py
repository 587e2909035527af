"""Speed of ``v2x-map``: the 140 m x 140 m intersection at 1 m resolution (141 x 141 points)
on a 2-worker LocalCluster (the target: <= 60 s on 2 cores), and the CPU time per point in
this process, with the reference workload (bench/machine_speed.py) before and after.

    python bench/boundmap.py            # writes bench/results/boundmap.json
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine_speed import reference_ms  # noqa: E402


def main() -> int:
    from v2x_bringup.study.cluster import open_engine
    from v2x_bringup.study.core import boundmap as bm
    from v2x_bringup.study.maps import compute_map
    from v2x_channel_sim.core.scene import default_scene

    scene = default_scene()
    grid = bm.map_grid(scene, resolution_m=1.0)
    ref_before = reference_ms()
    # CPU per point in this process (the grid's bounds; one row through the middle, one at the edge)
    rows = [grid.shape[0] // 2, grid.shape[0] - 1]
    t0 = time.process_time()
    for j in rows:
        bm.map_chunk(scene, grid.row(j), bm.GRID_BOUNDS)
    cpu_per_point_ms = 1e3 * (time.process_time() - t0) / (len(rows) * grid.shape[1])
    t0 = time.monotonic()
    with open_engine(workers=2, dashboard_address="127.0.0.1:0") as engine:
        t_ready = time.monotonic()
        m, _ = compute_map(engine, scene, grid)
        t_done = time.monotonic()
    ref_after = reference_ms()
    result = {
        "what": "v2x-map of the default intersection, 141 x 141 points at 1 m, LocalCluster 2 workers",
        "points": int(m["inside"].size),
        "outdoor_points": int(np.sum(~m["inside"])),
        "wall_s_total": round(t_done - t0, 2),
        "wall_s_cluster_start": round(t_ready - t0, 2),
        "wall_s_map": round(t_done - t_ready, 2),
        "cpu_ms_per_point_serial": round(cpu_per_point_ms, 3),
        "bounds": [str(b) for b in m["bounds"]],
        "reference_ms_before": round(ref_before, 4),
        "reference_ms_after": round(ref_after, 4),
        "machine": platform.machine(),
        "cores": os.cpu_count(),
    }
    print(json.dumps(result, indent=2))
    out = Path(__file__).resolve().parent / "results" / "boundmap.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
