"""The paper's Monte Carlo study (Section V), on the core code alone (no ROS transport).

M runs over the same geometry (the ray tracing is done once); the channel noise and the
clock bias differ per run. Run ``i`` uses the simulator seed ``seed + i`` (the same seed a
``v2x-pipeline --seed`` run takes), and its tracker prior is the true initial state
perturbed by a draw from P_0 = diag(1 m^2, 1 m^2, 1 (m/s)^2, 1 (m/s)^2) (docs/conventions.md, "Tracking filter"),
drawn from ``default_rng([seed_i, PRIOR_STREAM])``.

Per run, pass 1 simulates every exchange, estimates both links once (the estimate does not
depend on the tracker) and runs the trackers whose covariance comes from the data:
EECLB-LOS and EECLB-NLOS, each with ``earliest`` and ``gated`` LoS identification (the paper's
methods: the gate takes the pair nearest the predicted range), and the shipped configuration
as its own row ``default`` (:data:`DEFAULT_METHOD`: the tracker section of the parameter file,
``StudyConfig.default_tracker``, with the study's prior in place of its first-fix start so that
every row starts from the same prior). The fixes that feed the MSE benchmarks are the
``earliest`` snapshot fixes (no gating) and the fixes chosen by the default tracker (gating;
:data:`SNAPSHOT_SOURCE`).
Between the passes the per-exchange error
second moment E[e e^T] over the runs gives BM1's R_k (non-stationary MSE) and its average over
exchanges and runs BM2's R (stationary MSE). Pass 2 runs BM1 and BM2; BM3 (snapshot) is the
fixes themselves and BM4 (dead reckoning) the prediction from the prior.

Everything is deterministic given the seed; the per-run results are cached on disk so that an
interrupted study resumes.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_channel_sim.core.scene import Scene
from v2x_channel_sim.core.simulate import RunSimulator, trace_trajectory
from v2x_estimator.core.estimator import ChannelEstimator, EstimatorParams
from v2x_estimator.core.warm import SequentialEstimator
from v2x_msgs_py.core import schema
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.core.geometry import rtt_range_m
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core.tracker import Tracker, TrackerParams

from ...errors import StudyError
from ...evaluation.core import metrics
from ...evaluation.core.bounds import BOUND_VARIANTS, PRIOR_COVARIANCE, lane_pcrb
from .codeversion import code_version

FloatArray = npt.NDArray[np.float64]

#: Stream id of the prior perturbation (kept apart from the simulator's streams).
PRIOR_STREAM = 7919


#: The settings a study takes from a parameter file or a sweep grid, per block: (schema, groups
#: taken (None: all), groups left out). The estimator's geometry comes from the scene; of the
#: tracker the study takes the motion model and the gate, and sets the rest per method.
STUDY_SETTING_GROUPS: dict[str, tuple[type, tuple[str, ...] | None, tuple[str, ...]]] = {
    "estimator": (EstimatorParams, None, ("geometry",)),
    "tracker": (TrackerParams, ("motion", "gate"), ()),
}


def los_range_tolerance_m(cfg: SystemConfig) -> float:
    """A fix is a correct LoS identification when its RTT range is within c / (2 W) of the
    true range (half the delay resolution; 8.67 m here), as ``v2x-score`` defines it."""
    return SPEED_OF_LIGHT_MPS / (2.0 * cfg.bandwidth_hz)


#: Method name -> tracker covariance mode (the paper's six).
METHODS: dict[str, str] = {
    "eeclb-los": "eeclb-los",
    "eeclb-nlos": "eeclb-nlos",
    "bm1-nonstationary-mse": "per-exchange",
    "bm2-stationary-mse": "fixed",
    "bm3-snapshot": "snapshot",
    "bm4-dead-reckoning": "dead-reckoning",
}
IDENTIFICATIONS: tuple[str, ...] = ("earliest", "gated")
#: The shipped configuration's row (summary.json names it under "default_method").
DEFAULT_METHOD = "default"
#: The paper's gate (its methods and benchmarks keep it): the pair nearest the predicted range,
#: the UL directions not folded modulo their period.
PAPER_GATE: dict[str, Any] = {"gate_selection": "nearest-range", "gate_aliases": False}
#: Whose fixes are "the" fixes of an identification (BM1/BM2's MSE, BM3, the LoS-range RMSE):
#: without gating the earliest pair (no tracker involved); with gating, the pairs the default
#: tracker (the shipped configuration, config/intersection.yaml) chose.
SNAPSHOT_SOURCE: dict[str, str] = {"earliest": "bm3-snapshot/earliest", "gated": DEFAULT_METHOD}


def prior_for_run(initial_state: npt.ArrayLike, run_seed: int) -> tuple[FloatArray, FloatArray]:
    """(m_0|0, P_0|0): the true initial state plus a draw from P_0 (docs/conventions.md, "Tracking filter")."""
    rng = np.random.default_rng([int(run_seed), PRIOR_STREAM])
    chol = np.linalg.cholesky(PRIOR_COVARIANCE)
    mean = np.asarray(initial_state, dtype=np.float64) + chol @ rng.standard_normal(4)
    return mean, PRIOR_COVARIANCE.copy()


# --------------------------------------------------------------------------- pass 1 data
@dataclass(frozen=True)
class RunEstimates:
    """What the simulator and the estimator give for one run (K exchanges)."""

    seed: int
    stamps_ns: npt.NDArray[np.int64]  # [K]
    truth_state: FloatArray  # [K, 4] x, y, vx, vy
    true_range_m: FloatArray  # [K] RSU reference point -> CRU antenna
    dl: tuple[PathSet, ...]
    ul: tuple[PathSet, ...]

    @property
    def n_exchanges(self) -> int:
        return int(self.stamps_ns.shape[0])


def estimate_run(
    scene: Scene,
    seed: int,
    estimator_params: EstimatorParams,
    *,
    traced: Any = None,
    max_exchanges: int | None = None,
    warm_start: bool = True,
    dl_params: EstimatorParams | None = None,
) -> RunEstimates:
    """Simulate one run and estimate both links at every exchange, warm-started as
    estimator_node does (:class:`~v2x_estimator.core.warm.SequentialEstimator`); the DL with
    ``dl_params`` (None: ``estimator_params``) and, when its ``joint_dl`` is on, with the same
    exchange's UL paths as side information, as the graph's estimator_dl runs it
    (docs/estimator.md, "Joint DL")."""
    cfg = scene.system
    sim = RunSimulator(scene, seed=seed, traced=traced)
    n = sim.n_exchanges if max_exchanges is None else min(sim.n_exchanges, max_exchanges)
    params = {Link.UL: estimator_params, Link.DL: estimator_params if dl_params is None else dl_params}
    est = {link: SequentialEstimator(ChannelEstimator(cfg, params[link]), warm_start=warm_start) for link in Link}
    joint_dl = params[Link.DL].joint_dl
    stamps, states, ranges = [], [], []
    out: dict[Link, list[PathSet]] = {Link.UL: [], Link.DL: []}
    rsu = cfg.rsu_position
    for k in range(n):
        ex = sim.exchange(k)
        ul = est[Link.UL].process(ex.ul).paths
        out[Link.UL].append(ul)
        out[Link.DL].append(est[Link.DL].process(ex.dl, ul if joint_dl else None).paths)
        t = ex.truth
        stamps.append(t.stamp_ns)
        states.append([t.position_m[0], t.position_m[1], t.velocity_mps[0], t.velocity_mps[1]])
        ranges.append(float(np.linalg.norm(t.position_m - rsu)))
    return RunEstimates(
        seed,
        np.array(stamps, dtype=np.int64),
        np.array(states, dtype=np.float64),
        np.array(ranges, dtype=np.float64),
        tuple(out[Link.DL]),
        tuple(out[Link.UL]),
    )


@dataclass(frozen=True)
class TrackOutcome:
    """One tracker over one run: per exchange [K] arrays (NaN where there is none)."""

    track_state: FloatArray  # [K, 4]
    track_cov_xy: FloatArray  # [K, 2, 2]
    fix_xy: FloatArray  # [K, 2]
    fix_cov: FloatArray  # [K, 2, 2]
    fix_range_m: FloatArray  # [K]
    updated: npt.NDArray[np.bool_]  # [K]
    nis: FloatArray  # [K] NIS of the 2-dof updates (NaN otherwise)


def track_run(cfg: SystemConfig, params: TrackerParams, run: RunEstimates) -> TrackOutcome:
    """Run one tracker configuration over a run's estimates (docs/conventions.md, "Tracking filter")."""
    tracker = Tracker(cfg, params)
    k_n = run.n_exchanges
    st = np.full((k_n, 4), np.nan)
    pc = np.full((k_n, 2, 2), np.nan)
    fx = np.full((k_n, 2), np.nan)
    fc = np.full((k_n, 2, 2), np.nan)
    fr = np.full(k_n, np.nan)
    up = np.zeros(k_n, dtype=bool)
    ni = np.full(k_n, np.nan)
    for k in range(k_n):
        step = tracker.step(int(run.stamps_ns[k]), run.dl[k], run.ul[k], exchange_index=k)
        if step.track is None:  # first-fix prior before its first fix: no state yet
            continue
        st[k] = step.track.state
        pc[k] = step.track.covariance[:2, :2]
        up[k] = step.track.updated
        if step.nis is not None and step.nis_dof == 2:  # information-form steps have fewer dof
            ni[k] = step.nis
        if step.fix is not None:
            fx[k] = step.fix.position_m[:2]
            fc[k] = step.fix.covariance_m2
            i, j = step.fix.dl_index, step.fix.ul_index
            fr[k] = rtt_range_m(float(run.dl[k].delay_s[i]), float(run.ul[k].delay_s[j]))
    return TrackOutcome(st, pc, fx, fc, fr, up, ni)


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class StudyConfig:
    runs: int = 100
    seed: int = 1
    max_exchanges: int | None = None
    estimator: dict[str, Any] = field(default_factory=dict)
    #: The DL estimator's settings (a parameter file's estimator_dl section); None: ``estimator``.
    estimator_dl: dict[str, Any] | None = None
    tracker: dict[str, Any] = field(default_factory=dict)
    #: The default row's TrackerParams (a parameter file's tracker section without its prior and
    #: antenna height, v2x-study); empty = the TrackerParams defaults with gated identification and
    #: the joint EECLB.
    default_tracker: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if int(self.runs) != self.runs or self.runs < 1:
            raise StudyError(f"runs={self.runs!r} must be an int >= 1")
        if self.max_exchanges is not None and self.max_exchanges < 2:
            raise StudyError(f"max_exchanges={self.max_exchanges!r} must be >= 2 or None")

    def key(self, scene: Scene) -> str:
        """Cache key of a run's results: a hash of everything that changes them but the seed
        and the number of runs (the scene, the resolved estimator settings, the tracker
        settings, the truncation) and of the code (:func:`.codeversion.code_version`)."""
        blob = json.dumps(
            {
                "scene": repr(scene),
                "max_exchanges": self.max_exchanges,
                "estimator": asdict(estimator_params(scene, self.estimator)),
                "estimator_dl": (None if self.estimator_dl is None
                                 else asdict(estimator_params(scene, self.estimator_dl))),
                "tracker": self.tracker,
                "default_tracker": self.default_tracker,
                "code": code_version(),
            },
            sort_keys=True,
            default=repr,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:20]

    @property
    def seeds(self) -> range:
        """Simulator seed of every run: ``seed + i``, i = 0..runs-1."""
        return range(self.seed, self.seed + self.runs)


