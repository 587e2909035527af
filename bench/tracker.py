"""Benchmark of the tracker's per-exchange work on one core (issue 5 target: predict + gate +
update + EECLB <= 100 us median).

A 101-exchange lane drive (docs/conventions.md, "Frames and geometry") with the LoS, the ground bounce and a spurious
early path per link, path parameters perturbed by small seeded errors (as an estimator would
deliver them). Timed, per exchange, over several passes:

- ``step_eeclb_los`` / ``step_eeclb_nlos``: the whole Tracker.step (NaN check, predict in
  10 ms steps, gated identification, fix, EECLB, Joseph update), gated identification;
  ``..._recorded_run``: the same on the recorded real estimator outputs of study run 1
  (test/tracker/data, 26 exchanges);
- the components: predict, gate (identify_los gated), EECLB-LOS, EECLB-NLOS, update;
- references: FilterPy's KalmanFilter predict + update (the same Q and Joseph form), and the
  EECLB through the Jacobian-form Fisher information (test/support/eeclb_oracle.py);
- near endfire (CRU at (1.6, -60, 1.5), 88.5 deg off boresight): the EECLB with the azimuth
  estimate on the boundary pi/2 (angular derivatives at the prediction), just below it
  (pi/2 - 1e-6: ill-conditioned, information route), and the information-form update.

Quality section ``endfire_lane`` (not timed): the same lane at lateral offsets 1.6 m and
0.5 m, LoS only, with channel errors drawn from the CRB of each link (times k = 1 or 3, an
inefficient estimator) in the array's native spatial frequencies (u_x, u_z), and the azimuth
clipped to +-pi/2 where |u_x| > cos(el) as an ML estimator constrained to the model does;
gated EECLB-LOS tracker from a prior drawn from N(truth, I), 40 runs. Reported: the fraction
of boundary estimates, of information-form updates and of skipped updates, position RMSE per
axis, the largest error and the mean 2-D NEES (2 for a consistent filter at k = 1), for the
default boundary handling and for the ablation without it (plug-in at the boundary, i.e. no
lateral information, ENDFIRE_EDGE_TOL < 0), and for the shipped linearisation
(``position-iterated``: eeclb_angles position, relinearise_updates 1; docs/tracker.md,
"Linearisation point"): independent input sequences for that change.

Writes bench/results/tracker.json and prints a table. Times in microseconds: median and p90
over all samples, and the best per-block median (the machine is shared with other jobs; the
FilterPy reference row shows how loaded it was).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # the test fixtures (support/)

import numpy as np  # noqa: E402
from filterpy.common import Q_discrete_white_noise  # noqa: E402
from filterpy.kalman import KalmanFilter  # noqa: E402
from machine_speed import reference_ms  # noqa: E402  (bench/ is on sys.path)
from support import synthetic  # noqa: E402
from support.eeclb_oracle import eeclb_reference  # noqa: E402
from v2x_msgs_py.core import model  # noqa: E402
from v2x_msgs_py.types import Link, PathSet, SystemConfig  # noqa: E402
from v2x_tracker.core import eeclb as E  # noqa: E402
from v2x_tracker.core import kalman  # noqa: E402
from v2x_tracker.core.identify import identify_los  # noqa: E402
from v2x_tracker.core.tracker import Tracker, TrackerParams  # noqa: E402

CFG = SystemConfig()
PERIOD_NS = 100_000_000
N_EXCHANGES = 101
PASSES = 15
RESULTS = Path(__file__).resolve().parent / "results" / "tracker.json"


def _recorded_sequence() -> dict[str, Any]:
    """The recorded real sequence (test/tracker/data/record_tracker_sequence.py)."""
    import importlib.util

    script = Path(__file__).resolve().parents[1] / "test" / "tracker" / "data" / "record_tracker_sequence.py"
    spec = importlib.util.spec_from_file_location("record_tracker_sequence", script)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.load_sequence()  # type: ignore[no-any-return]


def _pin_one_core() -> int | None:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        return cpus[-1]
    except (AttributeError, OSError):
        return None


def _lane(rng: np.random.Generator) -> list[tuple[int, PathSet, PathSet]]:
    out = []
    for k in range(N_EXCHANGES):
        stamp = (k + 1) * PERIOD_NS
        pos = np.array([1.6, -70.0 + 1.4 * k, 1.5])
        r_los = float(np.linalg.norm(pos - CFG.rsu_position))
        spurious = CFG.rsu_position + (r_los - 10.0) * np.array([0.7, 0.5, -0.5]) / np.linalg.norm([0.7, 0.5, -0.5])
        dl, ul = synthetic.path_sets(pos, CFG, stamp_ns=stamp, clock_bias_s=3e-7, extra=[
            synthetic.ExtraPath(synthetic.ground_image(pos), -0.5),
            synthetic.ExtraPath(tuple(spurious), 0.05),
        ])

        def jitter(p: PathSet) -> PathSet:
            n = len(p)
            ang = 0.0 if p.link is Link.DL else 1.0
            return PathSet(p.link, p.stamp_ns, p.delay_s + rng.normal(size=n) * 0.1e-9,
                           p.azimuth_rad + ang * rng.normal(size=n) * 0.01,
                           p.elevation_rad + ang * rng.normal(size=n) * 0.01,
                           p.gain * (1 + 0.05 * rng.normal(size=n)))

        out.append((stamp, jitter(dl), jitter(ul)))
    return out


BLOCKS = 7
QUALITY_RUNS = 40


def _endfire_lane(
    rng: np.random.Generator, k_crb: float, lateral_m: float
) -> list[tuple[int, np.ndarray, PathSet, PathSet]]:
    """LoS-only lane at x = lateral_m with CRB-distributed channel errors (times k_crb) drawn
    in (tau, u_x, u_z), the azimuth clipped to +-pi/2 where |u_x| > cos(el) (module docstring)."""
    out = []
    sigma2 = CFG.noise_variance_w
    native = np.array([[1.0, 0.0, 1.0]])
    for k in range(N_EXCHANGES):
        stamp = (k + 1) * PERIOD_NS
        pos = np.array([lateral_m, -70.0 + 1.4 * k, 1.5])
        dl, ul = synthetic.path_sets(pos, CFG, stamp_ns=stamp, clock_bias_s=3e-7)
        fim_u = model.fisher_information(ul.delay_s, ul.azimuth_rad, ul.elevation_rad, ul.gain, CFG, Link.UL, sigma2,
                                     angle_jacobian=native)
        cov_u = np.linalg.inv(fim_u[:3, :3] - fim_u[:3, 3:] @ np.linalg.solve(fim_u[3:, 3:], fim_u[3:, :3]))
        j_dl = model.single_path_information(float(dl.delay_s[0]), 0.0, 0.0, complex(dl.gain[0]), CFG, Link.DL,
                                            sigma2)
        d = rng.multivariate_normal(np.zeros(3), cov_u) * k_crb
        el0, az0 = float(ul.elevation_rad[0]), float(ul.azimuth_rad[0])
        el = float(np.arcsin(np.sin(el0) + d[2]))
        az = float(np.arcsin(np.clip((np.cos(el0) * np.sin(az0) + d[1]) / np.cos(el), -1.0, 1.0)))
        ul_hat = PathSet(Link.UL, stamp, ul.delay_s + d[0], [az], [el], ul.gain)
        dl_hat = PathSet(Link.DL, stamp, dl.delay_s + rng.normal() * k_crb / np.sqrt(j_dl[0, 0]), dl.azimuth_rad,
                         dl.elevation_rad, dl.gain)
        out.append((stamp, pos, dl_hat, ul_hat))
    return out


def _endfire_quality() -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    default_tol = E.ENDFIRE_EDGE_TOL
    for k_crb in (1.0, 3.0):
        for lateral in (1.6, 0.5):
            lanes = [_endfire_lane(np.random.default_rng(run), k_crb, lateral) for run in range(QUALITY_RUNS)]
            for handling, tol, extra in (("predicted-angles", default_tol, {}), ("plug-in", -1.0, {}),
                                         ("position-iterated", default_tol,
                                          {"eeclb_angles": "position", "relinearise_updates": 1})):
                E.ENDFIRE_EDGE_TOL = tol  # ablation switch (restored below)
                err, nees = [], []
                n_bnd = n_info = n_skip = 0
                for run, lane in enumerate(lanes):
                    rng = np.random.default_rng(1000 + run)
                    prior_mean = [lateral + rng.normal(), -70.0 + rng.normal(), rng.normal(), 14.0 + rng.normal()]
                    tracker = Tracker(CFG, TrackerParams(identification="gated", covariance_mode="eeclb-los",
                                                         prior_stamp_ns=0, prior_mean=prior_mean,
                                                         prior_covariance=np.eye(4), **extra))
                    for stamp, pos, dl, ul in lane:
                        step = tracker.step(stamp, dl, ul)
                        assert step.track is not None
                        n_bnd += int(E.on_endfire_boundary(float(ul.azimuth_rad[0]), float(ul.elevation_rad[0]),
                                                           tol=default_tol))  # counted with the rule on
                        n_info += int(step.update_form == "information")
                        n_skip += int(not step.updated)
                        e = step.track.state[:2] - pos[:2]
                        err.append(e)
                        nees.append(float(e @ np.linalg.solve(step.track.covariance[:2, :2], e)))
                E.ENDFIRE_EDGE_TOL = default_tol
                ea = np.array(err)
                n = ea.shape[0]
                out[f"k{k_crb:g}_x{lateral:g}m_{handling}"] = {
                    "boundary_fraction": n_bnd / n, "information_form_fraction": n_info / n,
                    "skipped_fraction": n_skip / n, "rmse_x_m": float(np.sqrt(np.mean(ea[:, 0] ** 2))),
                    "rmse_y_m": float(np.sqrt(np.mean(ea[:, 1] ** 2))),
                    "max_error_m": float(np.max(np.hypot(ea[:, 0], ea[:, 1]))), "mean_nees_2d": float(np.mean(nees)),
                }
    return out


def _stats(samples_ns: list[int], blocks: int = BLOCKS) -> dict[str, float]:
    """Median and p90 over all samples, and the smallest per-block median: the machine is
    shared, so a quiet block is the better estimate of the cost itself."""
    us = np.asarray(samples_ns, dtype=np.float64) / 1e3
    block_medians = [float(np.median(b)) for b in np.array_split(us, blocks) if b.size]
    return {"median_us": float(np.median(us)), "p90_us": float(np.percentile(us, 90)),
            "best_block_median_us": min(block_medians), "n": int(us.size)}


def _time_each(fn: Callable[[], Any], repeats: int) -> list[int]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        out.append(time.perf_counter_ns() - t0)
    return out


def main() -> None:
    cpu = _pin_one_core()
    rng = np.random.default_rng(5)
    lane = _lane(rng)
    prior = dict(prior_mean=[1.6, -70.0, 0.0, 14.0], prior_covariance=np.eye(4), prior_stamp_ns=0)
    results: dict[str, Any] = {}

    for mode in ("eeclb-los", "eeclb-nlos"):
        samples: list[int] = []
        for _ in range(PASSES):
            tracker = Tracker(CFG, TrackerParams(identification="gated", covariance_mode=mode, **prior))
            for stamp, dl, ul in lane:
                t0 = time.perf_counter_ns()
                tracker.step(stamp, dl, ul)
                samples.append(time.perf_counter_ns() - t0)
        results[f"step_{mode.replace('-', '_')}"] = _stats(samples, blocks=PASSES)

    # The same on the recorded real estimator outputs (test/tracker/data, 26 exchanges of study
    # run 1: bounce and spurious paths as the estimator delivers them, endfire at the start).
    seq = _recorded_sequence()
    for mode in ("eeclb-los", "eeclb-nlos"):
        samples = []
        for _ in range(PASSES * 4):
            tracker = Tracker(seq["cfg"], TrackerParams(
                identification="gated", covariance_mode=mode, antenna_height_m=seq["antenna_height_m"],
                prior_mean=seq["prior_mean"], prior_covariance=seq["prior_covariance"]))
            for k, stamp in enumerate(seq["stamps_ns"]):
                t0 = time.perf_counter_ns()
                tracker.step(stamp, seq["dl"][k], seq["ul"][k], exchange_index=k)
                samples.append(time.perf_counter_ns() - t0)
        results[f"step_{mode.replace('-', '_')}_recorded_run"] = _stats(samples, blocks=PASSES)

    # Components on one representative exchange (y = -30 m) with a converged-looking prediction.
    _, dl, ul = lane[28]
    m = np.array([1.65, -29.95, 0.0, 14.0])
    p = np.diag([0.05, 0.05, 0.1, 0.1])
    reps = 3000
    z = np.array([1.6, -30.0])
    results["predict_100ms_in_10ms_steps"] = _stats(_time_each(lambda: kalman.predict(m, p, 0.1, 0.1, 0.01), reps))
    results["gate_identify"] = _stats(_time_each(
        lambda: identify_los(dl, ul, method="gated", prediction=(m, p), cfg=CFG), reps))
    pos = np.array([m[0], m[1], 1.5])
    results["eeclb_los"] = _stats(_time_each(lambda: E.eeclb_detail(dl, ul, 0, 0, pos, CFG, mode="los"), reps))
    results["eeclb_nlos"] = _stats(_time_each(lambda: E.eeclb_detail(dl, ul, 0, 0, pos, CFG, mode="nlos"), reps))
    r = E.eeclb(dl, ul, 0, 0, pos, CFG)
    results["update_joseph"] = _stats(_time_each(lambda: kalman.update(m, p, z, r), reps))
    # The target metric itself: predict (10 ms steps) + gate + EECLB + Joseph update of one
    # exchange, in sequence, without the fix and the result types.
    m_prev = np.array([1.65, -31.35, 0.0, 14.0])

    def core_cycle(mode: str) -> None:
        m_pred, p_pred = kalman.predict(m_prev, p, 0.1, 0.1, 0.01)
        ident = identify_los(dl, ul, method="gated", prediction=(m_pred, p_pred), cfg=CFG)
        assert ident.dl_index is not None and ident.ul_index is not None
        at = np.array([m_pred[0], m_pred[1], 1.5])
        r_k = E.eeclb_detail(dl, ul, ident.dl_index, ident.ul_index, at, CFG, mode=mode).covariance_m2  # type: ignore[arg-type]
        kalman.update(m_pred, p_pred, z, r_k)

    results["core_predict_gate_eeclb_los_update"] = _stats(_time_each(lambda: core_cycle("los"), reps))
    results["core_predict_gate_eeclb_nlos_update"] = _stats(_time_each(lambda: core_cycle("nlos"), reps))
    results["reference_eeclb_los_shared_model"] = _stats(_time_each(
        lambda: eeclb_reference(dl, ul, 0, 0, pos, CFG, mode="los"), 500))
    results["reference_eeclb_nlos_shared_model"] = _stats(_time_each(
        lambda: eeclb_reference(dl, ul, 0, 0, pos, CFG, mode="nlos"), 500))

    # Near endfire: boundary azimuth (predicted angles), just below (information route), and
    # the information-form update with that Y.
    truth = np.array([1.6, -60.0, 1.5])
    dl_e, ul_e = synthetic.path_sets(truth, CFG)
    pred_e = truth + np.array([0.3, 0.2, 0.0])
    for name, az in (("eeclb_los_boundary_azimuth", np.pi / 2), ("eeclb_los_ill_conditioned", np.pi / 2 - 1e-6)):
        ul_b = PathSet(Link.UL, 0, ul_e.delay_s, [az], ul_e.elevation_rad, ul_e.gain)
        res = E.eeclb_detail(dl_e, ul_b, 0, 0, pred_e, CFG)
        assert res.well_posed and (res.information_form == (name == "eeclb_los_ill_conditioned"))
        results[name] = _stats(_time_each(lambda ul_b=ul_b: E.eeclb_detail(dl_e, ul_b, 0, 0, pred_e, CFG), reps))
    y_e = res.information_m2inv
    m_e = np.array([1.9, -59.8, 0.0, 14.0])
    results["update_information_rank1"] = _stats(_time_each(
        lambda: kalman.update_information(m_e, p, truth[:2], y_e), reps))
    results["update_information_full_rank"] = _stats(_time_each(
        lambda: kalman.update_information(m, p, z, np.linalg.inv(r)), reps))

    f, q = kalman.transition(0.1, 0.1, 0.01)
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.H = np.hstack([np.eye(2), np.zeros((2, 2))])
    kf.x, kf.P = m.copy(), p.copy()
    q_fp = Q_discrete_white_noise(dim=2, dt=0.1, var=0.01, block_size=2, order_by_dim=False)
    assert np.allclose(q_fp, kalman.step_matrices(0.1, 0.1)[1])

    def filterpy_cycle() -> None:
        kf.x, kf.P = m.copy(), p.copy()
        kf.predict(F=np.asarray(f), Q=np.asarray(q))
        kf.update(z, R=r)

    results["reference_filterpy_predict_update"] = _stats(_time_each(filterpy_cycle, reps))

    quality = _endfire_quality()

    meta = {
        "reference_workload_ms": reference_ms(),  # bench/machine_speed.py: this VM varies 2-3x
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpu_pinned": cpu,
        "passes": PASSES,
        "exchanges": N_EXCHANGES,
        "target_median_us": 100.0,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"meta": meta, "results": results, "endfire_lane": quality}, indent=2) + "\n")
    print(f"tracker benchmark (one core: cpu {cpu}; times in us)")
    print(f"{'item':40s} {'median':>9s} {'p90':>9s} {'best blk':>9s} {'n':>7s}")
    for name, st in results.items():
        print(f"{name:40s} {st['median_us']:9.1f} {st['p90_us']:9.1f} {st['best_block_median_us']:9.1f} {st['n']:7d}")
    print("\nendfire lane (gated EECLB-LOS, 40 runs; CRB errors x k, azimuth clipped at +-pi/2)")
    print(f"{'case':34s} {'bnd':>6s} {'info':>6s} {'skip':>6s} {'rmse_x':>7s} {'rmse_y':>7s} {'max':>6s} {'NEES':>6s}")
    for name, q_ in quality.items():
        print(f"{name:34s} {q_['boundary_fraction']:6.3f} {q_['information_form_fraction']:6.3f} "
              f"{q_['skipped_fraction']:6.3f} {q_['rmse_x_m']:7.3f} {q_['rmse_y_m']:7.4f} {q_['max_error_m']:6.2f} "
              f"{q_['mean_nees_2d']:6.2f}")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
