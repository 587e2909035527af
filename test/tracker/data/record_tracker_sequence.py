"""Record a real estimator sequence and the tracker's outputs on it (regression reference).

Usage (from the repository root, in the venv)::

    python test/tracker/data/record_tracker_sequence.py            # estimate + reference
    python test/tracker/data/record_tracker_sequence.py --check    # compare the current code
    python test/tracker/data/record_tracker_sequence.py --reference-only  # keep the sequence,
                                                                     # re-record the reference

The sequence: the first ``N_EXCHANGES`` exchanges of run seed 1 of the Monte Carlo study
(v2x_bringup.study.core.study: default scene, estimate_run, warm-started estimator), DL and UL
PathSets as the estimator delivered them, the stamps and the study's prior for that run.
Stored in ``tracker_sequence.npz`` (paths as flat arrays with per-exchange counts).

The reference: for every case of :data:`CASES` (the study's tracker configurations, plus a
first-fix start and the NaN-path drop), the quantities of each TrackStep (:data:`QUANTITIES`,
:func:`step_quantities`) and its strings with the numbers masked (:func:`step_strings`), as
produced by the tracker code at the time of recording, and a tolerance per step and quantity.

What is compared, and how (:func:`quantity_error`): well-conditioned quantities in a metric
that is scale-free. Decisions (indices, flags, counts, update forms, strings) exactly. A state
mean by its Mahalanobis distance to the reference under the reference covariance
(sqrt(d^T P_ref^-1 d)); a covariance C by the whitened difference
||C_ref^-1/2 (C - C_ref) C_ref^-1/2||_2 (the relative error of every variance along every
direction); an information matrix Y (which may be singular: the direction the fix does not
observe) the same way with C_ref = Y_ref + lambda_floor I, lambda_floor = 1 / (1 km)^2, so that
an unobserved direction is compared as information (absolutely, below 1e-6 m^-2) and never
through a capped or inverted covariance; positions relative to their distance from the RSU;
angles absolutely [rad]; other scalars relatively. The capped covariances of information-form
fixes (entries up to 1e6 m^2, made from Y) are not compared: Y is.

Tolerances follow from the conditioning of each compared quantity, determined when the reference
is recorded, two ways, and the larger counts:

- sensitivity to the inputs: the whole sequence is replayed ``N_PERTURBED`` more times with every
  input number (path delays, angles and gains, prior mean and covariance) perturbed by a
  relative N(0, (4 u)^2), u = 2^-52; for every step and quantity the largest error against the
  unperturbed replay (same metric) is its sensitivity to rounding-level changes (measured: an
  EECLB-NLOS Schur complement with two unresolvable nuisance paths moved by 4e-5 relative, and
  the kernels of OpenBLAS differed there by the same amount);
- the representation itself (:func:`representation_condition`): the metric's error when the
  compared numbers are rounded at u, e.g. u cond(C) for a covariance C. A kernel without FMA
  rounds the large entries of a covariance that holds a capped direction (snapshot mode at the
  endfire lane end: 1e6 m^2 and, for the velocity, 1e8 (m/s)^2 next to 1e-3 m^2) differently,
  which no input perturbation reproduces.

The tolerance is ``SAFETY`` times the larger, at least ``TOL_FLOOR``: well-conditioned quantities
get 1e-10, the few ill-conditioned ones what their conditioning allows (the test checks which).
A decision that changes under a rounding-level perturbation would make the reference
machine-dependent: recording refuses it.

Only this script's ``record`` needs the simulator, the estimator and the bringup package; the
test reads the .npz files alone.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core.eeclb import SINGULAR_COVARIANCE_M2
from v2x_tracker.core.tracker import Tracker, TrackerParams, TrackStep

HERE = Path(__file__).resolve().parent
SEQUENCE = HERE / "tracker_sequence.npz"
REFERENCE = HERE / "tracker_sequence_reference.npz"
N_EXCHANGES = 26
RUN_SEED = 1
N_PERTURBED = 8
UNIT_ROUNDOFF = 2.0**-52
PERTURBATION_REL = 4.0 * UNIT_ROUNDOFF
SAFETY = 100.0
TOL_FLOOR = 1e-10
#: [1/m^2] information below this is "unobserved" (the tracker's variance cap, 1 km^2).
INFORMATION_FLOOR_M2INV = 1.0 / SINGULAR_COVARIANCE_M2

#: (name, covariance_mode, identification, prior) of the replayed configurations: the study's
#: paper methods (gated with the paper's nearest-range rule), a first-fix start, the NaN-path
#: drop, and the shipped default composition ("default": EECLB-NLOS with the joint UL/DL cell,
#: LoS-first gate).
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
    ("default", "eeclb-joint", "gated", "parameters"),
)

#: (name, size, metric) of every compared quantity; metric "mean:<cov>" compares a mean by its
#: Mahalanobis distance under the reference's quantity <cov> (module docstring).
QUANTITIES: tuple[tuple[str, int, str], ...] = (
    ("predicted_mean", 4, "mean:predicted_covariance"),
    ("predicted_covariance", 16, "covariance"),
    ("identification", 4, "exact"),
    ("gate", 2, "relative"),
    ("predicted_range", 1, "relative"),
    ("predicted_angles", 2, "angle"),
    ("fix_position", 3, "position"),
    ("fix_position_3d", 3, "position"),
    ("fix_index", 2, "exact"),
    ("fix_covariance", 4, "covariance"),
    ("track_mean", 4, "mean:track_covariance"),
    ("track_covariance", 16, "covariance"),
    ("counters", 9, "exact"),
    ("height", 1, "relative"),
    ("nis", 1, "relative"),
    ("innovation", 2, "mean:predicted_position_covariance"),
    ("predicted_position_covariance", 4, "covariance"),
    ("innovation_covariance", 4, "covariance"),
    ("information", 4, "information"),
    ("eeclb_covariance", 4, "covariance"),
    ("eeclb_fix_covariance", 9, "covariance"),
    ("eeclb_channel_fim", 16, "information"),
    ("eeclb_information", 4, "information"),
    ("eeclb_fix_information", 9, "information"),
    ("eeclb_flags", 5, "exact"),
)
QUANTITY_NAMES = tuple(q[0] for q in QUANTITIES)


def _arr(value: Any, n: int) -> npt.NDArray[np.float64] | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64).ravel()
    assert arr.shape == (n,), (arr.shape, n)
    return arr


def _num(value: Any) -> float:
    return float("nan") if value is None else float(value)


def step_quantities(step: TrackStep) -> dict[str, npt.NDArray[np.float64] | None]:
    """The compared quantities of one TrackStep (:data:`QUANTITIES`; None where absent). In
    information form the capped covariances are left out (their information is compared)."""
    ident, fix, track, e = step.identification, step.fix, step.track, step.eeclb
    info_form = e is not None and e.information_form
    q = ident.predicted_q
    out: dict[str, Any] = {
        "predicted_mean": None if step.predicted is None else step.predicted[0],
        "predicted_covariance": None if step.predicted is None else step.predicted[1],
        "predicted_position_covariance": None if step.predicted is None else step.predicted[1][:2, :2],
        "identification": [_num(ident.dl_index), _num(ident.ul_index), float(ident.n_candidates),
                           float(ident.in_gate)],
        "gate": [ident.gate_d2, ident.threshold],
        "predicted_range": None if q is None else q[:1],
        "predicted_angles": None if q is None else q[1:],
        "fix_position": None if fix is None else fix.position_m,
        "fix_position_3d": step.fix_position_3d_m,
        "fix_index": None if fix is None else [fix.dl_index, fix.ul_index],
        "fix_covariance": None if fix is None or info_form else fix.covariance_m2,
        "track_mean": None if track is None else track.state,
        "track_covariance": None if track is None else track.covariance,
        "counters": [_num(None if track is None else float(track.updated)), _num(step.nis_dof),
                     float(step.n_dropped_dl), float(step.n_dropped_ul), float(step.exchange_index),
                     float(step.updated), float(step.reinitialised), float(step.consecutive_misses),
                     float(step.init_fixes)],
        "height": None if track is None else [track.height_m],
        "nis": None if step.nis is None else [step.nis],
        "innovation": step.innovation,
        "innovation_covariance": step.innovation_covariance,
        "information": step.information_m2inv,
        "eeclb_covariance": None if e is None or info_form or not e.well_posed else e.covariance_m2,
        "eeclb_fix_covariance": None if e is None or info_form or not e.well_posed else e.fix_covariance_m2,
        "eeclb_channel_fim": None if e is None else e.channel_fim,
        "eeclb_information": None if e is None else e.information_m2inv,
        "eeclb_fix_information": None if e is None else e.fix_information_m2inv,
        "eeclb_flags": None if e is None else [float(e.well_posed), float(e.information_form),
                                               float(e.angles_from_prediction), e.n_dl_in_cell, e.n_ul_in_cell],
    }
    return {name: _arr(out[name], n) for name, n, _ in QUANTITIES}


_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?|\b(?:inf|nan)\b", re.IGNORECASE)


def step_strings(step: TrackStep) -> list[str]:
    """The text fields of a TrackStep, every number (inf and nan included) replaced by '#' (the
    numbers they print are compared as quantities, in their own metric)."""
    texts = [
        step.skipped_reason, step.update_form, step.identification.reason, step.identification.method,
        "" if step.fix is None else step.fix.covariance_mode, "" if step.eeclb is None else step.eeclb.reason,
        str(step.track is None), str(step.fix is None), str(step.eeclb is None),
    ]
    return [_NUMBER.sub("#", t) for t in texts]


def _whitened(diff: npt.NDArray[np.float64], ref: npt.NDArray[np.float64]) -> float:
    """||L^-1 diff L^-T||_2 with ref = L L^T (inf when ref is not positive definite)."""
    try:
        ell = np.linalg.cholesky(0.5 * (ref + ref.T))
    except np.linalg.LinAlgError:
        return math.inf
    w = np.linalg.solve(ell, np.linalg.solve(ell, diff).T).T
    return float(np.linalg.norm(0.5 * (w + w.T), 2))


def quantity_error(name: str, now: dict[str, Any], ref: dict[str, Any]) -> float:
    """Error of quantity ``name`` of one step against the reference step (module docstring):
    0 when both are absent, inf when only one is or an exact quantity differs."""
    a, b = now[name], ref[name]
    if a is None or b is None:
        return 0.0 if a is None and b is None else math.inf
    if not np.array_equal(np.isnan(a), np.isnan(b)):
        return math.inf
    fin = np.isfinite(b)
    a, b = a[fin], b[fin]
    metric = dict((q[0], q[2]) for q in QUANTITIES)[name]
    if a.size == 0:
        return 0.0
    if metric == "exact":
        return 0.0 if np.array_equal(a, b) else math.inf
    if metric == "relative":
        return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))
    if metric == "angle":
        return float(np.max(np.abs(a - b)))
    if metric == "position":
        return float(np.linalg.norm(a - b) / max(float(np.linalg.norm(b[:2])), 1.0))
    if metric.startswith("mean:"):
        cov = ref[metric[5:]]
        n = a.shape[0]
        mat = cov.reshape(n, n)
        try:
            ell = np.linalg.cholesky(0.5 * (mat + mat.T))
        except np.linalg.LinAlgError:
            return math.inf
        return float(np.linalg.norm(np.linalg.solve(ell, a - b)))
    n = math.isqrt(a.shape[0])
    ma, mb = a.reshape(n, n), b.reshape(n, n)
    if metric == "covariance":
        return _whitened(ma - mb, mb)
    assert metric == "information", metric
    return _whitened(ma - mb, mb + INFORMATION_FLOOR_M2INV * np.eye(n))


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
                          "antenna_height_m": seq["antenna_height_m"], "prior": prior,
                          "gate_selection": "earliest" if mode == "eeclb-joint" else "nearest-range",
                          "gate_aliases": mode == "eeclb-joint"}
    if prior == "parameters":
        kw.update(prior_mean=seq["prior_mean"], prior_covariance=seq["prior_covariance"])
    if mode == "fixed":
        kw["fixed_covariance_m2"] = [[0.8, 0.1], [0.1, 0.3]]
    if mode == "per-exchange":
        kw["per_exchange_covariance_m2"] = [[[0.2 + 0.05 * k, 0.02], [0.02, 0.1 + 0.01 * k]] for k in range(n)]
    return TrackerParams(**kw)


Replayed = dict[str, tuple[list[dict[str, Any]], list[list[str]]]]


def replay(seq: dict[str, Any]) -> Replayed:
    """Run every case over the sequence: name -> (quantities per step, strings per step)."""
    out = {}
    for name, mode, ident, prior in CASES:
        tracker = Tracker(seq["cfg"], case_params(seq, mode, ident, prior))
        steps, strs = [], []
        for k, stamp in enumerate(seq["stamps_ns"]):
            dl, ul = seq["dl"][k], seq["ul"][k]
            if name.endswith("nan-paths"):
                dl, ul = _with_nan_paths(dl, k), _with_nan_paths(ul, k + 1)
            step = tracker.step(stamp, dl, ul, exchange_index=k)
            steps.append(step_quantities(step))
            strs.append(step_strings(step))
        out[name] = (steps, strs)
    return out


def errors(now: Replayed, ref: Replayed) -> dict[str, npt.NDArray[np.float64]]:
    """name -> [K, len(QUANTITIES)] errors (:func:`quantity_error`), inf where strings differ."""
    out = {}
    for name, (r_steps, r_strs) in ref.items():
        steps, strs = now[name]
        err = np.array([[quantity_error(q, s, r) for q in QUANTITY_NAMES] for s, r in zip(steps, r_steps, strict=True)])
        err[[a != b for a, b in zip(strs, r_strs, strict=True)], :] = math.inf
        out[name] = err
    return out


def perturbed(seq: dict[str, Any], rng: np.random.Generator, rel: float = PERTURBATION_REL) -> dict[str, Any]:
    """The sequence with every input number times (1 + N(0, rel^2)) (covariance: D P D)."""
    def f(x: npt.NDArray[Any]) -> npt.NDArray[Any]:
        return x * (1.0 + rel * rng.standard_normal(x.shape))

    def g(x: npt.NDArray[np.complex128]) -> npt.NDArray[np.complex128]:
        return x * (1.0 + rel * (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape)))

    out = dict(seq)
    for name in ("dl", "ul"):
        out[name] = [PathSet(p.link, p.stamp_ns, f(p.delay_s), f(p.azimuth_rad), f(p.elevation_rad), g(p.gain))
                     for p in seq[name]]
    out["prior_mean"] = f(np.asarray(seq["prior_mean"]))
    d = 1.0 + rel * rng.standard_normal(4)
    out["prior_covariance"] = np.asarray(seq["prior_covariance"]) * np.outer(d, d)
    return out


def representation_condition(name: str, ref: dict[str, Any]) -> float:
    """kappa: the error in the metric of ``name`` (:func:`quantity_error`) per unit relative
    rounding of the compared numbers themselves (module docstring). Covariance C: its
    entries rounded at u |C_ij| move it by up to u cond(S C S) in the whitened metric, with
    S = diag(C)^-1/2 the diagonal scaling (van der Sluis; Demmel and Veselic for the eigenvalues);
    information Y: the same with Y + floor I; mean under C: |m| / sqrt(lambda_min(C));
    position, range, other scalars: 1; angles: |angle| [rad]; exact quantities: 0."""
    value = ref[name]
    if value is None:
        return 0.0
    value = value[np.isfinite(value)]
    metric = dict((q[0], q[2]) for q in QUANTITIES)[name]
    if metric == "exact" or value.size == 0:
        return 0.0
    if metric in ("relative", "position"):
        return 1.0
    if metric == "angle":
        return float(np.max(np.abs(value)))
    if metric.startswith("mean:"):
        cov = ref[metric[5:]]
        n = value.shape[0]
        lam = np.linalg.eigvalsh(cov.reshape(n, n))
        return float(np.linalg.norm(value) / math.sqrt(lam[0])) if lam[0] > 0 else math.inf
    n = math.isqrt(value.shape[0])
    mat = value.reshape(n, n)
    if metric == "information":
        mat = mat + INFORMATION_FLOOR_M2INV * np.eye(n)
    d = np.diag(mat)
    if not np.all(d > 0):
        return math.inf
    lam = np.linalg.eigvalsh(mat / np.sqrt(np.outer(d, d)))
    return float(lam[-1] / lam[0]) if lam[0] > 0 else math.inf


def tolerances(seq: dict[str, Any], ref: Replayed, *, n_draws: int = N_PERTURBED,
               seed: int = 20240611) -> dict[str, npt.NDArray[np.float64]]:
    """name -> [K, len(QUANTITIES)] tolerances from the conditioning (module docstring):
    max(TOL_FLOOR, SAFETY x the measured sensitivity to rounding-level input perturbations,
    SAFETY x u x :func:`representation_condition`). Raises RuntimeError if a rounding-level
    perturbation changes a decision."""
    rng = np.random.default_rng(seed)
    spread = {name: np.array([[UNIT_ROUNDOFF * representation_condition(q, step) for q in QUANTITY_NAMES]
                              for step in steps]) for name, (steps, _) in ref.items()}
    for _ in range(n_draws):
        for name, err in errors(replay(perturbed(seq, rng)), ref).items():
            if not np.all(np.isfinite(err)):
                k, j = np.argwhere(~np.isfinite(err))[0]
                raise RuntimeError(f"{name}: step {k}, {QUANTITY_NAMES[j]} changes under a rounding-level "
                                   "perturbation (an ill-conditioned decision): not a reproducible reference")
            spread[name] = np.maximum(spread[name], err)
    return {name: np.maximum(TOL_FLOOR, SAFETY * s) for name, s in spread.items()}


def save_reference(path: Path, result: Replayed, tol: dict[str, npt.NDArray[np.float64]]) -> None:
    arrays: dict[str, Any] = {"quantities": np.array(QUANTITY_NAMES)}
    for i, (name, (steps, strs)) in enumerate(result.items()):
        arrays[f"case{i}_name"] = np.array(name)
        arrays[f"case{i}_strings"] = np.array(json.dumps(strs))
        arrays[f"case{i}_tolerance"] = tol[name]
        for q, n, _ in QUANTITIES:
            arrays[f"case{i}_{q}"] = np.array([np.full(n, np.nan) if s[q] is None else s[q] for s in steps])
            arrays[f"case{i}_{q}_present"] = np.array([s[q] is not None for s in steps])
    np.savez_compressed(path, **arrays)


def load_reference(path: Path = REFERENCE) -> tuple[Replayed, dict[str, npt.NDArray[np.float64]]]:
    """(reference quantities and strings, tolerances) as :func:`replay` and :func:`tolerances`."""
    with np.load(path) as z:
        assert tuple(str(q) for q in z["quantities"]) == QUANTITY_NAMES, "reference from another QUANTITIES"
        n = sum(1 for k in z.files if k.endswith("_name"))
        ref: Replayed = {}
        tol = {}
        for i in range(n):
            name = str(z[f"case{i}_name"])
            cols = {q: (z[f"case{i}_{q}"], z[f"case{i}_{q}_present"]) for q in QUANTITY_NAMES}
            n_steps = len(cols[QUANTITY_NAMES[0]][1])
            steps = [{q: (v[k] if present[k] else None) for q, (v, present) in cols.items()} for k in range(n_steps)]
            ref[name] = (steps, json.loads(str(z[f"case{i}_strings"])))
            tol[name] = z[f"case{i}_tolerance"]
    return ref, tol


def record_reference(seq: dict[str, Any]) -> None:
    ref = replay(seq)
    save_reference(REFERENCE, ref, tolerances(seq, ref))
    print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size} B)")


def report(now: Replayed, ref: Replayed, tol: dict[str, npt.NDArray[np.float64]],
           out: Callable[[str], None] = print) -> bool:
    """One line per case: the worst error / tolerance and where; True when all are within."""
    ok = True
    for name, err in errors(now, ref).items():
        ratio = err / tol[name]
        k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        ok &= bool(np.all(ratio <= 1.0))
        out(f"{name:30s} worst error/tolerance {ratio[k, j]:.3g} (step {k}, {QUANTITY_NAMES[j]}: "
            f"{err[k, j]:.3g} <= {tol[name][k, j]:.3g}), largest tolerance {tol[name].max():.3g}")
    return ok


def record() -> None:
    from v2x_bringup.study.core.study import antenna_height_m, estimate_run, estimator_params, prior_for_run
    from v2x_channel_sim.core.scene import default_scene
    from v2x_channel_sim.core.simulate import trace_trajectory

    sc = default_scene()
    run = estimate_run(sc, RUN_SEED, estimator_params(sc, {}), traced=trace_trajectory(sc),
                       max_exchanges=N_EXCHANGES)
    prior = prior_for_run(run.truth_state[0], RUN_SEED)
    save_sequence(SEQUENCE, run.stamps_ns, list(run.dl), list(run.ul), prior[0], prior[1],
                  antenna_height_m(sc), sc.system)
    print(f"wrote {SEQUENCE} ({SEQUENCE.stat().st_size} B)")
    record_reference(load_sequence())


if __name__ == "__main__":
    if "--check" in sys.argv:
        reference, tolerance = load_reference()
        sys.exit(0 if report(replay(load_sequence()), reference, tolerance) else 1)
    elif "--reference-only" in sys.argv:  # after an intended change of the tracker's numbers
        record_reference(load_sequence())
    else:
        record()