def estimator_params(scene: Scene, overrides: dict[str, Any]) -> EstimatorParams:
    """Estimator settings with the scene's known heights (for the image-method bounce seed)."""
    kw: dict[str, Any] = {
        "ground_z_m": float(scene.ground_z_m),
        "rsu_height_m": float(scene.rsu_position_m[2] - scene.ground_z_m),
        "cru_height_m": antenna_height_m(scene) - float(scene.ground_z_m),
    }
    kw.update(overrides)
    return EstimatorParams(**kw)


def antenna_height_m(scene: Scene) -> float:
    """The known CRU antenna height of the 2-D problem: the trajectory's first height [m]."""
    return float(scene.build_trajectory().position_m(0)[2])


def tracker_params(
    base: dict[str, Any],
    scene: Scene,
    mode: str,
    identification: str,
    prior: tuple[FloatArray, FloatArray],
    **extra: Any,
) -> TrackerParams:
    fixed: dict[str, Any] = dict(
        identification=identification,
        covariance_mode=mode,
        prior="parameters",
        prior_mean=tuple(float(v) for v in prior[0]),
        prior_covariance=tuple(tuple(float(v) for v in row) for row in prior[1]),
        antenna_height_m=antenna_height_m(scene),
    )
    fixed.update(extra)
    return schema.build(TrackerParams, {k: v for k, v in base.items() if k not in fixed}, **fixed)


