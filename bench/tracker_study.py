"""The shipped tracker on the paper's Monte Carlo study: accuracy, consistency, lock (issue 12).

``python bench/tracker_study.py`` runs ``v2x-study`` four times (100 runs each, 2 workers, the
parameter file config/intersection.yaml): seeds 1-100, seeds 101-200 (the check that nothing was
tuned on the first hundred), seeds 1-100 with ``mode: sa-cpd`` for both estimators (the
paper's estimator) and seeds 1-100 on another lane (the built-in scene with the lane at
x = 3.2 m instead of 1.6 m: the check that nothing was tuned on the lane's geometry), and writes
bench/results/tracker_study.json with, for the default row: RMSE, average NEES, the fraction of
lane positions within 1.5 x BM1 (gated, the same pairs with the oracle R; and earliest), the worst
run after exchange 10, the runs lost (> 5 m after exchange 10), and the
gated / un-gated LoS-range RMSE along the lane (median, p90, max, positions above 0.5 m, the
LoS identification rate). docs/tracker.md and docs/pipeline.md quote it.
``--from DIR1 DIR2 DIR3 DIR4``: read four finished study outputs instead of running them;
``--compare NAME DIR``: also record another finished study (e.g. another covariance mode) under
``compare``; ``--keep DIR``: write the four study outputs (report.md, figures) under DIR instead
of a temporary directory. Wall times are beside the reference workload (bench/machine_speed.py).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from machine_speed import reference_ms  # bench/ is on sys.path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results" / "tracker_study.json"
PARAMS = ROOT / "config" / "intersection.yaml"
SCENE = ROOT / "config" / "scenes" / "intersection.yaml"
#: The other lane's offset from the RSU across the lane [m] (the built-in lane is at 1.6 m).
OTHER_LANE_X_M = 3.2
#: (key, seed, sa-cpd mode, lane x [m] or None for the built-in scene)
CASES = (("seeds_1_100", 1, False, None), ("seeds_101_200", 101, False, None), ("sa_cpd_seeds_1_100", 1, True, None),
         ("lane_x3.2_seeds_1_100", 1, False, OTHER_LANE_X_M))
DEFAULT, BM1, UNGATED = "default", "bm1-nonstationary-mse/gated", "bm3-snapshot/earliest"


def sa_cpd_params(path: Path) -> Path:
    """config/intersection.yaml with ``mode: sa-cpd`` in both estimator sections."""
    text = re.sub(r"(?m)^    mode: ml\b.*$", "    mode: sa-cpd", PARAMS.read_text())
    if text.count("mode: sa-cpd") != 2:
        raise SystemExit("config/intersection.yaml: expected two estimator sections with mode: ml")
    path.write_text(text)
    return path


def lane_scene(path: Path, x_m: float) -> Path:
    """config/scenes/intersection.yaml with the lane pass at ``x_m`` (``trajectory: x_m``)."""
    text, n = re.subn(r"(?m)^(  x_m: )1\.6\b", rf"\g<1>{x_m:g}", SCENE.read_text())
    if n != 1:
        raise SystemExit(f"{SCENE}: expected one trajectory line '  x_m: 1.6'")
    path.write_text(text)
    return path


def los_range(method: dict[str, Any]) -> dict[str, float]:
    """LoS-range RMSE along the lane of one method [m]: median, p90, max over the positions."""
    a = np.asarray(method["range_rmse_along_lane_m"], dtype=np.float64)
    return {"median_m": float(np.nanmedian(a)), "p90_m": float(np.nanpercentile(a, 90)), "max_m": float(np.nanmax(a)),
            "positions_above_0_5_m": int(np.sum(a > 0.5)), "los_identified": float(method["los_identification_rate"])}


def extract(summary: dict[str, Any]) -> dict[str, Any]:
    m = summary["methods"]
    d = m[DEFAULT]
    nees = np.asarray(d["nees_along_lane"], dtype=np.float64)
    return {
        "default": {
            "rmse_m": d["summary"]["rmse_m"], "p68_m": d["summary"]["p68_m"], "p90_m": d["summary"]["p90_m"],
            "average_nees": d["average_nees"], "nees_first_30": float(np.nanmean(nees[:30])),
            "nees_after_30": float(np.nanmean(nees[30:])), "within_1_5_bm1_gated": summary["default_vs_bm1"]["gated"],
            "within_1_5_bm1_earliest": summary["default_vs_bm1"]["earliest"],
            "worst_run": d["worst_run"], "worst_after_exchange_10": d.get("worst_after_lock"),
            "runs_lost": d["runs_lost"], "fraction_without_update": d["fraction_without_update"],
            "rmse_over_pcrb": d["rmse_over_pcrb"],
        },
        "bm1_gated": {"rmse_m": m[BM1]["summary"]["rmse_m"], "average_nees": m[BM1]["average_nees"]},
        "los_range_gated_default": los_range(d),
        "los_range_ungated": los_range(m[UNGATED]),
        "los_range_gated_bm1": los_range(m[BM1]),
    }


def run_study(out: Path, seed: int, params: Path, scene: Path | None = None) -> float:
    t0 = time.perf_counter()
    extra = [] if scene is None else ["--scene", str(scene)]
    subprocess.run([sys.executable, "-m", "v2x_bringup.study.study", "--runs", "100", "--seed", str(seed),
                    "--workers", "2", "--params", str(params), "--out", str(out), *extra], check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--from", dest="dirs", nargs=len(CASES), type=Path, default=None,
                        help="finished study outputs (seeds 1-100, 101-200, sa-cpd 1-100, lane x = 3.2 m 1-100)")
    parser.add_argument("--compare", nargs=2, action="append", default=[], metavar=("NAME", "DIR"),
                        help="another finished study output to record under compare/NAME")
    parser.add_argument("--keep", type=Path, default=None, help="write the study outputs under this directory")
    args = parser.parse_args()
    result: dict[str, Any] = {"benchmark": "tracker_study", "params": "config/intersection.yaml", "runs": 100,
                              "reference_workload_ms": {"start": reference_ms()}}
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = str(args.keep) if args.keep is not None else tmp_dir
        Path(tmp).mkdir(parents=True, exist_ok=True)
        for i, (key, seed, sa_cpd, lane_x_m) in enumerate(CASES):
            if args.dirs is None:
                params = sa_cpd_params(Path(tmp) / "sa_cpd.yaml") if sa_cpd else PARAMS
                scene = None if lane_x_m is None else lane_scene(Path(tmp) / f"{key}.yaml", lane_x_m)
                out = Path(tmp) / key
                wall = run_study(out, seed, params, scene)
            else:
                out, wall = args.dirs[i], None  # not run here: the study's own wall_time_s is beside it
            summary = json.loads((out / "summary.json").read_text())
            result[key] = {"seed": seed, "mode": "sa-cpd" if sa_cpd else "ml", "lane_x_m": lane_x_m or 1.6,
                           "wall_s": wall,
                           "study_wall_time_s": summary.get("wall_time_s"), **extract(summary)}
            print(key, json.dumps(result[key]["default"]["rmse_m"]), flush=True)
    result["compare"] = {name: extract(json.loads((Path(out) / "summary.json").read_text()))
                         for name, out in args.compare}
    result["reference_workload_ms"]["end"] = reference_ms()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
