"""``v2x-score BAG [--out DIR] [--force]``: score a recorded run offline (docs/conventions.md, "Evaluation", issue 6).

Reads the bag with rosbags alone (no rclpy: messages are deserialised by the rosbags Jazzy
typestore and converted by the duck-typed ``v2x_msgs_py.conversions.*_from_ros``), pairs
/v2x/track and /v2x/fix with /v2x/truth by header stamp (all stamps of one exchange are equal,
docs/conventions.md, "ROS 2 contract") and computes, per exchange and over the run:

- position error of the track and of the fix: horizontal (x, y) distance to the truth [m]
  (tracking is 2-D, docs/conventions.md, "Position fix, EECLB and gating"); RMSE, mean,
  median, max, 68/90/95 % percentiles;
- LoS range error: ||fix - x_RSU|| - ||truth - x_RSU|| [m] (the fix is x_RSU + r u, so its
  distance from the RSU reference point is the RTT range r of the chosen path pair); RMSE
  and mean (bias). x_RSU comes from the rsu marker of /v2x/scene, else SystemConfig();
- LoS identification: an exchange identifies the LoS when its fix's range is within
  ``tolerance_m`` of the true LoS range; default c / (2 W) = 8.67 m, half the delay
  resolution c / W (docs/conventions.md, "Measured facts"): a path outside the LoS resolution cell is at least
  about c / W longer, so an error below half of it means the chosen pair is the LoS cell.
  The rate is over exchanges with truth (an exchange without a fix does not identify it);
- fraction of exchanges without an update: from a tracker /diagnostics value ``updated``
  at the exchange stamp when the bag has one, else the exchanges without a /v2x/fix;
- consistency: track NEES (position block, 2 dof), fix NEES e^T R^-1 e (2 dof) and the exact
  NIS of each update recovered from fix and posterior
  (:func:`v2x_bringup.evaluation.core.metrics.nis_from_posterior`), each averaged with its chi-square
  band (values taken as independent over time); where the tracker reports its own NIS on
  /diagnostics (value ``nis`` next to ``updated``), that is summarised too (``nis_reported``).

- the posterior CRB of the recorded pass (v2x_tracker.core.pcrb; variants ``los`` and ``scene``):
  the ray-traced paths of the scene at every true position, the Fisher information of both
  links, the tracker's motion model (sigma_a 0.1 m/s^2, T = 10 ms) and the study's prior
  covariance P_0 = I at the first truth stamp; column ``pcrb_<variant>_m`` and drawn in
  ``error_along_lane.png``. The scene is ``--scene FILE``, else the built-in intersection when
  the bag's /v2x/scene markers are those of it (buildings, RSU, lane); otherwise the bound is
  left out and the summary says why (the markers carry no materials or RSU orientation).

A bag without /v2x/truth is scored for consistency only (NIS, fix-to-track residuals, update
fraction) and the summary says so. Outputs (default ``<bag>/score/``): ``summary.json``,
``per_exchange.csv``, ``trajectory.png``, ``error_along_lane.png``, ``error_cdf.png``; nothing
is overwritten without ``--force``. Errors (missing, empty or corrupt bag, no track and no fix)
print one line naming the file and what is missing, exit status 2.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.errors import MessageError
from v2x_msgs_py.startup import ArgumentParser
from v2x_msgs_py.types import GroundTruth, PositionFix, SceneMarkers, SystemConfig, TrackEstimate

from v2x_msgs_py import conversions, topics

from ..errors import BagError, OutputExistsError
from ..outputs import jsonable
from ..recording import open_reader, typestore
from .core import metrics

FloatArray = npt.NDArray[np.float64]

OUTPUT_FILES = ("summary.json", "per_exchange.csv", "trajectory.png", "error_along_lane.png", "error_cdf.png")


def default_los_tolerance_m(cfg: SystemConfig | None = None) -> float:
    """c / (2 W) [m]: half the delay resolution of the default waveform (8.67 m)."""
    return SPEED_OF_LIGHT_MPS / (2.0 * (cfg or SystemConfig()).bandwidth_hz)


@dataclass
class RunData:
    """What a bag holds for scoring, keyed by header stamp [ns]."""

    bag: Path
    truth: dict[int, GroundTruth] = field(default_factory=dict)
    track: dict[int, TrackEstimate] = field(default_factory=dict)
    fix: dict[int, PositionFix] = field(default_factory=dict)
    updated: dict[int, bool] = field(default_factory=dict)
    nis_reported: dict[int, float] = field(default_factory=dict)
    scene: SceneMarkers | None = None
    counts: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, int] = field(default_factory=dict)
    duplicates: dict[str, int] = field(default_factory=dict)


@dataclass
class ScoreResult:
    summary: dict[str, Any]
    per_exchange: dict[str, FloatArray]
    scene: SceneMarkers | None


_SCORED = (topics.TRUTH, topics.TRACK, topics.FIX, topics.SCENE, topics.DIAGNOSTICS)


def load_run(bag_path: Path | str) -> RunData:
    """Decode the topics the score needs; raises :class:`BagError` on a bag it cannot use."""
    bag = Path(bag_path)
    reader = open_reader(bag)
    run = RunData(bag)
    ts = typestore()
    try:
        if reader.message_count == 0:
            raise BagError(f"{bag}: the bag holds no messages")
        run.counts = {c.topic: c.msgcount for c in reader.connections}
        conns = [c for c in reader.connections if c.topic in _SCORED]
        try:  # (rosbags reads every connection for an empty list: none of the scored topics reads none)
            for conn, _t, data in (reader.messages(connections=conns) if conns else ()):
                try:
                    msg = ts.deserialize_cdr(data, conn.msgtype)
                    _ingest(run, conn.topic, msg)
                except (MessageError, ValueError, KeyError, IndexError, AssertionError) as exc:
                    if isinstance(exc, BagError):
                        raise
                    run.malformed[conn.topic] = run.malformed.get(conn.topic, 0) + 1
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f"{bag}: corrupt bag: {exc}") from None
    finally:
        reader.close()
    if not run.track and not run.fix:
        have = sorted(t for t, n in run.counts.items() if n)
        raise BagError(f"{bag}: missing topics {topics.TRACK} and {topics.FIX} (nothing to score; the bag has {have})")
    return run


def _put(store: dict[int, Any], dup: dict[str, int], topic: str, stamp: int, value: Any) -> None:
    if stamp in store:
        dup[topic] = dup.get(topic, 0) + 1
    store[stamp] = value


def _ingest(run: RunData, topic: str, msg: Any) -> None:
    if topic == topics.TRUTH:
        t = conversions.truth_from_ros(msg)
        _put(run.truth, run.duplicates, topic, t.stamp_ns, t)
    elif topic == topics.TRACK:
        e = conversions.track_from_ros(msg)
        _put(run.track, run.duplicates, topic, e.stamp_ns, e)
    elif topic == topics.FIX:
        f = conversions.fix_from_ros(msg)
        _put(run.fix, run.duplicates, topic, f.stamp_ns, f)
    elif topic == topics.SCENE:
        if run.scene is None:
            run.scene = conversions.scene_from_ros(msg)
    elif topic == topics.DIAGNOSTICS:
        stamp, reports = conversions.diagnostics_from_ros(msg)
        for r in reports:
            flag = r.value("updated")
            if flag is not None and flag.strip().lower() in ("true", "false", "1", "0"):
                run.updated[stamp] = flag.strip().lower() in ("true", "1")
                nis = r.value("nis")
                try:
                    value = float(nis) if nis is not None else math.nan
                except ValueError:
                    value = math.nan
                if math.isfinite(value):
                    run.nis_reported[stamp] = value


def _nan(n: int, *shape: int) -> FloatArray:
    return np.full((n, *shape), np.nan)


#: PCRB variants drawn by v2x-score (v2x_tracker.core.pcrb).
SCORE_BOUND_VARIANTS = ("los", "scene")


def _bound_scene(markers: SceneMarkers | None, scene_file: Path | None) -> tuple[Any, str]:
    """(Scene or None, why) of the PCRB: ``scene_file``, else the built-in scene when the bag's
    markers are its markers."""
    from v2x_channel_sim.core.scene import default_scene, load_scene, scene_markers

    if scene_file is not None:
        return load_scene(scene_file), f"scene file {scene_file}"
    if markers is None:
        return None, "no /v2x/scene in the bag and no --scene: no bound"
    scene = default_scene()
    ref = scene_markers(scene)
    def boxes(m: SceneMarkers) -> FloatArray:  # the buildings as a set (rows sorted)
        rows = np.concatenate([m.centres_m, m.sizes_m], axis=1)
        return rows[np.lexsort(rows.T[::-1])]

    a, b = boxes(markers), boxes(ref)
    same = a.shape == b.shape and np.allclose(a, b, atol=1e-9) and np.allclose(
        markers.rsu_position_m, ref.rsu_position_m, atol=1e-9)
    if not same:
        return None, "the bag's /v2x/scene is not the built-in intersection; pass --scene FILE for the bound"
    return scene, "built-in intersection (the bag's /v2x/scene markers match it)"


def _pcrb_columns(cols: dict[str, FloatArray], stamps: Sequence[int], scene: Any) -> dict[str, FloatArray]:
    from v2x_channel_sim.core.raytrace import trace

    from .core.bounds import trajectory_pcrb

    truth = np.stack([cols["truth_x_m"], cols["truth_y_m"], cols["truth_z_m"]], axis=1)
    ok = np.all(np.isfinite(truth), axis=1)
    traced = [trace(scene, scene.rsu_position, x) for x in truth[ok]]
    out = {}
    for variant in SCORE_BOUND_VARIANTS:
        b = np.full(truth.shape[0], np.nan)
        if np.any(ok):
            b[ok] = trajectory_pcrb(scene, truth[ok], np.asarray(stamps, dtype=np.int64)[ok], variant=variant,
                                    traced=traced)
        out[f"pcrb_{variant}_m"] = b
    return out


def score_run(bag_path: Path | str, *, los_tolerance_m: float | None = None, bound_scene: Path | None = None,
              with_bound: bool = True) -> ScoreResult:
    """Score a bag: the summary dict, per-exchange columns and the scene (if recorded).
    ``bound_scene``: the scene file of the PCRB (module docstring); ``with_bound=False`` skips it."""
    run = load_run(bag_path)
    tol = default_los_tolerance_m() if los_tolerance_m is None else float(los_tolerance_m)
    if not (math.isfinite(tol) and tol > 0):
        raise BagError(f"los_tolerance_m={tol!r} must be a positive length")
    has_truth = bool(run.truth)
    stamps = sorted(run.truth) if has_truth else sorted(set(run.track) | set(run.fix))
    n = len(stamps)
    rsu = run.scene.rsu_position_m if run.scene is not None else np.asarray(SystemConfig().rsu_position_m)
    truth = _nan(n, 3)
    track_xy, track_cov = _nan(n, 2), _nan(n, 2, 2)
    fix_pos, fix_cov = _nan(n, 3), _nan(n, 2, 2)
    for i, s in enumerate(stamps):
        if s in run.truth:
            truth[i] = run.truth[s].position_m
        if s in run.track:
            track_xy[i] = run.track[s].state[:2]
            track_cov[i] = run.track[s].covariance[:2, :2]
        if s in run.fix:
            fix_pos[i] = run.fix[s].position_m
            fix_cov[i] = run.fix[s].covariance_m2
    has_fix = np.all(np.isfinite(fix_pos), axis=1)
    has_track = np.all(np.isfinite(track_xy), axis=1)
    if run.updated:
        updated = np.array([run.updated.get(s, False) for s in stamps], dtype=bool)
        update_source = "tracker /diagnostics value 'updated'"
    else:
        updated = has_fix.copy()
        update_source = "exchanges without a /v2x/fix"
    nis = metrics.nis_from_posterior(np.where(has_fix[:, None], fix_pos[:, :2], np.nan), fix_cov, track_xy, track_cov)
    nis[~(updated & has_fix & has_track)] = np.nan
    resid = metrics.position_errors(fix_pos[:, :2], track_xy)
    cols: dict[str, FloatArray] = {
        "stamp_ns": np.asarray(stamps, dtype=np.float64),
        "exchange": np.arange(n, dtype=np.float64),
        "truth_x_m": truth[:, 0],
        "truth_y_m": truth[:, 1],
        "truth_z_m": truth[:, 2],
        "track_x_m": track_xy[:, 0],
        "track_y_m": track_xy[:, 1],
        "fix_x_m": fix_pos[:, 0],
        "fix_y_m": fix_pos[:, 1],
        "fix_z_m": fix_pos[:, 2],
        "updated": updated.astype(np.float64),
        "fix_minus_track_m": resid,
        "nis": nis,
        "nis_reported": cols_nis_reported(run, stamps),
    }
    summary: dict[str, Any] = {
        "bag": str(run.bag),
        "scored_against_truth": has_truth,
        "note": "scored against /v2x/truth"
        if has_truth
        else "no /v2x/truth in the bag: scored for consistency only (NIS, fix-to-track residuals, updates)",
        "n_exchanges": n,
        "topic_counts": run.counts,
        "rsu_position_m": [float(v) for v in rsu],
        "rsu_position_source": "/v2x/scene rsu marker" if run.scene is not None else "SystemConfig() default",
        "no_update_fraction": float(np.mean(~updated)) if n else float("nan"),
        "no_update_source": update_source,
        "fix_minus_track": metrics.summary(resid),
        "nis": metrics.consistency_summary(nis, dof=2),
        "nis_reported": metrics.consistency_summary(cols_nis_reported(run, stamps), dof=2),
    }
    if run.malformed:
        summary["malformed_messages"] = run.malformed
    if run.duplicates:
        summary["duplicate_stamps"] = run.duplicates
    if has_truth:
        track_err = metrics.position_errors(track_xy, truth[:, :2])
        fix_err = metrics.position_errors(fix_pos[:, :2], truth[:, :2])
        range_true = np.linalg.norm(truth - rsu, axis=1)
        range_fix = np.linalg.norm(fix_pos - rsu, axis=1)
        range_err = range_fix - range_true
        los_ok = np.abs(range_err) < tol  # NaN (no fix) compares False
        track_nees = metrics.nees(np.where(has_track[:, None], track_xy - truth[:, :2], np.nan), _safe_cov(track_cov))
        fix_nees = metrics.nees(np.where(has_fix[:, None], fix_pos[:, :2] - truth[:, :2], np.nan), _safe_cov(fix_cov))
        cols.update(
            track_err_m=track_err,
            fix_err_m=fix_err,
            range_true_m=range_true,
            range_fix_m=range_fix,
            range_err_m=range_err,
            los_identified=np.where(has_fix, los_ok.astype(np.float64), 0.0),
            track_nees=track_nees,
            fix_nees=fix_nees,
        )
        finite_range = range_err[np.isfinite(range_err)]
        summary.update(
            track=metrics.summary(track_err),
            fix=metrics.summary(fix_err),
            los_range={
                "n": int(finite_range.size),
                "rmse_m": metrics.rmse(range_err),
                "mean_m": float(np.mean(finite_range)) if finite_range.size else float("nan"),
            },
            los_identification={
                "rate": float(np.mean(los_ok)) if n else float("nan"),
                "n_identified": int(np.sum(los_ok)),
                "n_exchanges": n,
                "tolerance_m": tol,
                "definition": "|range(fix) - range(truth)| < tolerance_m, ranges from the RSU reference point; "
                "an exchange without a fix counts as not identified",
            },
            track_nees=metrics.consistency_summary(track_nees, dof=2),
            fix_nees=metrics.consistency_summary(fix_nees, dof=2),
        )
        if with_bound:
            scene, why = _bound_scene(run.scene, bound_scene)
            summary["pcrb_scene"] = why
            if scene is not None:
                cols.update(_pcrb_columns(cols, stamps, scene))
                ratio = track_err / cols["pcrb_scene_m"]
                fin = np.isfinite(ratio)
                summary["track_rmse_over_pcrb"] = {
                    "median": float(np.median(ratio[fin])) if fin.any() else float("nan"),
                    "definition": "per exchange |track error| / PCRB (scene: all paths from the position)"}
    return ScoreResult(summary, cols, run.scene)


def cols_nis_reported(run: RunData, stamps: Sequence[int]) -> FloatArray:
    """The NIS the tracker itself reported on /diagnostics (key ``nis``) per exchange."""
    return np.array([run.nis_reported.get(s, np.nan) for s in stamps], dtype=np.float64)


def _safe_cov(cov: FloatArray) -> FloatArray:
    """NaN where a covariance is not positive definite, so that one bad row does not stop
    the score (its NEES is NaN and left out of the average)."""
    out = cov.copy()
    for k in range(cov.shape[0]):
        if np.all(np.isfinite(cov[k])):
            try:
                np.linalg.cholesky(cov[k])
            except np.linalg.LinAlgError:
                out[k] = np.nan
    return out


def score_bag(bag_path: Path | str, *, los_tolerance_m: float | None = None) -> dict[str, Any]:
    """The JSON summary of a bag (see the module docstring)."""
    return score_run(bag_path, los_tolerance_m=los_tolerance_m).summary


# --------------------------------------------------------------------------- outputs
def write_outputs(
    summary: Mapping[str, Any],
    per_exchange: Mapping[str, FloatArray],
    out_dir: Path | str,
    *,
    force: bool = False,
    scene: SceneMarkers | None = None,
) -> list[Path]:
    """Write summary.json, per_exchange.csv and the three PNG figures into ``out_dir``.

    Refuses (:class:`OutputExistsError`, nothing written) if any of them exists and not ``force``.
    NaN becomes ``null`` in the JSON and an empty cell in the CSV.
    """
    out = Path(out_dir)
    paths = [out / name for name in OUTPUT_FILES]
    existing = [p for p in paths if p.exists()]
    if existing and not force:
        raise OutputExistsError(f"{existing[0]} exists (and {len(existing) - 1} more); use --force to overwrite")
    out.mkdir(parents=True, exist_ok=True)
    paths[0].write_text(json.dumps(jsonable(dict(summary)), indent=2, allow_nan=False) + "\n", "utf-8")
    names = list(per_exchange)
    n = len(next(iter(per_exchange.values()))) if per_exchange else 0
    with paths[1].open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i in range(n):
            row = []
            for name in names:
                v = float(per_exchange[name][i])
                if not math.isfinite(v):
                    row.append("")
                elif name in ("stamp_ns", "exchange", "updated", "los_identified"):
                    row.append(str(int(v)))
                else:
                    row.append(repr(v))
            w.writerow(row)
    _figures(summary, per_exchange, paths[2], paths[3], paths[4], scene)
    return paths


def _figures(
    summary: Mapping[str, Any],
    cols: Mapping[str, FloatArray],
    traj_png: Path,
    lane_png: Path,
    cdf_png: Path,
    scene: SceneMarkers | None,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    has_truth = bool(summary.get("scored_against_truth"))
    fig, ax = plt.subplots(figsize=(6.0, 7.0))
    if scene is not None:
        for c, s in zip(scene.centres_m, scene.sizes_m, strict=True):
            ax.add_patch(Rectangle((c[0] - s[0] / 2, c[1] - s[1] / 2), s[0], s[1], color="0.8", zorder=0))
        if scene.lane_points_m.size:
            ax.plot(scene.lane_points_m[:, 0], scene.lane_points_m[:, 1], color="0.6", lw=1, ls="--", label="lane")
    rsu = summary.get("rsu_position_m", [0.0, 0.0, 10.0])
    ax.plot([rsu[0]], [rsu[1]], "k^", ms=9, label="RSU")
    if has_truth:
        ax.plot(cols["truth_x_m"], cols["truth_y_m"], "k-", lw=1.5, label="truth")
    ax.plot(cols["fix_x_m"], cols["fix_y_m"], ".", color="tab:orange", ms=4, label="fix")
    ax.plot(cols["track_x_m"], cols["track_y_m"], "-", color="tab:blue", lw=1.2, label="track")
    ax.set_xlabel("x [m] (east)")
    ax.set_ylabel("y [m] (north)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Trajectory on the scene")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(traj_png, dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    if has_truth:
        y = cols["truth_y_m"]
        ax.plot(y, cols["fix_err_m"], ".", color="tab:orange", label="fix")
        ax.plot(y, cols["track_err_m"], "-", color="tab:blue", label="track")
        for variant, style in zip(SCORE_BOUND_VARIANTS, (":", "--"), strict=True):
            if f"pcrb_{variant}_m" in cols:
                ax.plot(y, cols[f"pcrb_{variant}_m"], style, color="k", lw=1.0,
                        label=f"PCRB ({'LoS only' if variant == 'los' else 'all paths, scene'})")
        ax.set_ylabel("position error [m]")
    else:
        y = cols["track_y_m"]
        ax.plot(y, cols["fix_minus_track_m"], ".", color="tab:purple", label="|fix - track|")
        ax.set_ylabel("fix-to-track distance [m] (no truth)")
    ax.set_xlabel("y along the lane [m]")
    if _positive(cols, has_truth):
        ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Error along the lane")
    fig.tight_layout()
    fig.savefig(lane_png, dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    series = (
        [("track", cols["track_err_m"], "tab:blue"), ("fix", cols["fix_err_m"], "tab:orange")]
        if has_truth
        else [("|fix - track|", cols["fix_minus_track_m"], "tab:purple")]
    )
    for label, e, color in series:
        x, f = metrics.empirical_cdf(e)
        if x.size:
            ax.step(x, f, where="post", color=color, label=label)
    for p in (0.68, 0.90, 0.95):
        ax.axhline(p, color="0.7", lw=0.8, ls=":")
    ax.set_xlabel("absolute position error [m]" if has_truth else "distance [m]")
    ax.set_ylabel("CDF")
    ax.set_ylim(0.0, 1.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("Error CDF")
    fig.tight_layout()
    fig.savefig(cdf_png, dpi=100)
    plt.close(fig)


def _positive(cols: Mapping[str, FloatArray], has_truth: bool) -> bool:
    keys = ("fix_err_m", "track_err_m") if has_truth else ("fix_minus_track_m",)
    vals = np.concatenate([cols[k] for k in keys])
    vals = vals[np.isfinite(vals)]
    return bool(vals.size) and bool(np.all(vals > 0))


def format_table(summary: Mapping[str, Any]) -> str:
    """A readable table of the summary."""

    def f(v: Any, unit: str = "") -> str:
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return "-"
        return f"{v:.4g}{unit}" if isinstance(v, float) else f"{v}{unit}"

    lines = [f"bag: {summary['bag']}", f"note: {summary['note']}", f"exchanges: {summary['n_exchanges']}"]
    if summary.get("scored_against_truth"):
        lines.append(f"{'position error [m]':<22}{'n':>6}{'RMSE':>10}{'mean':>10}{'p68':>10}{'p90':>10}{'p95':>10}")
        for key in ("track", "fix"):
            s = summary[key]
            lines.append(
                f"{key:<22}{s['n']:>6}{f(s['rmse_m']):>10}{f(s['mean_m']):>10}{f(s['p68_m']):>10}"
                f"{f(s['p90_m']):>10}{f(s['p95_m']):>10}"
            )
        lr, li = summary["los_range"], summary["los_identification"]
        lines.append(f"LoS range RMSE: {f(lr['rmse_m'], ' m')} (bias {f(lr['mean_m'], ' m')}, n = {lr['n']})")
        lines.append(
            f"LoS identification rate: {f(li['rate'])} ({li['n_identified']}/{li['n_exchanges']}, "
            f"|range error| < {li['tolerance_m']:.3f} m)"
        )
        for key, label in (("track_nees", "track NEES"), ("fix_nees", "fix NEES")):
            c = summary[key]
            lines.append(
                f"{label}: mean {f(c['mean'])} (dof {c['dof']}, 95 % band {f(c['band'][0])}..{f(c['band'][1])})"
            )
    s = summary["fix_minus_track"]
    lines.append(f"|fix - track|: RMSE {f(s['rmse_m'], ' m')}, n = {s['n']}")
    c = summary["nis"]
    lines.append(
        f"NIS: mean {f(c['mean'])} (dof {c['dof']}, 95 % band {f(c['band'][0])}..{f(c['band'][1])}, n = {c['n']})"
    )
    lines.append(f"exchanges without an update: {f(summary['no_update_fraction'])} ({summary['no_update_source']})")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(prog="v2x-score", description="Score a recorded v2x run against ground truth.")
    parser.add_argument("bag", type=Path, help="bag directory")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default <bag>/score/)")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    parser.add_argument(
        "--los-tolerance-m", type=float, default=None, help="LoS identification tolerance [m] (default c/(2W) = 8.67 m)"
    )
    parser.add_argument("--scene", type=Path, default=None,
                        help="scene YAML of the posterior CRB (default: the built-in one if the bag shows it)")
    parser.add_argument("--no-bound", action="store_true", help="skip the posterior CRB")
    args = parser.parse_args(argv)
    out = args.out if args.out is not None else args.bag / "score"
    try:
        if not args.force:
            existing = [out / n for n in OUTPUT_FILES if (out / n).exists()]
            if existing:
                raise OutputExistsError(f"{existing[0]} exists; use --force to overwrite")
        result = score_run(args.bag, los_tolerance_m=args.los_tolerance_m, bound_scene=args.scene,
                           with_bound=not args.no_bound)
    except (BagError, OutputExistsError, ValueError) as exc:
        print(f"v2x-score: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    try:
        write_outputs(result.summary, result.per_exchange, out, force=args.force, scene=result.scene)
    except OSError as exc:
        where = exc.filename if exc.filename else out
        print(f"v2x-score: error: cannot write the score to {where}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except OutputExistsError as exc:
        print(f"v2x-score: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(result.summary))
    print(f"outputs: {out}/ ({', '.join(OUTPUT_FILES)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