# --------------------------------------------------------------------------- pass 1 / pass 2 per run
PASS1 = (
    ("eeclb-los", "earliest"),
    ("eeclb-nlos", "earliest"),
    ("eeclb-los", "gated"),
    ("eeclb-nlos", "gated"),
    ("bm3-snapshot", "earliest"),
    ("bm4-dead-reckoning", "earliest"),
)



def default_params(cfg: StudyConfig, scene: Scene, prior: tuple[FloatArray, FloatArray]) -> TrackerParams:
    """The default row's tracker: the shipped settings (``cfg.default_tracker``) with the study's
    prior and the scene's antenna height."""
    kw: dict[str, Any] = {"identification": "gated", "covariance_mode": "eeclb-joint"}
    kw.update(cfg.default_tracker)
    mode, ident = kw.pop("covariance_mode"), kw.pop("identification")
    return tracker_params(kw, scene, mode, ident, prior)


def pass1(scene: Scene, cfg: StudyConfig, run_index: int, traced: Any) -> dict[str, Any]:
    """Estimate one run and run the data-driven trackers; returns plain arrays (cacheable)."""
    seed = cfg.seed + run_index
    est_params = estimator_params(scene, cfg.estimator)
    dl_params = None if cfg.estimator_dl is None else estimator_params(scene, cfg.estimator_dl)
    run = estimate_run(scene, seed, est_params, traced=traced, max_exchanges=cfg.max_exchanges, dl_params=dl_params)
    prior = prior_for_run(run.truth_state[0], seed)
    out: dict[str, Any] = {"run": run}
    for method, ident in PASS1:
        params = tracker_params(cfg.tracker, scene, METHODS[method], ident, prior, **PAPER_GATE)
        out[f"{method}/{ident}"] = track_run(scene.system, params, run)
    out[DEFAULT_METHOD] = track_run(scene.system, default_params(cfg, scene, prior), run)
    return out


