"""CPU cost of the joint DL's range test per DL exchange (docs/estimator.md, "The range test").

``python bench/range_test.py`` simulates the ray-traced default lane (seeds 1-3, 101 exchanges
each), estimates both links as estimator_node does (``SequentialEstimator``, the parameter file's
estimator settings, the DL alone), then times ``v2x_estimator.core.range_test.range_test`` on each
exchange's (UL paths, DL-alone paths): CPU time (``thread_time``), one BLAS thread, the per-call
minimum of 3 repeats (the test is deterministic). Writes bench/results/range_test.json with the
median / mean / p90 / max [ms], the share of exchanges where the test keeps the joint fit, and
the reference workload (bench/machine_speed.py) before and after.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import time
from pathlib import Path

import numpy as np
from machine_speed import reference_ms  # bench/ is on sys.path
from v2x_bringup.study.core.study import estimate_run, estimator_params
from v2x_bringup.study.study import load_params
from v2x_channel_sim.core.scene import default_scene
from v2x_estimator.core.glrt import GroundModel
from v2x_estimator.core.range_test import range_test
from v2x_msgs_py.core.geometry import rotation_matrix

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results" / "range_test.json"
SEEDS = (1, 2, 3)
REPEATS = 3


def main() -> None:
    scene = default_scene()
    cfg = scene.system
    params = load_params(ROOT / "config" / "intersection.yaml")
    est = estimator_params(scene, {**params.get("estimator", {}), "joint_dl": False})
    ground = GroundModel(rotation_matrix(*cfg.rsu_rpy_rad), est.rsu_height_m, est.cru_height_m)
    ref_before = reference_ms()
    times_ms, keep = [], []
    for seed in SEEDS:
        run = estimate_run(scene, seed, est)
        for ul, dl in zip(run.ul, run.dl, strict=True):
            best = np.inf
            for _ in range(REPEATS):
                t0 = time.thread_time()
                test = range_test(ul, dl, cfg, cfg.noise_variance_w, ground)
                best = min(best, time.thread_time() - t0)
            times_ms.append(1e3 * best)
            keep.append(bool(test is not None and test.keep_joint))
    ref_after = reference_ms()
    t = np.asarray(times_ms)
    result = {
        "what": "range_test CPU per DL exchange, ray-traced default lane, seeds 1-3, min of 3 repeats",
        "exchanges": int(t.size),
        "median_ms": float(np.median(t)),
        "mean_ms": float(np.mean(t)),
        "p90_ms": float(np.percentile(t, 90)),
        "max_ms": float(np.max(t)),
        "joint_kept_share": float(np.mean(keep)),
        "reference_ms": [ref_before, ref_after],
    }
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
