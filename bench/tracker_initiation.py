"""Track initiation and re-initialisation on the real chain, core path (no ROS transport).

The default lane of config/intersection.yaml, simulated and estimated as ``v2x-study`` and
``v2x-pipeline`` do (``v2x_bringup.study.core.study.estimate_run``: channel_sim + warm-started
estimator, seeds 1..N), then tracked by the graph's tracker configuration (the ``tracker``
section of the parameter file: gated EECLB-NLOS) with different starts:

- ``study-prior``: the paper's prior at the true start (``v2x-pipeline --study-prior``, the
  study's ``eeclb-nlos/gated``), no re-initialisation;
- ``study-prior+reinit``: the same with ``reinit_after_misses`` of the parameter file;
- ``first-fix``: a blind start from the first fix (no initiation tests, no re-initialisation);
- ``first-fix+reinit``: that with re-initialisation;
- ``first-fix+std``, ``first-fix+confirm2``, ``first-fix+std+confirm2+reinit``: partial tests;
- ``config``: the parameter file's own start (first-fix with its init_max_std_m,
  init_confirm_fixes, reinit_after_misses): what ``make demo`` runs.

Reported per configuration over all runs: horizontal track error (RMSE, p68, p90, p95, max)
over the exchanges that have a track, the fraction of exchanges with a track, the exchange of
the start (median, max), the runs whose track error ever exceeds 10 m / 100 m (diverged), the
re-initialisations, the mean position NEES of the start state, and the study-prior RMSE over
the same exchanges (a like-for-like comparison).

``python bench/tracker_initiation.py [--runs N] [--params FILE]`` writes
bench/results/tracker_initiation.json and prints a table (about 1 s per run on one core).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from v2x_bringup.study.core.study import (  # noqa: E402
    RunEstimates,
    antenna_height_m,
    estimate_run,
    estimator_params,
    prior_for_run,
)
from v2x_channel_sim.core.simulate import trace_trajectory  # noqa: E402
from v2x_tracker.core.tracker import Tracker, TrackerParams  # noqa: E402

from v2x_bringup import paramfile  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "tracker_initiation.json"
DEFAULT_PARAMS = ROOT / "config" / "intersection.yaml"
TRACKER_KEYS = ("identification", "covariance_mode", "sigma_a_mps2", "predict_step_s", "gate_probability")
INIT_KEYS = ("init_max_std_m", "init_confirm_fixes", "reinit_after_misses")


def _configs(section: dict[str, Any]) -> dict[str, dict[str, Any] | None]:
    """Name -> TrackerParams overrides (None: the study prior of each run)."""
    std = float(section.get("init_max_std_m", 5.0)) or None
    reinit = int(section.get("reinit_after_misses", 10))
    own = {k: section[k] for k in INIT_KEYS if k in section}
    if own.get("init_max_std_m", 1.0) == 0.0:
        own["init_max_std_m"] = None
    return {
        "study-prior": None,
        "study-prior+reinit": {"reinit_after_misses": reinit},
        "first-fix": {"prior": "first-fix"},
        "first-fix+reinit": {"prior": "first-fix", "reinit_after_misses": reinit},
        "first-fix+std": {"prior": "first-fix", "init_max_std_m": std},
        "first-fix+confirm2": {"prior": "first-fix", "init_confirm_fixes": 2},
        "first-fix+std+confirm2+reinit": {"prior": "first-fix", "init_max_std_m": std, "init_confirm_fixes": 2,
                                          "reinit_after_misses": reinit},
        "config": {"prior": str(section.get("prior", "first-fix")), **own},
    }


def _track(run: RunEstimates, params: TrackerParams, cfg: Any) -> dict[str, Any]:
    tracker = Tracker(cfg, params)
    k_n = run.n_exchanges
    err = np.full(k_n, np.nan)
    start_nees: list[float] = []
    reinits = 0
    for k in range(k_n):
        step = tracker.step(int(run.stamps_ns[k]), run.dl[k], run.ul[k], exchange_index=k)
        reinits += int(step.reinitialised)
        if step.track is None:
            continue
        e = step.track.state[:2] - run.truth_state[k, :2]
        err[k] = float(np.hypot(*e))
        if step.update_form == "first-fix":
            start_nees.append(float(e @ np.linalg.solve(step.track.covariance[:2, :2], e)))
    return {"err": err, "start_nees": start_nees, "reinits": reinits}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20, help="seeds 1..N (default 20)")
    ap.add_argument("--params", type=Path, default=DEFAULT_PARAMS)
    args = ap.parse_args()
    scene = paramfile.scene(args.params)
    cfg = scene.system
    est_sec = paramfile.section(args.params, "estimator_ul")
    trk_sec = paramfile.section(args.params, "tracker")
    est = estimator_params(scene, {k: v for k, v in est_sec.items() if k in {"mode", "max_paths", "glrt_threshold"}})
    base = {k: trk_sec[k] for k in TRACKER_KEYS if k in trk_sec}
    base["antenna_height_m"] = antenna_height_m(scene)
    traced = trace_trajectory(scene)
    t0 = time.perf_counter()
    runs = [estimate_run(scene, seed, est, traced=traced) for seed in range(1, args.runs + 1)]
    t_est = time.perf_counter() - t0

    outcomes: dict[str, list[dict[str, Any]]] = {}
    for name, kw in _configs(trk_sec).items():
        rows = []
        for run in runs:
            if kw is None or kw.get("prior", "parameters") == "parameters":
                mean, cov = prior_for_run(run.truth_state[0], run.seed)
                extra = {"prior": "parameters", "prior_mean": mean, "prior_covariance": cov}
                params = TrackerParams(**base, **extra, **(kw or {}))
            else:
                params = TrackerParams(**base, **kw)
            rows.append(_track(run, params, cfg))
        outcomes[name] = rows

    ref = np.stack([r["err"] for r in outcomes["study-prior"]])
    results: dict[str, Any] = {}
    for name, rows in outcomes.items():
        err = np.stack([r["err"] for r in rows])  # [M, K]
        have = np.isfinite(err)
        e = err[have]
        starts = [int(np.argmax(h)) if h.any() else -1 for h in have]
        worst = np.array([float(np.max(r[np.isfinite(r)])) if np.isfinite(r).any() else np.inf for r in err])
        nees = [v for r in rows for v in r["start_nees"]]
        results[name] = {
            "rmse_m": float(np.sqrt(np.mean(e**2))),
            "p68_m": float(np.percentile(e, 68)),
            "p90_m": float(np.percentile(e, 90)),
            "p95_m": float(np.percentile(e, 95)),
            "max_m": float(np.max(e)),
            "track_fraction": float(np.mean(have)),
            "start_exchange_median": float(np.median(starts)),
            "start_exchange_max": int(max(starts)),
            "runs_max_error_over_10m": int(np.sum(worst > 10.0)),
            "runs_max_error_over_100m": int(np.sum(worst > 100.0)),
            "reinitialisations": int(sum(r["reinits"] for r in rows)),
            "start_nees_mean": float(np.mean(nees)) if nees else float("nan"),
            "n_starts": len(nees),
            "study_prior_rmse_same_exchanges_m": float(np.sqrt(np.mean(ref[have] ** 2))),
        }
    meta = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "runs": args.runs,
        "seeds": [1, args.runs],
        "params": str(args.params),
        "tracker_base": {k: base[k] for k in sorted(base)},
        "config_start": {k: trk_sec.get(k) for k in ("prior", *INIT_KEYS)},
        "estimate_seconds": round(t_est, 1),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"meta": meta, "results": results}, indent=2) + "\n")
    print(f"track initiation on the real chain (core path), seeds 1..{args.runs}, {args.params.name}")
    print(f"{'start':31s} {'rmse':>7s} {'p68':>6s} {'p90':>7s} {'p95':>7s} {'track':>6s} {'start':>9s} "
          f"{'>10m':>5s} {'>100m':>5s} {'reinit':>6s} {'NEES0':>6s} {'ref':>6s}")
    for name, r in results.items():
        print(f"{name:31s} {r['rmse_m']:7.3f} {r['p68_m']:6.3f} {r['p90_m']:7.3f} {r['p95_m']:7.3f} "
              f"{r['track_fraction']:6.3f} {r['start_exchange_median']:4.0f}/{r['start_exchange_max']:<4d} "
              f"{r['runs_max_error_over_10m']:5d} {r['runs_max_error_over_100m']:5d} {r['reinitialisations']:6d} "
              f"{r['start_nees_mean']:6.2f} {r['study_prior_rmse_same_exchanges_m']:6.3f}")
    print("(track: fraction of exchanges with a track; start: median/max exchange of the start; >10m/>100m: runs "
          "whose track error exceeds that; NEES0: mean position NEES of the start state; ref: study-prior RMSE "
          "over the same exchanges)")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