def pass2(
    scene: Scene,
    cfg: StudyConfig,
    run: RunEstimates,
    r_per_exchange: dict[str, FloatArray],
    r_fixed: dict[str, FloatArray],
) -> dict[str, TrackOutcome]:
    """BM1 and BM2 for both identifications. Gated, they learn R from the default row's fixes
    and take the default row's gate (its selection rule and alias fold), so that the oracle R
    rides on the same pairs: with the paper's nearest-range rule BM1 itself lost lock in 2 of 100
    runs (the mixed pair at the lane start) and was no yardstick."""
    prior = prior_for_run(run.truth_state[0], run.seed)
    dflt = default_params(cfg, scene, prior)
    gates = {"earliest": PAPER_GATE,
             "gated": {"gate_selection": dflt.gate_selection, "gate_aliases": dflt.gate_aliases}}
    out: dict[str, TrackOutcome] = {}
    for ident in IDENTIFICATIONS:
        if r_per_exchange[ident] is None:  # no run had a fix: the MSE benchmarks are undefined (NaN)
            out[f"bm1-nonstationary-mse/{ident}"] = out[f"bm2-stationary-mse/{ident}"] = undefined_outcome(run)
            continue
        p1 = tracker_params(cfg.tracker, scene, "per-exchange", ident, prior,
                            per_exchange_covariance_m2=r_per_exchange[ident], **gates[ident])
        out[f"bm1-nonstationary-mse/{ident}"] = track_run(scene.system, p1, run)
        p2 = tracker_params(cfg.tracker, scene, "fixed", ident, prior, fixed_covariance_m2=r_fixed[ident],
                            **gates[ident])
        out[f"bm2-stationary-mse/{ident}"] = track_run(scene.system, p2, run)
    return out


