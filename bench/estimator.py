"""Benchmark of the channel-parameter estimator (issue 4).

In one run:
1. RMSE / CRB of the LoS delay, azimuth and elevation (200 noise draws per case) of the three
   modes (ml, sa-cpd, periodogram) at 10, 30 and 70 m for 1-4 paths (LoS, ground bounce, walls)
   and for two resolvable paths (LoS + wall), on both links; the CRB is that of the TRUE model
   (all paths, gains as nuisance; v2x_msgs_py.core.model.crb). Also the order-selection rate
   and the per-call latency (median, p90; cold start).
2. A drive along the default lane (y = -70..70 m, 1.4 m steps; LoS + ground, + a wall echo for
   |y| > 38 m): UL + DL latency per exchange for ml with a cold start, a warm start from the
   previous exchange, and the node's extrapolated warm start; order selection along the drive.
3. The REAL chain lane: the ray-traced default scene of v2x_channel_sim (101 exchanges, seeds
   1-3, the study's estimator parameters), each link through
   v2x_estimator.core.warm.SequentialEstimator exactly as estimator_node runs it; UL and DL
   CPU time per call (median, mean, p90, max), model orders and the LoS errors vs the truth.
4. Input sequences (test/support/scenarios.py.sequence, 120 positions each): independent
   positions (LoS; LoS + a far echo; LoS + ground bounce) and the lane in order, UL through
   SequentialEstimator with the warm start on and off; RMSE/CRB of the LoS delay / azimuth /
   elevation (errors normalised per exchange by the CRB of the true model), how often the warm
   start was kept and why (start_reason); then all four back to back through one estimator.
5. UL latency through ROS (estimator_node as its own process, a probe publishing CSI and
   timing the paths): the ray-traced lane in order and the independent sequences.
6. The joint DL (docs/estimator.md, "Joint DL"): the DL LoS delay and the RTT range on the
   sequences of section 4, the DL alone and with the same exchange's UL paths, against the
   per-link bound, the joint model's bound and the two-step estimator's covariance.

Inputs are v2x_msgs_py.core.model.mu plus noise at the link budget (test/support/scenarios.py);
one BLAS thread. Latency is wall time (perf_counter) and, robust to other jobs on a shared
machine, the thread's CPU time (thread_time). Writes bench/results/estimator.json and prints
tables. Takes a few minutes.
Usage: python bench/estimator.py [--draws N] [--latency-only] [--sequences-only] [--joint-only]
(--latency-only reruns sections 2 and 3, --sequences-only section 4, and replaces them in an
existing JSON.)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np
from machine_speed import reference_ms  # bench/ is on sys.path when run as a script
from v2x_estimator.core import separable as sp
from v2x_estimator.core.estimator import ChannelEstimator, EstimationResult, EstimatorParams
from v2x_estimator.core.glrt import cell_distance
from v2x_estimator.core.warm import extrapolate
from v2x_msgs_py.core import model
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, SystemConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # the synthetic scenes (test fixtures)
from support import scenarios

RESULTS = Path(__file__).resolve().parent / "results" / "estimator.json"
DISTANCES_M = (10.0, 30.0, 70.0)
CASES: tuple[tuple[str, ...], ...] = (
    ("los",),
    ("los", "wall"),
    ("los", "ground"),
    ("los", "ground", "wall"),
    ("los", "ground", "wall", "wall2"),
)
MODES = ("ml", "sa-cpd", "periodogram")


def _los_index(res: EstimationResult, true: PathSet, geom: sp.Geometry) -> int | None:
    """Estimated path nearest (in resolution cells) to the true LoS, or None if there is none."""
    if res.model_order == 0:
        return None
    t = sp.from_azel(true.delay_s[:1], true.azimuth_rad[:1], true.elevation_rad[:1], geom)[0]
    e = sp.from_azel(res.paths.delay_s, res.paths.azimuth_rad, res.paths.elevation_rad, geom)
    return int(np.argmin([cell_distance(t, row, geom) for row in e]))


def _case(
    cfg: SystemConfig, mode: str, distance_m: float, kinds: tuple[str, ...], link: Link, draws: int
) -> dict[str, Any]:
    seed = [int(distance_m * 10), len(kinds), MODES.index(mode), 0 if link is Link.UL else 1, sum(map(len, kinds))]
    rng = np.random.default_rng(seed)
    scene = scenarios.scene(cfg, distance_m, kinds)
    true = scene.ul if link is Link.UL else scene.dl
    geom = sp.Geometry.from_config(cfg, link)
    est = ChannelEstimator(cfg, EstimatorParams(mode=mode))
    crb = model.crb(true.delay_s, true.azimuth_rad, true.elevation_rad, true.gain, cfg, link, cfg.noise_variance_w)
    crb_sd = {"delay_s": math.sqrt(crb[0, 0])}
    if link is Link.UL:
        crb_sd["azimuth_rad"] = math.sqrt(crb[1, 1])
        crb_sd["elevation_rad"] = math.sqrt(crb[2, 2])
        # Direction cosines u_x = cos el sin az, u_z = sin el (what the array measures; near
        # endfire az is a strongly nonlinear function of them): CRB_u = T CRB_(az,el) T^T.
        az0, el0 = float(true.azimuth_rad[0]), float(true.elevation_rad[0])
        t = np.array([[math.cos(el0) * math.cos(az0), -math.sin(el0) * math.sin(az0)], [0.0, math.cos(el0)]])
        crb_u = t @ crb[1:3, 1:3] @ t.T
        crb_sd["u_x"] = math.sqrt(crb_u[0, 0])
        crb_sd["u_z"] = math.sqrt(crb_u[1, 1])
    errs: dict[str, list[float]] = {k: [] for k in crb_sd}
    orders: list[int] = []
    lat: list[float] = []
    cpu: list[float] = []
    missed = 0
    for _ in range(draws):
        obs = scenarios.observe(cfg, true, rng)
        t0, c0 = time.perf_counter(), time.thread_time()
        res = est.estimate(obs)
        lat.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        orders.append(res.model_order)
        j = _los_index(res, true, geom)
        if j is None:
            missed += 1
            continue
        errs["delay_s"].append(res.paths.delay_s[j] - true.delay_s[0])
        if link is Link.UL:
            az, el = res.paths.azimuth_rad[j], res.paths.elevation_rad[j]
            errs["azimuth_rad"].append(az - true.azimuth_rad[0])
            errs["elevation_rad"].append(el - true.elevation_rad[0])
            u_true = sp.from_azel(true.delay_s[:1], true.azimuth_rad[:1], true.elevation_rad[:1], geom)[0]
            errs["u_x"].append(math.cos(el) * math.sin(az) - u_true[1])
            errs["u_z"].append(math.sin(el) - u_true[2])
    rmse = {k: (math.sqrt(float(np.mean(np.square(v)))) if v else math.nan) for k, v in errs.items()}
    lat_ms = np.array(lat) * 1e3
    return {
        "mode": mode,
        "distance_m": distance_m,
        "paths": list(kinds),
        "link": link.value,
        "draws": draws,
        "order_correct_rate": float(np.mean(np.array(orders) == len(kinds))),
        "order_histogram": np.bincount(orders, minlength=8).tolist(),
        "los_missed": missed,
        "rmse": rmse,
        "crb_sd": crb_sd,
        "rmse_over_crb": {k: rmse[k] / crb_sd[k] for k in crb_sd},
        "latency_ms": {"median": float(np.median(lat_ms)), "p90": float(np.percentile(lat_ms, 90))},
        "cpu_ms": {"median": float(np.median(cpu)) * 1e3, "p90": float(np.percentile(cpu, 90)) * 1e3},
    }


def _drive(cfg: SystemConfig, repeats: int = 3) -> dict[str, Any]:
    """UL + DL latency per exchange along the lane: cold, warm (previous) and extrapolated.

    Each kind is a separate pass over the whole drive (as one node would run), so that the
    cold starts of one kind do not evict the caches of another; each pass is repeated and the
    one with the lowest median CPU time is kept (best of ``repeats``: the machine is shared).
    The estimates are deterministic, so the repeats differ only in timing.
    """
    rng = np.random.default_rng(2024)
    ys = np.arange(-70.0, 70.0 + 1e-9, 1.4)
    drive: list[tuple[tuple[str, ...], dict[Link, Any]]] = []
    for k, y in enumerate(ys):
        kinds = ("los", "ground", "wall") if abs(y) > 38.0 else ("los", "ground")
        # scene() puts the CRU at y = -distance; y > 0 mirrors the geometry (u_x changes sign).
        scene = scenarios.scene(cfg, -y, kinds, stamp_ns=k * 100_000_000)
        drive.append(
            (kinds, {Link.UL: scenarios.observe(cfg, scene.ul, rng), Link.DL: scenarios.observe(cfg, scene.dl, rng)})
        )
    out: dict[str, Any] = {"exchanges": len(ys)}
    for kind, rep in ((k, r) for k in ("cold", "warm", "warm_extrapolated") for r in range(repeats)):
        est = ChannelEstimator(cfg)
        last: dict[Link, PathSet | None] = {Link.UL: None, Link.DL: None}
        older: dict[Link, PathSet | None] = {Link.UL: None, Link.DL: None}
        wall: list[float] = []
        cpu: list[float] = []
        correct: list[bool] = []
        for kinds, obs in drive:
            total = total_cpu = 0.0
            ok = True
            for link in (Link.UL, Link.DL):
                warm: PathSet | None = None
                if kind == "warm":
                    warm = last[link]
                elif kind == "warm_extrapolated":
                    warm = extrapolate(older[link], last[link], obs[link].stamp_ns, bandwidth_hz=cfg.bandwidth_hz)
                t0, c0 = time.perf_counter(), time.thread_time()
                res = est.estimate(obs[link], warm_start=warm)
                total += time.perf_counter() - t0
                total_cpu += time.thread_time() - c0
                older[link], last[link] = last[link], res.paths
                if link is Link.UL:
                    ok = res.model_order == len(kinds)
            wall.append(total)
            cpu.append(total_cpu)
            correct.append(ok)
        ms = np.array(wall[1:]) * 1e3  # the first exchange of a warm run is a cold start
        cpu_ms = np.array(cpu[1:]) * 1e3
        if kind in out and out[kind]["ul_plus_dl_cpu_ms_median"] <= float(np.median(cpu_ms)):
            continue
        out[kind] = {
            "repeat": rep,
            "ul_plus_dl_ms_median": float(np.median(ms)),
            "ul_plus_dl_ms_p90": float(np.percentile(ms, 90)),
            "ul_plus_dl_cpu_ms_median": float(np.median(cpu_ms)),
            "ul_plus_dl_cpu_ms_p90": float(np.percentile(cpu_ms, 90)),
            "ul_order_correct_rate": float(np.mean(correct)),
        }
    return out


def _lane(seeds: tuple[int, ...] = (1, 2, 3), repeats: int = 3) -> dict[str, Any]:
    """Section 3: the ray-traced default lane through SequentialEstimator, per link.

    Each (seed, link) pass is repeated ``repeats`` times and the per-call minimum CPU time is
    kept (the estimates are deterministic; the machine is shared). LoS errors: the estimated
    path nearest (in resolution cells) to the earliest true path.
    """
    from v2x_bringup.study.core.study import estimator_params
    from v2x_channel_sim.core.scene import default_scene
    from v2x_channel_sim.core.simulate import RunSimulator, trace_trajectory
    from v2x_estimator.core.warm import SequentialEstimator

    sc = default_scene()
    traced = trace_trajectory(sc)
    params = estimator_params(sc, {})
    cpu: dict[str, list[float]] = {"ul": [], "dl": []}
    orders: dict[str, list[int]] = {"ul": [], "dl": []}
    errs: dict[str, list[list[float]]] = {"ul": [], "dl": []}
    n_exchanges = 0
    for seed in seeds:
        sim = RunSimulator(sc, seed=seed, traced=traced)
        exs = [sim.exchange(k) for k in range(len(traced))]
        n_exchanges = len(exs)
        for link in ("ul", "dl"):
            geom = sp.Geometry.from_config(sc.system, Link(link))
            best: list[float] = []
            for _ in range(repeats):
                seq = SequentialEstimator(ChannelEstimator(sc.system, params))
                times: list[float] = []
                results = []
                for ex in exs:
                    c0 = time.thread_time()
                    res = seq.process(getattr(ex, link))
                    times.append(time.thread_time() - c0)
                    results.append(res)
                best = times if not best else [min(a, b) for a, b in zip(best, times, strict=True)]
            cpu[link].extend(best)
            for ex, res in zip(exs, results, strict=True):
                true = getattr(ex, f"{link}_paths")
                orders[link].append(res.model_order)
                i0 = int(np.argmin(true.delay_s))
                j = _los_index(res, true.subset(np.array([i0])), geom)
                if j is None:
                    errs[link].append([math.nan] * 3)
                    continue
                errs[link].append(
                    [
                        float(res.paths.delay_s[j] - true.delay_s[i0]),
                        float(res.paths.azimuth_rad[j] - true.azimuth_rad[i0]),
                        float(res.paths.elevation_rad[j] - true.elevation_rad[i0]),
                    ]
                )
    out: dict[str, Any] = {"seeds": list(seeds), "exchanges_per_seed": n_exchanges, "repeats": repeats}
    for link in ("ul", "dl"):
        ms = np.array(cpu[link]) * 1e3
        e = np.array(errs[link])
        rmse = np.sqrt(np.nanmean(np.square(e), axis=0))
        out[link] = {
            "cpu_ms": {
                "median": float(np.median(ms)),
                "mean": float(np.mean(ms)),
                "p90": float(np.percentile(ms, 90)),
                "max": float(np.max(ms)),
            },
            "order_histogram": np.bincount(orders[link], minlength=8).tolist(),
            "los_rmse": {"delay_s": float(rmse[0]), "azimuth_rad": float(rmse[1]), "elevation_rad": float(rmse[2])},
            "los_median_abs_error": {
                "delay_s": float(np.nanmedian(np.abs(e[:, 0]))),
                "azimuth_rad": float(np.nanmedian(np.abs(e[:, 1]))),
                "elevation_rad": float(np.nanmedian(np.abs(e[:, 2]))),
            },
        }
    ul, dl = np.array(cpu["ul"]) * 1e3, np.array(cpu["dl"]) * 1e3
    out["ul_plus_dl_cpu_ms"] = {"median": float(np.median(ul + dl)), "mean": float(np.mean(ul + dl))}
    return out


def _reason_kind(reason: str) -> str:
    """A start reason without its numbers (for counting)."""
    return re.sub(r"\s+", " ", re.sub(r"[-+]?[0-9][0-9.e+-]*|\([^)]*\)", "", reason)).strip()


def _sequence_run(
    cfg: SystemConfig,
    truths: list[PathSet],
    rng: np.random.Generator,
    *,
    warm_start: bool,
    segments: dict[str, slice] | None = None,
) -> dict[str, Any]:
    """One pass of a sequence through SequentialEstimator (as estimator_node runs it): the UL
    LoS errors normalised by the CRB of the true model (z = error / CRB sd per exchange),
    RMSE/CRB = sqrt(mean z^2), per segment of the sequence (default: all of it)."""
    from v2x_estimator.core.warm import SequentialEstimator

    geom = sp.Geometry.from_config(cfg, Link.UL)
    seq = SequentialEstimator(ChannelEstimator(cfg), warm_start=warm_start)
    z: list[list[float]] = []
    cpu: list[float] = []
    warm: list[bool] = []
    reasons: list[str] = []
    for k, true in enumerate(truths):
        obs = scenarios.observe(cfg, true, rng)
        obs = ChannelObservation(obs.link, k * scenarios.SEQUENCE_STEP_NS, obs.data)
        c0 = time.thread_time()
        res = seq.process(obs)
        cpu.append(time.thread_time() - c0)
        warm.append(bool(res.warm_started))
        reasons.append(_reason_kind(res.start_reason))
        crb = model.crb(
            true.delay_s, true.azimuth_rad, true.elevation_rad, true.gain, cfg, Link.UL, cfg.noise_variance_w
        )
        sd = np.sqrt(np.diag(crb)[:3])
        j = _los_index(res, true, geom)
        if j is None:
            z.append([math.inf] * 3)
            continue
        err = (
            res.paths.delay_s[j] - true.delay_s[0],
            res.paths.azimuth_rad[j] - true.azimuth_rad[0],
            res.paths.elevation_rad[j] - true.elevation_rad[0],
        )
        z.append([float(e / s) for e, s in zip(err, sd, strict=True)])
    za = np.array(z)
    names = ("delay_s", "azimuth_rad", "elevation_rad")
    out: dict[str, Any] = {}
    for name, sl in (segments or {"all": slice(None)}).items():
        zs = za[sl]
        counts: dict[str, int] = {}
        for r in reasons[sl]:
            counts[r] = counts.get(r, 0) + 1
        out[name] = {
            "rmse_over_crb": dict(zip(names, np.sqrt(np.mean(zs**2, axis=0)).tolist(), strict=True)),
            "max_abs_z": dict(zip(names, np.max(np.abs(zs), axis=0).tolist(), strict=True)),
            "exchanges": int(zs.shape[0]),
            "warm_started": int(np.sum(warm[sl])),
            "start_reasons": counts,
            "cpu_ms": {"median": float(np.median(cpu[sl])) * 1e3, "mean": float(np.mean(cpu[sl])) * 1e3},
        }
    return out


def _sequences(cfg: SystemConfig, n_positions: int = 120, seed: int = 11) -> dict[str, Any]:
    """Section 4: independent input sequences and the lane, warm start on and off (UL, through
    SequentialEstimator with the default parameters); then all of them back to back through
    one estimator (a node serving mixed traffic), per segment."""
    truths = {
        case: scenarios.sequence(cfg, case, n_positions, np.random.default_rng([seed, c]))
        for c, case in enumerate(scenarios.SEQUENCE_CASES)
    }
    out: dict[str, Any] = {"n_positions": n_positions, "seed": seed, "cases": {}}
    for c, case in enumerate(scenarios.SEQUENCE_CASES):
        out["cases"][case] = {
            label: _sequence_run(cfg, truths[case], np.random.default_rng([seed, c, 1]), warm_start=on)["all"]
            for label, on in (("warm", True), ("cold", False))
        }
    chained: list[PathSet] = []
    segments: dict[str, slice] = {}
    for case in scenarios.SEQUENCE_CASES:
        segments[case] = slice(len(chained), len(chained) + len(truths[case]))
        chained.extend(truths[case])
    out["chained_warm"] = _sequence_run(
        cfg, chained, np.random.default_rng([seed, 99]), warm_start=True, segments=segments
    )
    return out


def _joint_sequences(cfg: SystemConfig, n_positions: int = 120, seed: int = 11) -> dict[str, Any]:
    """Section 6: the DL and the RTT range on the input sequences of section 4, the DL alone and
    jointly with the same exchange's UL paths (docs/estimator.md, "Joint DL"). The DL truth is
    the UL's paths with tau_DL = tau_UL + s, s = 2 b with a clock bias b ~ N(0, (100 ns)^2) drawn
    per exchange, the same gains. Both links through SequentialEstimator (warm start on, as
    estimator_node runs them). Errors of the LoS (the estimated path nearest the true LoS):
    the DL delay and the RTT range r = c (tau_DL + tau_UL) / 2, normalised per exchange by three
    bounds at the true paths: the per-link model (every path's delay and gain free on each link,
    model.crb), the joint model's bound (both links one model, v2x_tracker.core.nuisance.
    joint_los_covariance two_step=False) and the two-step estimator's covariance (two_step=True,
    the EECLB of eeclb-joint)."""
    from v2x_estimator.core.warm import SequentialEstimator
    from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS as C
    from v2x_msgs_py.core.reciprocity import find_tie, tied_paths
    from v2x_tracker.core.nuisance import joint_los_covariance

    period = 1.0 / cfg.subcarrier_spacing_hz
    geom_dl = sp.Geometry.from_config(cfg, Link.DL)
    out: dict[str, Any] = {"n_positions": n_positions, "seed": seed, "cases": {}}
    for c_i, case in enumerate(scenarios.SEQUENCE_CASES):
        truths = scenarios.sequence(cfg, case, n_positions, np.random.default_rng([seed, c_i]))
        rng = np.random.default_rng([seed, c_i, 6])
        est = ChannelEstimator(cfg)
        seq = {"ul": SequentialEstimator(est), "dl": SequentialEstimator(est), "joint": SequentialEstimator(est)}
        rows: dict[str, list[list[float]]] = {"dl": [], "joint": []}
        bounds: list[list[float]] = []
        metres: dict[str, list[list[float]]] = {"dl": [], "joint": []}
        joint_kept = 0
        for ul_true in truths:
            s = 2.0 * float(rng.normal(0.0, 1e-7))
            dl_true = tied_paths(ul_true, s, 1.0, [], [], period)
            ul_res = seq["ul"].process(scenarios.observe(cfg, ul_true, rng))
            obs_dl = scenarios.observe(cfg, dl_true, rng)
            plain = seq["dl"].process(obs_dl)
            joint = seq["joint"].process(obs_dl, ul_res.paths)
            joint_kept += int(joint.joint)
            tie = find_tie(dl_true, ul_true, period, cfg.bandwidth_hz)
            assert tie is not None
            j0 = int(tie.dl_of_ul[0])
            sd = []
            crb_dl = model.crb(dl_true.delay_s, dl_true.azimuth_rad, dl_true.elevation_rad, dl_true.gain, cfg, Link.DL,
                               cfg.noise_variance_w)
            crb_ul = model.crb(ul_true.delay_s, ul_true.azimuth_rad, ul_true.elevation_rad, ul_true.gain, cfg, Link.UL,
                               cfg.noise_variance_w)
            var_dl = crb_dl[3 * j0, 3 * j0]
            sd_per_link = (math.sqrt(var_dl), 0.5 * C * math.sqrt(var_dl + crb_ul[0, 0]))
            sd.extend(sd_per_link)
            for two_step in (False, True):
                cov = joint_los_covariance(dl_true, j0, ul_true, 0, tie, cfg, cfg.noise_variance_w, two_step=two_step)
                r = np.array([0.5 * C, 0.5 * C, 0.0, 0.0])
                sd.extend([math.sqrt(cov[0, 0]), math.sqrt(float(r @ cov @ r))])
            bounds.append(sd)
            u_ix = _los_index(ul_res, ul_true, sp.Geometry.from_config(cfg, Link.UL))
            for name, res in (("dl", plain), ("joint", joint)):
                d_ix = _los_index(res, dl_true, geom_dl) if res.model_order else None
                if d_ix is None or u_ix is None:
                    rows[name].append([math.inf, math.inf])
                    metres[name].append([math.inf, math.inf])
                    continue
                e_dl = float(res.paths.delay_s[d_ix] - dl_true.delay_s[j0])
                e_r = 0.5 * C * (e_dl + float(ul_res.paths.delay_s[u_ix] - ul_true.delay_s[0]))
                rows[name].append([e_dl, e_r])
                metres[name].append([C * e_dl, e_r])
        b = np.array(bounds)  # [K, 6]: per-link (dl, r), joint (dl, r), two-step (dl, r)
        case_out: dict[str, Any] = {"joint_kept": joint_kept, "exchanges": len(truths),
                                    "bound_median_m": {
                                        f"{kind}_{q}": float(np.median(b[:, 2 * i + j]) * (C if j == 0 else 1.0))
                                        for i, kind in enumerate(("per_link", "joint", "two_step"))
                                        for j, q in enumerate(("dl_delay", "rtt_range"))}}
        for name in ("dl", "joint"):
            e = np.array(rows[name])
            m_arr = np.abs(np.array(metres[name]))
            ratios = {}
            for i, kind in enumerate(("per_link", "joint", "two_step")):
                z = e / b[:, 2 * i:2 * i + 2]
                ratios[kind] = {"dl_delay": float(np.sqrt(np.mean(z[:, 0] ** 2))),
                                "rtt_range": float(np.sqrt(np.mean(z[:, 1] ** 2)))}
            case_out[name] = {"rmse_over_bound": ratios,
                              "median_abs_m": {"dl_delay": float(np.median(m_arr[:, 0])),
                                               "rtt_range": float(np.median(m_arr[:, 1]))},
                              "p90_abs_m": {"dl_delay": float(np.percentile(m_arr[:, 0], 90)),
                                            "rtt_range": float(np.percentile(m_arr[:, 1], 90))},
                              "rmse_m": {"dl_delay": float(np.sqrt(np.mean(m_arr[:, 0] ** 2))),
                                         "rtt_range": float(np.sqrt(np.mean(m_arr[:, 1] ** 2)))}}
        out["cases"][case] = case_out
    return out


def _print_joint(jnt: dict[str, Any]) -> None:
    for case, r in jnt["cases"].items():
        for name in ("dl", "joint"):
            q = r[name]["rmse_over_bound"]
            print(f"joint {case:13s} {name:5s} RTT range RMSE / bound: per-link {q['per_link']['rtt_range']:6.2f}"
                  f" joint {q['joint']['rtt_range']:6.2f} two-step {q['two_step']['rtt_range']:6.2f}"
                  f" | DL delay / joint bound {q['joint']['dl_delay']:6.2f} | RTT range median"
                  f" {r[name]['median_abs_m']['rtt_range']:.4f} p90 {r[name]['p90_abs_m']['rtt_range']:.4f} m"
                  f" (joint kept {r['joint_kept']}/{r['exchanges']})")


def _print_sequences(seq: dict[str, Any]) -> None:
    rows = [(case, label, r) for case, runs in seq["cases"].items() for label, r in runs.items()]
    rows += [(case, "chained", r) for case, r in seq["chained_warm"].items()]
    for case, label, r in rows:
        q = r["rmse_over_crb"]
        print(
            f"sequence {case:13s} {label:7s} RMSE/CRB tau {q['delay_s']:6.2f} az {q['azimuth_rad']:6.2f}"
            f" el {q['elevation_rad']:6.2f}  warm {r['warm_started']:3d}/{r['exchanges']}"
            f"  CPU {r['cpu_ms']['median']:6.2f}/{r['cpu_ms']['mean']:6.2f} ms  {r['start_reasons']}",
            flush=True,
        )


def _speed(seeds: tuple[int, ...] = (1, 2), cold_every: int = 4, repeats: int = 3) -> dict[str, Any]:
    """CPU per exchange on the ray-traced default lane (UL + DL, warm, through
    SequentialEstimator as the node runs it) and per cold UL call (every ``cold_every``-th
    exchange, ChannelEstimator.estimate without a warm start), with the reference workload
    measured before and after. Each pass is repeated ``repeats`` times and the per-call
    minimum kept (the estimates are deterministic; the machine is shared). Runs against
    whatever packages are importable, so that an older tree can be timed with the same code
    (``PYTHONPATH=<tree>/src/... python bench/estimator.py --speed-only``, alternated with
    the current tree)."""
    from v2x_bringup.study.core.study import estimator_params
    from v2x_channel_sim.core.scene import default_scene
    from v2x_channel_sim.core.simulate import RunSimulator, trace_trajectory
    from v2x_estimator.core.warm import SequentialEstimator

    ref0 = reference_ms()
    sc = default_scene()
    traced = trace_trajectory(sc)
    params = estimator_params(sc, {})
    ChannelEstimator(sc.system, params).estimate(RunSimulator(sc, seed=0, traced=traced).exchange(0).ul)  # warm-up
    link_ms: dict[str, list[float]] = {"ul": [], "dl": []}
    cold: list[float] = []
    for seed in seeds:
        sim = RunSimulator(sc, seed=seed, traced=traced)
        exs = [sim.exchange(k) for k in range(sim.n_exchanges)]
        for link in ("ul", "dl"):
            best: list[float] = []
            for _ in range(repeats):
                seq = SequentialEstimator(ChannelEstimator(sc.system, params))
                times = []
                for ex in exs:
                    c0 = time.thread_time()
                    seq.process(getattr(ex, link))
                    times.append(1e3 * (time.thread_time() - c0))
                best = times if not best else [min(x, y) for x, y in zip(best, times, strict=True)]
            link_ms[link].extend(best)
        est = ChannelEstimator(sc.system, params)
        best = []
        for _ in range(repeats):
            times = []
            for ex in exs[::cold_every]:
                c0 = time.thread_time()
                est.estimate(ex.ul)
                times.append(1e3 * (time.thread_time() - c0))
            best = times if not best else [min(x, y) for x, y in zip(best, times, strict=True)]
        cold.extend(best)

    def stats(v: list[float]) -> dict[str, float]:
        a = np.array(v)
        return {"median": float(np.median(a)), "mean": float(np.mean(a)), "p90": float(np.percentile(a, 90))}

    per_exchange = [u + d for u, d in zip(link_ms["ul"], link_ms["dl"], strict=True)]
    return {
        "seeds": list(seeds),
        "repeats": repeats,
        "ul_plus_dl_warm_cpu_ms": stats(per_exchange),
        "ul_warm_cpu_ms": stats(link_ms["ul"]),
        "dl_warm_cpu_ms": stats(link_ms["dl"]),
        "cold_ul_cpu_ms": stats(cold),
        "reference_workload_ms": {"start": ref0, "end": reference_ms()},
    }


def _ros_latency(n_positions: int = 40, seed: int = 11) -> dict[str, Any]:
    """Section 5: UL latency through ROS. ``estimator_node`` (UL, default parameters) runs as
    its own process; a probe in this process publishes each observation on /v2x/rsu/csi and
    takes the time until the paths with its stamp arrive on /v2x/rsu/paths (the next
    observation is sent then). Cases: the ray-traced default lane in order (seed 1) and the
    independent sequences of section 4 (their first ``n_positions``); 10 s of stamp gap
    between cases (the node starts each case cold). Wall time, median / p90 per case."""
    import subprocess
    import sys

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image, PointCloud2
    from v2x_channel_sim.core.scene import default_scene
    from v2x_channel_sim.core.simulate import RunSimulator
    from v2x_msgs_py.conversions import diagnostics_from_ros, observation_to_ros, stamp_from_ros

    from v2x_msgs_py import qos

    cfg = SystemConfig()
    cases: dict[str, list[ChannelObservation]] = {}
    sim = RunSimulator(default_scene(), seed=1)
    cases["lane (ray-traced, in order)"] = [sim.exchange(k).ul for k in range(sim.n_exchanges)]
    for c, case in enumerate(scenarios.SEQUENCE_CASES):
        if case == "lane":
            continue
        truths = scenarios.sequence(cfg, case, n_positions, np.random.default_rng([seed, c]))
        rng = np.random.default_rng([seed, c, 1])
        cases[case] = [scenarios.observe(cfg, t, rng) for t in truths]
    exe = Path(sys.executable).with_name("estimator_node")
    node_proc = subprocess.Popen(
        [str(exe), "--ros-args", "-r", "csi:=/v2x/rsu/csi", "-r", "paths:=/v2x/rsu/paths", "-p", "link:=ul"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_estimator_probe", context=context)
    got: dict[int, float] = {}
    inside: dict[int, float] = {}

    def on_paths(msg: Any) -> None:
        got[stamp_from_ros(msg.header.stamp)] = time.perf_counter()

    def on_diag(msg: Any) -> None:
        stamp, reports = diagnostics_from_ros(msg)
        for r in reports:
            if r.name.startswith("estimator") and r.value("latency_ms"):
                inside[stamp] = float(r.value("latency_ms") or "nan")

    pub = node.create_publisher(Image, "/v2x/rsu/csi", qos.DATA)
    node.create_subscription(PointCloud2, "/v2x/rsu/paths", on_paths, qos.DATA)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos.DATA)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    out: dict[str, Any] = {}
    try:
        end = time.monotonic() + 60.0
        while time.monotonic() < end and (
            pub.get_subscription_count() < 1 or node.count_publishers("/v2x/rsu/paths") < 1
        ):
            executor.spin_once(timeout_sec=0.05)

        def send(obs: ChannelObservation, stamp_ns: int) -> float:
            msg = observation_to_ros(ChannelObservation(obs.link, stamp_ns, obs.data))
            t0 = time.perf_counter()
            pub.publish(msg)
            deadline = time.monotonic() + 30.0
            while (stamp_ns not in got or stamp_ns not in inside) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
            return 1e3 * (got[stamp_ns] - t0) if stamp_ns in got else math.inf

        stamp = 1_000_000_000
        send(cases["lane (ray-traced, in order)"][0], stamp)  # warm-up: the node loads its compiled kernels
        for name, observations in cases.items():
            stamp += 10_000_000_000
            lat = []
            node_ms = []
            for obs in observations:
                stamp += scenarios.SEQUENCE_STEP_NS
                lat.append(send(obs, stamp))
                node_ms.append(inside.get(stamp, math.nan))
            a = np.array(lat)
            out[name] = {
                "exchanges": len(lat),
                "median_ms": float(np.median(a)),
                "p90_ms": float(np.percentile(a, 90)),
                "lost": int(np.sum(~np.isfinite(a))),
                # the node's own latency_ms diagnostic: its callback, conversion to publish
                "node_callback_median_ms": float(np.nanmedian(node_ms)),
            }
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        node_proc.terminate()
        node_proc.wait(timeout=20)
    return out


def _print_latency(drive: dict[str, Any], lane: dict[str, Any]) -> None:
    for kind in ("cold", "warm", "warm_extrapolated"):
        dr = drive[kind]
        print(
            f"drive {kind:18s} UL+DL median {dr['ul_plus_dl_ms_median']:6.2f} ms  p90 {dr['ul_plus_dl_ms_p90']:6.2f} ms"
            f"  (CPU {dr['ul_plus_dl_cpu_ms_median']:6.2f} / {dr['ul_plus_dl_cpu_ms_p90']:6.2f} ms)"
            f"  UL order correct {dr['ul_order_correct_rate']:.1%}"
        )
    for link in ("ul", "dl"):
        c = lane[link]["cpu_ms"]
        r = lane[link]["los_rmse"]
        print(
            f"lane {link}: CPU median {c['median']:6.2f} mean {c['mean']:6.2f} p90 {c['p90']:6.2f}"
            f" max {c['max']:6.1f} ms"
            f"  orders {lane[link]['order_histogram']}  LoS RMSE tau {r['delay_s'] * 1e9:.3f} ns"
            f" az {math.degrees(r['azimuth_rad']):.3f} el {math.degrees(r['elevation_rad']):.3f} deg"
        )
    print(
        f"lane UL+DL per exchange: CPU median {lane['ul_plus_dl_cpu_ms']['median']:.2f} ms"
        f" mean {lane['ul_plus_dl_cpu_ms']['mean']:.2f} ms"
    )


def _update_results(sections: dict[str, Any], name: str, ref_start: float) -> None:
    """Replace ``sections`` in the existing results file, with the reference workload of this
    run under ``<name>_reference_workload_ms``."""
    previous = json.loads(RESULTS.read_text())
    previous.update(sections)
    previous[f"{name}_reference_workload_ms"] = {"start": ref_start, "end": reference_ms()}
    RESULTS.write_text(json.dumps(previous, indent=1))
    print(f"updated {RESULTS}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=200)
    parser.add_argument("--modes", default=",".join(MODES))
    parser.add_argument("--latency-only", action="store_true", help="rerun the drive and lane sections only")
    parser.add_argument("--sequences-only", action="store_true", help="rerun the input-sequence section only")
    parser.add_argument("--speed-only", action="store_true", help="print the lane / cold-call CPU times as JSON")
    parser.add_argument("--ros-only", action="store_true", help="rerun the UL latency through ROS (section 5)")
    parser.add_argument("--joint-only", action="store_true", help="rerun the joint DL section (section 6)")
    args = parser.parse_args()
    cfg = SystemConfig()
    t_start = time.perf_counter()
    ref_start = reference_ms()
    if args.ros_only:
        ros = _ros_latency()
        print(json.dumps(ros, indent=1))
        _update_results({"ros_latency": ros}, "ros_latency", ref_start)
        return
    if args.speed_only:
        print(json.dumps(_speed()))
        return
    if args.joint_only:
        jnt = _joint_sequences(cfg)
        _print_joint(jnt)
        _update_results({"joint_dl": jnt}, "joint_dl", ref_start)
        return
    if args.sequences_only:
        seq = _sequences(cfg)
        _print_sequences(seq)
        _update_results({"sequences": seq}, "sequences", ref_start)
        return
    if args.latency_only:
        drive, lane = _drive(cfg), _lane()
        _print_latency(drive, lane)
        _update_results(
            {"drive": drive, "lane": lane, "latency_wall_time_s": time.perf_counter() - t_start}, "latency", ref_start
        )
        return
    records = []
    for mode in args.modes.split(","):
        for d in DISTANCES_M:
            for kinds in CASES:
                for link in (Link.UL, Link.DL):
                    rec = _case(cfg, mode, d, kinds, link, args.draws)
                    records.append(rec)
                    r = rec["rmse_over_crb"]
                    print(
                        f"{mode:11s} {d:4.0f} m {'+'.join(kinds):24s} {link.value}"
                        f"  order {rec['order_correct_rate']:6.1%}"
                        f"  tau {r['delay_s']:7.2f}  az {r.get('azimuth_rad', math.nan):7.2f}"
                        f"  el {r.get('elevation_rad', math.nan):7.2f}  u_x {r.get('u_x', math.nan):6.2f}"
                        f"  u_z {r.get('u_z', math.nan):6.2f}  lat {rec['latency_ms']['median']:6.2f}"
                        f"/{rec['latency_ms']['p90']:6.2f} ms",
                        flush=True,
                    )
    drive, lane, seq, jnt = _drive(cfg), _lane(), _sequences(cfg), _joint_sequences(cfg)
    _print_latency(drive, lane)
    _print_sequences(seq)
    _print_joint(jnt)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "benchmark": "estimator",
                "config": cfg.to_dict(),
                "params": {k: v for k, v in EstimatorParams().__dict__.items()},
                "machine": {
                    "python": platform.python_version(),
                    "processor": platform.processor(),
                    "blas_threads": 1,
                    # bench/machine_speed.py: this VM's speed varies 2-3x; compare runs with it
                    "reference_workload_ms": {"start": ref_start, "end": reference_ms()},
                },
                "wall_time_s": time.perf_counter() - t_start,
                "cases": records,
                "drive": drive,
                "lane": lane,
                "sequences": seq,
                "joint_dl": jnt,
            },
            indent=1,
        )
    )
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
