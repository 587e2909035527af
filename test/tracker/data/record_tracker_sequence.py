"""Record a real estimator sequence and the tracker's outputs on it (regression reference).

Usage (from the repository root, in the venv)::

    python test/tracker/data/record_tracker_sequence.py            # estimate + reference
    python test/tracker/data/record_tracker_sequence.py --check    # compare the current code
    python test/tracker/data/record_tracker_sequence.py --reference-only  # keep the sequence,
                                                                     # re-record the reference

The sequence: the first ``N_EXCHANGES`` exchanges of run seed 1 of the Monte Carlo study
(v2x_bringup.core.study: default scene, estimate_run, warm-started estimator), DL and UL
PathSets as the estimator delivered them, the stamps and the study's prior for that run.
Stored in ``tracker_sequence.npz`` (paths as flat arrays with per-exchange counts).

The reference: for every case of :data:`CASES` (the study's tracker configurations, plus a
first-fix start and the NaN-path drop), the numbers of each TrackStep flattened by
:func:`step_numbers` (NaN where a field is None) and its strings (:func:`step_strings`), as
produced by the tracker code at the time of recording. ``test_tracker_recorded_sequence.py``
replays the sequence with the current code and compares (<= 1e-12 relative).

Only this script needs the simulator, the estimator and the bringup package; the test reads
the .npz alone.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core.tracker import Tracker, TrackerParams, TrackStep

HERE = Path(__file__).resolve().parent
SEQUENCE = HERE / "tracker_sequence.npz"
REFERENCE = HERE / "tracker_sequence_reference.npz"
N_EXCHANGES = 26
RUN_SEED = 1

#: (name, covariance_mode, identification, prior) of the replayed configurations.
CASES: tuple[tuple[str, str, str, str], ...] = (
    ("eeclb-los/earliest", "eeclb-los", "earliest", "parameters"),
    ("eeclb-los/gated", "eeclb-los", "gated", "parameters"),
    ("eeclb-nlos/earliest", "eeclb-nlos", "earliest", "parameters"),
    ("eeclb-nlos/gated", "eeclb-nlos", "gated", "parameters"),
    ("snapshot/earliest", "snapshot", "earliest", "parameters"),
    ("dead-reckoning/earliest", "dead-reckoning", "earliest", "parameters"),
    ("fixed/gated", "fixed", "gated", "parameters"),
    ("per-exchange/gated", "per-exchange", "gated", "parameters"),
    ("eeclb-los/gated/first-fix", "eeclb-los", "gated", "first-fix"),
    ("eeclb-nlos/gated/nan-paths", "eeclb-nlos", "gated", "parameters"),
)


def _nan(n: int) -> npt.NDArray[np.float64]:
    return np.full(n, np.nan)


def _flat(value: Any, n: int) -> npt.NDArray[np.float64]:
    if value is None:
        return _nan(n)
    arr = np.asarray(value, dtype=np.float64).ravel()
    assert arr.shape == (n,), (arr.shape, n)
    return arr


def _num(value: Any) -> float:
    return float("nan") if value is None else float(value)


def step_numbers(step: TrackStep) -> npt.NDArray[np.float64]:
    """Every number of a TrackStep as one float vector (NaN where a field is None)."""
    ident = step.identification
    parts: list[npt.NDArray[np.float64]] = [
        _flat(None if step.predicted is None else step.predicted[0], 4),
        _flat(None if step.predicted is None else step.predicted[1], 16),
        np.array([_num(ident.dl_index), _num(ident.ul_index), float(ident.n_candidates), ident.gate_d2,
                  float(ident.in_gate), ident.threshold]),
        _flat(ident.predicted_q, 3),
        _flat(None if step.fix is None else step.fix.position_m, 3),
        _flat(None if step.fix is None else step.fix.covariance_m2, 4),
        np.array([_num(None if step.fix is None else step.fix.dl_index),
                  _num(None if step.fix is None else step.fix.ul_index)]),
        _flat(step.fix_position_3d_m, 3),
        _flat(None if step.track is None else step.track.state, 4),
        _flat(None if step.track is None else step.track.covariance, 16),
        np.array([_num(None if step.track is None else float(step.track.updated)),
                  _num(None if step.track is None else step.track.height_m),
                  _num(step.nis), _num(step.nis_dof), float(step.n_dropped_dl), float(step.n_dropped_ul),
                  float(step.exchange_index), float(step.updated)]),
        _flat(step.innovation, 2),
        _flat(step.innovation_covariance, 4),
        _flat(step.information_m2inv, 4),
    ]
    e = step.eeclb
    parts += [
        _flat(None if e is None else e.covariance_m2, 4),
        _flat(None if e is None else e.fix_covariance_m2, 9),
        _flat(None if e is None else e.channel_fim, 16),
        _flat(None if e is None else e.information_m2inv, 4),
        np.array([_num(None if e is None else float(e.well_posed)),
                  _num(None if e is None else float(e.information_form)),
                  _num(None if e is None else float(e.angles_from_prediction)),
                  _num(None if e is None else e.n_dl_in_cell), _num(None if e is None else e.n_ul_in_cell)]),
    ]
    return np.concatenate(parts)


def step_strings(step: TrackStep) -> list[str]:
    """The text fields of a TrackStep."""
    return [
        step.skipped_reason, step.update_form, step.identification.reason, step.identification.method,
        "" if step.fix is None else step.fix.covariance_mode, "" if step.eeclb is None else step.eeclb.reason,
        str(step.track is None), str(step.fix is None), str(step.eeclb is None),
    ]


# --------------------------------------------------------------------------- sequence I/O
def save_sequence(path: Path, stamps_ns: npt.ArrayLike, dl: list[PathSet], ul: list[PathSet],
                  prior_mean: npt.ArrayLike, prior_cov: npt.ArrayLike, antenna_height_m: float,
                  cfg: SystemConfig) -> None:
    arrays: dict[str, Any] = {"stamps_ns": np.asarray(stamps_ns, dtype=np.int64),
                              "prior_mean": np.asarray(prior_mean, dtype=np.float64),
                              "prior_covariance": np.asarray(prior_cov, dtype=np.float64),
                              "antenna_height_m": np.float64(antenna_height_m),
                              "cfg_json": np.array(json.dumps(cfg.to_dict(), sort_keys=True))}
    for name, sets in (("dl", dl), ("ul", ul)):
        arrays[f"{name}_count"] = np.array([len(p) for p in sets], dtype=np.int64)
        for field in ("delay_s", "azimuth_rad", "elevation_rad", "gain"):
            arrays[f"{name}_{field}"] = np.concatenate([getattr(p, field) for p in sets])
    np.savez_compressed(path, **arrays)


def load_sequence(path: Path = SEQUENCE) -> dict[str, Any]:
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    cfg = SystemConfig.from_dict(json.loads(str(data["cfg_json"])))
    stamps = [int(s) for s in data["stamps_ns"]]
    out: dict[str, Any] = {"cfg": cfg, "stamps_ns": stamps, "prior_mean": data["prior_mean"],
                           "prior_covariance": data["prior_covariance"],
                           "antenna_height_m": float(data["antenna_height_m"])}
    for name, link in (("dl", Link.DL), ("ul", Link.UL)):
        ends = np.cumsum(data[f"{name}_count"])
        starts = ends - data[f"{name}_count"]
        out[name] = [
            PathSet(link, stamps[k], *(data[f"{name}_{f}"][starts[k]:ends[k]]
                                       for f in ("delay_s", "azimuth_rad", "elevation_rad", "gain")))
            for k in range(len(stamps))
        ]
    return out


def _with_nan_paths(paths: PathSet, k: int) -> PathSet:
    """Every 3rd exchange: a NaN path inserted in front (dropped and counted by the tracker)."""
    if k % 3:
        return paths
    nan = np.array([np.nan])
    return PathSet(paths.link, paths.stamp_ns, np.concatenate([nan, paths.delay_s]),
                   np.concatenate([nan, paths.azimuth_rad]), np.concatenate([nan, paths.elevation_rad]),
                   np.concatenate([np.array([np.nan + 0j]), paths.gain]))


def case_params(seq: dict[str, Any], mode: str, identification: str, prior: str) -> TrackerParams:
    n = len(seq["stamps_ns"])
    kw: dict[str, Any] = {"identification": identification, "covariance_mode": mode,
                          "antenna_height_m": seq["antenna_height_m"], "prior": prior}
    if prior == "parameters":
        kw.update(prior_mean=seq["prior_mean"], prior_covariance=seq["prior_covariance"])
    if mode == "fixed":
        kw["fixed_covariance_m2"] = [[0.8, 0.1], [0.1, 0.3]]
    if mode == "per-exchange":
        kw["per_exchange_covariance_m2"] = [[[0.2 + 0.05 * k, 0.02], [0.02, 0.1 + 0.01 * k]] for k in range(n)]
    return TrackerParams(**kw)


def replay(seq: dict[str, Any]) -> dict[str, tuple[npt.NDArray[np.float64], list[list[str]]]]:
    """Run every case over the sequence: name -> (numbers [K, n], strings [K][m])."""
    out = {}
    for name, mode, ident, prior in CASES:
        tracker = Tracker(seq["cfg"], case_params(seq, mode, ident, prior))
        nums, strs = [], []
        for k, stamp in enumerate(seq["stamps_ns"]):
            dl, ul = seq["dl"][k], seq["ul"][k]
            if name.endswith("nan-paths"):
                dl, ul = _with_nan_paths(dl, k), _with_nan_paths(ul, k + 1)
            step = tracker.step(stamp, dl, ul, exchange_index=k)
            nums.append(step_numbers(step))
            strs.append(step_strings(step))
        out[name] = (np.array(nums), strs)
    return out


def save_reference(path: Path, result: dict[str, tuple[npt.NDArray[np.float64], list[list[str]]]]) -> None:
    arrays: dict[str, Any] = {}
    for i, (name, (nums, strs)) in enumerate(result.items()):
        arrays[f"case{i}_numbers"] = nums
        arrays[f"case{i}_strings"] = np.array(json.dumps(strs))
        arrays[f"case{i}_name"] = np.array(name)
    np.savez_compressed(path, **arrays)


def load_reference(path: Path = REFERENCE) -> dict[str, tuple[npt.NDArray[np.float64], list[list[str]]]]:
    with np.load(path) as z:
        n = sum(1 for k in z.files if k.endswith("_name"))
        return {str(z[f"case{i}_name"]): (z[f"case{i}_numbers"], json.loads(str(z[f"case{i}_strings"])))
                for i in range(n)}


def record() -> None:
    from v2x_bringup.core.study import antenna_height_m, estimate_run, estimator_params, prior_for_run
    from v2x_channel_sim.core.scene import default_scene
    from v2x_channel_sim.core.simulate import trace_trajectory

    sc = default_scene()
    run = estimate_run(sc, RUN_SEED, estimator_params(sc, {}), traced=trace_trajectory(sc),
                       max_exchanges=N_EXCHANGES)
    prior = prior_for_run(run.truth_state[0], RUN_SEED)
    save_sequence(SEQUENCE, run.stamps_ns, list(run.dl), list(run.ul), prior[0], prior[1],
                  antenna_height_m(sc), sc.system)
    save_reference(REFERENCE, replay(load_sequence()))
    print(f"wrote {SEQUENCE} ({SEQUENCE.stat().st_size} B) and {REFERENCE} ({REFERENCE.stat().st_size} B)")


if __name__ == "__main__":
    if "--check" in sys.argv:
        ref = load_reference()
        now = replay(load_sequence())
        for name, (nums, strs) in now.items():
            r_nums, r_strs = ref[name]
            scale = np.maximum(np.abs(r_nums), 1e-300)
            same = (np.isnan(nums) == np.isnan(r_nums)).all()
            rel = np.nanmax(np.where(np.isnan(r_nums), 0.0, np.abs(nums - r_nums) / scale))
            print(f"{name:30s} nan-pattern {same} max rel {rel:.3g} strings {strs == r_strs}")
    elif "--reference-only" in sys.argv:  # after an intended change of the tracker's numbers
        save_reference(REFERENCE, replay(load_sequence()))
        print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size} B) from the stored sequence")
    else:
        record()