def undefined_outcome(run: RunEstimates) -> TrackOutcome:
    """A method that cannot run on this data: NaN everywhere, never updated."""
    k_n = run.n_exchanges
    return TrackOutcome(
        track_state=np.full((k_n, 4), np.nan),
        track_cov_xy=np.full((k_n, 2, 2), np.nan),
        fix_xy=np.full((k_n, 2), np.nan),
        fix_cov=np.full((k_n, 2, 2), np.nan),
        fix_range_m=np.full(k_n, np.nan),
        updated=np.zeros(k_n, dtype=bool),
        nis=np.full(k_n, np.nan),
    )


def mse_covariances(fix_xy: FloatArray, truth_xy: FloatArray) -> tuple[FloatArray, FloatArray]:
    """BM1 R_k = E[e e^T] over the runs at each exchange [K, 2, 2], BM2 R = its average over
    every (run, exchange) [2, 2]; ``fix_xy``, ``truth_xy``: [M, K, 2] (NaN = no fix).

    An exchange with fewer than two fixes takes the stationary R (no MSE can be formed)."""
    err = fix_xy - truth_xy
    ok = np.all(np.isfinite(err), axis=2)  # [M, K]
    if not np.any(ok):
        raise StudyError("no exchange of any run produced a fix: the MSE benchmarks are undefined")
    outer = np.einsum("mki,mkj->mkij", np.where(ok[..., None], err, 0.0), np.where(ok[..., None], err, 0.0))
    r_fixed = outer.sum(axis=(0, 1)) / ok.sum()
    counts = ok.sum(axis=0)  # [K]
    r_k = np.where(counts[:, None, None] >= 2, outer.sum(axis=0) / np.maximum(counts, 1)[:, None, None], r_fixed)
    floor = 1e-6 * np.eye(2)  # an exchange where every run's fix was exact must stay invertible
    return r_k + floor, r_fixed + floor


# --------------------------------------------------------------------------- aggregation
#: "Lost lock": a run whose error exceeds this after LOCK_EXCHANGES exchanges [m].
LOCK_ERROR_M = 5.0
LOCK_EXCHANGES = 10
#: The RMSE/PCRB ratio summarised per method, and the factor of the "within" fraction.
WITHIN_FACTOR = 1.5


def bound_ratios(rmse_k: FloatArray, pcrb_m: dict[str, FloatArray]) -> dict[str, dict[str, float]]:
    """Per PCRB variant: median and p90 over the lane of RMSE_k / PCRB_k, and the fraction of
    positions with RMSE_k <= WITHIN_FACTOR x PCRB_k."""
    out = {}
    for variant, bound in pcrb_m.items():
        ratio = np.asarray(rmse_k) / np.asarray(bound)
        ok = np.isfinite(ratio)
        out[variant] = {"median": float(np.median(ratio[ok])) if ok.any() else math.nan,
                        "p90": float(np.percentile(ratio[ok], 90)) if ok.any() else math.nan,
                        "within": float(np.mean(np.where(ok, ratio, np.inf) <= WITHIN_FACTOR))}
    return out


def aggregate(
    runs: list[RunEstimates],
    outcomes: list[dict[str, TrackOutcome]],
    *,
    snapshot_keys: dict[str, str],
    los_tolerance_m: float,
    pcrb_m: dict[str, FloatArray] | None = None,
) -> dict[str, Any]:
    """Per-method, per-identification statistics (docs/conventions.md, "Evaluation"), with the
    worst run, the runs that lost lock and the RMSE / PCRB ratios (``pcrb_m``: variant -> [K])."""
    truth = np.stack([r.truth_state for r in runs])  # [M, K, 4]
    true_range = np.stack([r.true_range_m for r in runs])  # [M, K]
    m_runs, k_n = true_range.shape
    y = truth[0, :, 1]
    result: dict[str, Any] = {"y_m": y, "runs": m_runs, "exchanges": k_n, "methods": {}}
    keys = sorted(outcomes[0])
    for key in keys:
        oc = [o[key] for o in outcomes]
        est = np.stack([o.track_state for o in oc])
        err = np.hypot(est[..., 0] - truth[..., 0], est[..., 1] - truth[..., 1])  # [M, K]
        cov = np.stack([o.track_cov_xy for o in oc])
        e_xy = (est[..., :2] - truth[..., :2]).reshape(-1, 2)
        cov_flat = cov.reshape(-1, 2, 2)
        ok = np.all(np.isfinite(cov_flat.reshape(-1, 4)), axis=1)
        ok[ok] = np.linalg.det(cov_flat[ok]) > 0
        nees_all = np.full(e_xy.shape[0], np.nan)
        if np.any(ok):
            nees_all[ok] = metrics.nees(e_xy[ok], cov_flat[ok])
        nees_k = np.nanmean(nees_all.reshape(m_runs, k_n), axis=0)
        fix_range = np.stack([o.fix_range_m for o in oc])
        range_err = fix_range - true_range
        los_ok = np.abs(range_err) < los_tolerance_m
        updated = np.stack([o.updated for o in oc])
        nis = np.stack([o.nis for o in oc])
        with np.errstate(invalid="ignore"):
            rmse_k = np.sqrt(np.nanmean(err**2, axis=0))
            range_rmse_k = np.sqrt(np.nanmean(range_err**2, axis=0))
        with np.errstate(invalid="ignore"):
            worst = np.nanmax(np.where(np.isfinite(err), err, -np.inf), axis=1)  # [M]
            tail = err[:, LOCK_EXCHANGES:]  # empty for runs truncated to LOCK_EXCHANGES or fewer
            late = (np.nanmax(np.where(np.isfinite(tail), tail, -np.inf), axis=1) if tail.shape[1]
                    else np.full(m_runs, -np.inf))
        i_worst = int(np.argmax(worst))
        entry = {
            "worst_run": {"seed": int(runs[i_worst].seed), "max_error_m": float(worst[i_worst])},
            "runs_lost": [int(runs[i].seed) for i in np.flatnonzero(late > LOCK_ERROR_M)],
            "worst_after_lock": {"seed": int(runs[int(np.argmax(late))].seed), "max_error_m": float(np.max(late))},
            "rmse_along_lane_m": rmse_k,
            "range_rmse_along_lane_m": range_rmse_k,
            "nees_along_lane": nees_k,
            "errors_m": err.ravel(),
            "summary": metrics.summary(err.ravel()),
            "los_identification_rate": float(np.mean(los_ok)),
            "fraction_without_update": float(1.0 - np.mean(updated)),
            "range_rmse_m": metrics.rmse(range_err.ravel()),
            "average_nees": float(np.nanmean(nees_all)) if np.any(np.isfinite(nees_all)) else float("nan"),
            "average_nis": float(np.nanmean(nis)) if np.any(np.isfinite(nis)) else float("nan"),
            "nees_band_95": metrics.chi2_band(2, m_runs),
        }
        if pcrb_m is not None:
            entry["rmse_over_pcrb"] = bound_ratios(rmse_k, pcrb_m)
        result["methods"][key] = entry
    result["snapshot_keys"] = snapshot_keys
    if pcrb_m is not None:
        result["pcrb_m"] = {k: np.asarray(v) for k, v in pcrb_m.items()}
    if DEFAULT_METHOD in result["methods"]:
        result["default_method"] = DEFAULT_METHOD
        d = np.asarray(result["methods"][DEFAULT_METHOD]["rmse_along_lane_m"])
        result["default_vs_bm1"] = {
            ident: float(np.mean(d <= WITHIN_FACTOR * np.asarray(
                result["methods"][f"bm1-nonstationary-mse/{ident}"]["rmse_along_lane_m"])))
            for ident in IDENTIFICATIONS if f"bm1-nonstationary-mse/{ident}" in result["methods"]}
    return result


def mse_from_pass1(pass1_results: list[dict[str, Any]]) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
    """BM1's R_k and BM2's R per identification from every run's pass-1 result (the fixes of
    :data:`SNAPSHOT_SOURCE`; :func:`mse_covariances`); None for an identification under which
    no run produced a fix (a sweep cell can be that degenerate: BM1/BM2 are then NaN)."""
    truth_xy = np.stack([p["run"].truth_state[:, :2] for p in pass1_results])
    r_k: dict[str, Any] = {}
    r_fixed: dict[str, Any] = {}
    for ident, src in SNAPSHOT_SOURCE.items():
        fix_xy = np.stack([p[src].fix_xy for p in pass1_results])
        if not np.any(np.all(np.isfinite(fix_xy), axis=2)):
            r_k[ident] = r_fixed[ident] = None
            continue
        r_k[ident], r_fixed[ident] = mse_covariances(fix_xy, truth_xy)
    return r_k, r_fixed


def study_pcrb(scene: Scene, cfg: StudyConfig, traced: Any = None) -> dict[str, FloatArray]:
    """sqrt(trace) of the PCRB's position block along the (truncated) lane [K] [m] per variant
    (:func:`lane_pcrb` with the study's motion model)."""
    motion = {k: cfg.tracker[k] for k in ("sigma_a_mps2", "predict_step_s") if k in cfg.tracker}
    paths = trace_trajectory(scene) if traced is None else traced
    k_n = len(paths) if cfg.max_exchanges is None else min(len(paths), cfg.max_exchanges)
    return {v: lane_pcrb(scene, paths, variant=v, **motion)[:k_n] for v in BOUND_VARIANTS}


def combine(
    scene: Scene,
    pass1_results: list[dict[str, Any]],
    pass2_results: list[dict[str, TrackOutcome]],
    pcrb_m: dict[str, FloatArray] | None = None,
) -> tuple[list[RunEstimates], list[dict[str, TrackOutcome]], dict[str, Any]]:
    """Every run's outcomes of both passes and the aggregation (:func:`aggregate`; ``pcrb_m``:
    :func:`study_pcrb`)."""
    runs = [p["run"] for p in pass1_results]
    _, r_fixed = mse_from_pass1(pass1_results)
    snapshot_source = SNAPSHOT_SOURCE
    outcomes: list[dict[str, TrackOutcome]] = []
    for p1, p2 in zip(pass1_results, pass2_results, strict=True):
        merged = {k: v for k, v in p1.items() if k != "run"}
        merged.update(p2)
        # BM3 and BM4 under gating: the snapshot is the fixes the gated tracker chose; dead
        # reckoning uses no measurement, so it is the same in both.
        gated_fix = merged[SNAPSHOT_SOURCE["gated"]]
        merged["bm3-snapshot/gated"] = _snapshot_from_fixes(gated_fix)
        merged["bm4-dead-reckoning/gated"] = merged["bm4-dead-reckoning/earliest"]
        outcomes.append(merged)
    summary = aggregate(runs, outcomes, snapshot_keys=snapshot_source,
                        los_tolerance_m=los_range_tolerance_m(scene.system), pcrb_m=pcrb_m)
    summary["r_stationary_m2"] = {k: None if v is None else v.tolist() for k, v in r_fixed.items()}
    return runs, outcomes, summary


def without_errors(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary without the per-error arrays (``errors_m``), as summary.json holds it."""
    methods = {k: {n: v for n, v in e.items() if n != "errors_m"} for k, e in summary["methods"].items()}
    return {**summary, "methods": methods}


def run_study(
    scene: Scene,
    cfg: StudyConfig,
    *,
    engine: Any = None,
    cache_dir: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[RunEstimates], list[dict[str, TrackOutcome]], dict[str, Any]]:
    """Both passes and the aggregation on ``engine`` (default: this process; the task graph
    of :mod:`.engine`), with pass-1 and pass-2 results cached in ``cache_dir``."""
    from .engine import SerialEngine, StudyJob, run_studies

    done = run_studies(
        engine if engine is not None else SerialEngine(), [StudyJob(scene, cfg)], cache_dir=cache_dir, progress=progress
    )
    return done[0].runs, done[0].outcomes, done[0].summary


def _snapshot_from_fixes(o: TrackOutcome) -> TrackOutcome:
    state = np.full_like(o.track_state, np.nan)
    state[:, :2] = o.fix_xy
    return replace(o, track_state=state, track_cov_xy=o.fix_cov, updated=np.all(np.isfinite(o.fix_xy), axis=1))


# --------------------------------------------------------------------------- cache
def _pack_paths(paths: tuple[PathSet, ...]) -> dict[str, npt.NDArray[Any]]:
    return {
        "count": np.array([len(p) for p in paths], dtype=np.int64),
        "stamp": np.array([p.stamp_ns for p in paths], dtype=np.int64),
        "delay": np.concatenate([p.delay_s for p in paths]) if paths else np.zeros(0),
        "az": np.concatenate([p.azimuth_rad for p in paths]) if paths else np.zeros(0),
        "el": np.concatenate([p.elevation_rad for p in paths]) if paths else np.zeros(0),
        "gain": np.concatenate([p.gain for p in paths]) if paths else np.zeros(0, dtype=np.complex128),
    }


def _unpack_paths(link: Link, data: Any, prefix: str) -> tuple[PathSet, ...]:
    counts = data[f"{prefix}count"]
    edges = np.concatenate([[0], np.cumsum(counts)])
    return tuple(
        PathSet(
            link,
            int(data[f"{prefix}stamp"][i]),
            data[f"{prefix}delay"][a:b],
            data[f"{prefix}az"][a:b],
            data[f"{prefix}el"][a:b],
            data[f"{prefix}gain"][a:b],
        )
        for i, (a, b) in enumerate(itertools.pairwise(edges))
    )


def _save_npz(path: Path, arrays: dict[str, npt.NDArray[Any]]) -> None:
    """Write atomically (temporary file + rename) so an interrupted study never leaves a
    truncated cache entry behind. An interrupt (SIGINT/SIGTERM -> KeyboardInterrupt,
    v2x_bringup.study.cluster.interrupts) during the write removes the temporary file and stays a
    KeyboardInterrupt: zipfile's cleanup then raises a ValueError ("an open writing handle")
    that would otherwise replace it, and the CLI would exit 1 instead of 130."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    try:
        np.savez(tmp, **arrays)  # type: ignore[arg-type]
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if not isinstance(exc, KeyboardInterrupt) and isinstance(exc.__context__, KeyboardInterrupt):
            raise exc.__context__ from exc
        raise
    tmp.replace(path)


def _pack_outcomes(outcomes: dict[str, Any]) -> dict[str, npt.NDArray[Any]]:
    return {f"{key}:{name}": value for key, oc in outcomes.items() for name, value in asdict(oc).items()}


def _unpack_outcomes(data: Any) -> dict[str, TrackOutcome]:
    keys = sorted({name.rsplit(":", 1)[0] for name in data.files if ":" in name})
    return {key: TrackOutcome(**{n: data[f"{key}:{n}"] for n in TrackOutcome.__dataclass_fields__}) for key in keys}


def save_pass1(path: Path, result: dict[str, Any], *, compute_s: float = float("nan")) -> None:
    """One run's pass-1 result (estimates and the data-driven trackers) and the seconds it
    took, as ``.npz`` (:func:`load_pass1` reads it back bit-identical)."""
    run: RunEstimates = result["run"]
    arrays: dict[str, npt.NDArray[Any]] = {
        "seed": np.array(run.seed),
        "stamps": run.stamps_ns,
        "truth": run.truth_state,
        "range": run.true_range_m,
        "compute_s": np.array(compute_s),
    }
    for prefix, paths in (("dl_", run.dl), ("ul_", run.ul)):
        arrays.update({prefix + k: v for k, v in _pack_paths(paths).items()})
    arrays.update(_pack_outcomes({k: v for k, v in result.items() if k != "run"}))
    _save_npz(path, arrays)


def load_pass1(path: Path) -> tuple[dict[str, Any], float]:
    """(pass-1 result, seconds it took) from :func:`save_pass1`'s file."""
    with np.load(path) as data:
        run = RunEstimates(
            int(data["seed"]),
            data["stamps"],
            data["truth"],
            data["range"],
            _unpack_paths(Link.DL, data, "dl_"),
            _unpack_paths(Link.UL, data, "ul_"),
        )
        out: dict[str, Any] = {"run": run, **_unpack_outcomes(data)}
        return out, float(data["compute_s"])


def save_pass2(path: Path, outcomes: dict[str, TrackOutcome], *, compute_s: float = float("nan")) -> None:
    """One run's pass-2 outcomes (BM1, BM2) and the seconds they took, as ``.npz``."""
    _save_npz(path, {"compute_s": np.array(compute_s), **_pack_outcomes(outcomes)})


def load_pass2(path: Path) -> tuple[dict[str, TrackOutcome], float]:
    with np.load(path) as data:
        return _unpack_outcomes(data), float(data["compute_s"])
