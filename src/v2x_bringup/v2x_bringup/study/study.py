"""``v2x-study``: the paper's Monte Carlo study (Section V) with the core code.

Writes into ``--out`` (default ``study/``): ``fig_rmse_methods.png`` (RMSE along the lane,
six methods, no gating, the shipped default and the posterior CRB in its three variants),
``fig_range_rmse_gating.png`` (LoS-range RMSE with and without gating), ``fig_cdf_gating.png``
(error CDFs with and without gating), the numbers behind each as CSV, ``summary.json`` and
``report.md`` (with the RMSE/PCRB table per method). The runs are tasks of one graph
(``v2x_bringup.study.core.engine``) on Dask distributed: a local cluster of ``--workers`` processes
(one BLAS thread each) by default, ``--scheduler tcp://HOST:8786`` for an existing cluster,
``--workers 0`` in this process (docs/sweeps.md, "Engine"). Per-run results are cached in
``<out>/cache`` (or ``--cache``) so an interrupted study resumes where it stopped.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads BLAS, here and in the workers

import csv  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from v2x_channel_sim.core.scene import Scene, default_scene, load_scene  # noqa: E402
from v2x_msgs_py.startup import ArgumentParser  # noqa: E402
from v2x_tracker.core.tracker import TrackerParams  # noqa: E402

from .. import paramfile  # noqa: E402
from ..errors import StudyError  # noqa: E402
from ..evaluation import BOUND_VARIANTS, metrics  # noqa: E402
from ..outputs import jsonable  # noqa: E402
from .cluster import Progress, add_engine_arguments, engine_from_args, engine_name, interrupts  # noqa: E402
from .core.engine import StudyJob, interrupted_message  # noqa: E402
from .core.study import (  # noqa: E402
    DEFAULT_METHOD,
    IDENTIFICATIONS,
    LOCK_ERROR_M,
    LOCK_EXCHANGES,
    METHODS,
    SNAPSHOT_SOURCE,
    STUDY_SETTING_GROUPS,
    WITHIN_FACTOR,
    StudyConfig,
    run_study,
    without_errors,
)

LABELS = {
    "eeclb-los": "EECLB-LOS",
    "eeclb-nlos": "EECLB-NLOS",
    "bm1-nonstationary-mse": "BM1 tracking, non-stat. MSE",
    "bm2-stationary-mse": "BM2 tracking, stat. MSE",
    "bm3-snapshot": "BM3 snapshot",
    "bm4-dead-reckoning": "BM4 dead reckoning",
    DEFAULT_METHOD: "default (shipped)",
}
BOUND_LABELS = {"los": "PCRB, LoS only", "scene": "PCRB, all paths (scene)", "free": "PCRB, all paths (free nuisance)"}


def load_params(path: Path | None) -> dict[str, Any]:
    """Estimator and tracker settings from a ROS parameter file (the estimator_ul, estimator_dl
    and tracker sections, checked by the schemas: docs/parameters.md), so that the study and the
    graph run the same configuration: every estimator setting but the heights (group
    ``geometry``, from the scene), per link; for the paper's rows the tracker's motion model and
    gate (groups ``motion``, ``gate``; the study sets identification, covariance, prior and
    antenna height per method itself, and the paper's gate rule); for the default row the whole
    tracker section but the prior (the study's) and the antenna height (the scene's)."""
    paramfile.load(path)  # the whole file, one line per problem
    out = {}
    for block, section in (("estimator", "estimator_ul"), ("estimator_dl", "estimator_dl"), ("tracker", "tracker")):
        cls, groups, excluded = STUDY_SETTING_GROUPS["estimator" if block == "estimator_dl" else block]
        out[block] = paramfile.values(path, section, cls, groups=groups, exclude_groups=excluded)
    out["default_tracker"] = paramfile.values(path, "tracker", TrackerParams, exclude_groups=("prior", "geometry"))
    return out


def write_outputs(summary: dict[str, Any], out: Path) -> dict[str, Path]:
    """The three figures, their CSVs, summary.json and report.md."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    y = np.asarray(summary["y_m"])
    methods = summary["methods"]
    files: dict[str, Path] = {}

    # Figure 1: RMSE along the lane, six methods, no gating (the paper's figure of the EECLBs and
    # the four benchmarks without gating), with the
    # shipped default (gated) and the posterior CRB of the pass in its three variants.
    fig, ax = plt.subplots(figsize=(8, 4.5))
    rows: dict[str, Any] = {"y_m": y}
    for m in METHODS:
        r = np.asarray(methods[f"{m}/earliest"]["rmse_along_lane_m"])
        ax.semilogy(y, r, label=LABELS[m])
        rows[m] = r
    if DEFAULT_METHOD in methods:
        r = np.asarray(methods[DEFAULT_METHOD]["rmse_along_lane_m"])
        ax.semilogy(y, r, "k-", lw=1.8, label=LABELS[DEFAULT_METHOD])
        rows[DEFAULT_METHOD] = r
    for variant, style in zip(BOUND_VARIANTS, ("k:", "k--", "k-."), strict=True):
        if variant in summary.get("pcrb_m", {}):
            b = np.asarray(summary["pcrb_m"][variant])
            ax.semilogy(y, b, style, lw=1.0, label=BOUND_LABELS[variant])
            rows[f"pcrb_{variant}"] = b
    ax.set_xlabel("Position of the vehicle on the y-axis [m]")
    ax.set_ylabel("Position RMSE [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    ax.set_title(f"Tracking without gating, the default and the posterior CRB ({summary['runs']} runs)")
    files["fig_rmse_methods"] = _save(fig, out / "fig_rmse_methods.png")
    files["rmse_methods_csv"] = _csv(out / "rmse_methods.csv", rows)

    # Figure 2: LoS-range RMSE with and without gating (the paper's figure of the LoS ToA RMSE).
    fig, ax = plt.subplots(figsize=(8, 4))
    rows = {"y_m": y}
    for ident, style in (("earliest", ":"), ("gated", "-")):
        key = SNAPSHOT_SOURCE[ident]
        r = np.asarray(methods[key]["range_rmse_along_lane_m"])
        ax.semilogy(y, r, style, label="Without gating" if ident == "earliest" else "Gating")
        rows[f"range_rmse_{ident}_m"] = r
    ax.set_xlabel("Position of the vehicle on the y-axis [m]")
    ax.set_ylabel("RMSE on ToA [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    files["fig_range_rmse_gating"] = _save(fig, out / "fig_range_rmse_gating.png")
    files["range_rmse_gating_csv"] = _csv(out / "range_rmse_gating.csv", rows)

    # Figure 3: CDF of the absolute position error, EECLBs with and without gating.
    fig, ax = plt.subplots(figsize=(8, 4))
    cdf_rows: list[tuple[str, float, float]] = []
    for m in ("eeclb-los", "eeclb-nlos"):
        for ident, style in (("earliest", "-"), ("gated", "--")):
            x, f = metrics.empirical_cdf(np.asarray(methods[f"{m}/{ident}"]["errors_m"]))
            ax.semilogx(
                np.maximum(x, 1e-4), f, style, label=f"{LABELS[m]}, {'gating' if ident == 'gated' else 'no gating'}"
            )
            cdf_rows.extend((f"{m}/{ident}", float(a), float(b)) for a, b in zip(x, f, strict=True))
    ax.set_xlabel("Absolute position error [m]")
    ax.set_ylabel("CDF")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    files["fig_cdf_gating"] = _save(fig, out / "fig_cdf_gating.png")
    path = out / "cdf_gating.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "error_m", "cdf"])
        w.writerows(cdf_rows)
    files["cdf_gating_csv"] = path

    files["summary_json"] = out / "summary.json"
    files["summary_json"].write_text(json.dumps(jsonable(without_errors(summary)), indent=2, allow_nan=True))
    files["report_md"] = out / "report.md"
    files["report_md"].write_text(report_markdown(summary))
    return files


def _rows(summary: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(key, method label, identification) of every row of the report, the default first."""
    rows = []
    if DEFAULT_METHOD in summary["methods"]:
        rows.append((DEFAULT_METHOD, LABELS[DEFAULT_METHOD], "gated"))
    rows += [(f"{m}/{ident}", LABELS[m], ident) for ident in IDENTIFICATIONS for m in METHODS]
    return rows


def report_markdown(summary: dict[str, Any]) -> str:
    lo, hi = metrics.chi2_band(2, int(summary["runs"]))
    lines = [
        f"# Monte Carlo study: {summary['runs']} runs x {summary['exchanges']} exchanges",
        "",
        f"Position error of the track against the truth (horizontal, m). NEES: average position "
        f"NEES (2 dof); 95 % band of an average over {summary['runs']} runs: [{lo:.2f}, {hi:.2f}] "
        f"per exchange. Worst run: the largest error of any run (its seed); lost: runs with an error "
        f"above {LOCK_ERROR_M:g} m after exchange {LOCK_EXCHANGES}. The default row is the shipped "
        f"configuration (the parameter file's tracker section, the study's prior).",
        "",
        "| method | LoS identification | RMSE | p68 | p90 | p95 | LoS id. rate | no update | NEES | worst run | lost |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, label, ident in _rows(summary):
        e = summary["methods"][key]
        s = e["summary"]
        w = e.get("worst_run", {"max_error_m": math.nan, "seed": -1})
        lines.append(
            f"| {label} | {ident} | {s['rmse_m']:.3f} | {s['p68_m']:.3f} | {s['p90_m']:.3f} | "
            f"{s['p95_m']:.3f} | {e['los_identification_rate']:.3f} | {e['fraction_without_update']:.3f} | "
            f"{e['average_nees']:.2f} | {w['max_error_m']:.2f} (seed {w['seed']}) | {len(e.get('runs_lost', []))} |"
        )
    if "pcrb_m" in summary:
        lines += ["", f"RMSE / PCRB along the lane (median and p90 over the positions; within: fraction of "
                  f"positions with RMSE <= {WITHIN_FACTOR:g} x PCRB), per PCRB variant:", "",
                  "| method | LoS identification | " + " | ".join(
                      f"{v}: median | {v}: p90 | {v}: within" for v in BOUND_VARIANTS) + " |",
                  "|---|---|" + "---|---|---|" * len(BOUND_VARIANTS)]
        for key, label, ident in _rows(summary):
            ratios = summary["methods"][key].get("rmse_over_pcrb", {})
            cells = [f"{ratios[v]['median']:.2f} | {ratios[v]['p90']:.2f} | {ratios[v]['within']:.2f}"
                     if v in ratios else "- | - | -" for v in BOUND_VARIANTS]
            lines.append(f"| {label} | {ident} | " + " | ".join(cells) + " |")
    if "default_vs_bm1" in summary:
        lines += ["", "Default within " f"{WITHIN_FACTOR:g} x BM1 (fraction of lane positions): " + ", ".join(
            f"BM1 {ident} {v:.2f}" for ident, v in summary["default_vs_bm1"].items())]
    lines += ["", "Orderings (paper Section V-B):", ""]
    lines += [f"- {text}: {'yes' if ok else 'NO'}" for text, ok in orderings(summary)]
    return "\n".join(lines) + "\n"


def orderings(summary: dict[str, Any]) -> list[tuple[str, bool]]:
    """The paper's qualitative claims, checked on this study's overall RMSEs."""
    m = summary["methods"]
    r = {k: v["summary"]["rmse_m"] for k, v in m.items()}
    e = "earliest"
    trackers = [f"{x}/{e}" for x in ("eeclb-los", "eeclb-nlos", "bm1-nonstationary-mse", "bm2-stationary-mse")]
    no_gate, gate = SNAPSHOT_SOURCE["earliest"], SNAPSHOT_SOURCE["gated"]
    checks = [
        ("non-stationary MSE best among trackers", r[trackers[2]] <= min(r[t] for t in trackers)),
        ("EECLB-LOS better than EECLB-NLOS", r[trackers[0]] < r[trackers[1]]),
        ("stationary MSE worst among trackers", r[trackers[3]] >= max(r[t] for t in trackers)),
        (
            "every tracker better than snapshot and dead reckoning",
            max(r[t] for t in trackers) < min(r[f"bm3-snapshot/{e}"], r[f"bm4-dead-reckoning/{e}"]),
        ),
        ("gating lowers the LoS-range RMSE", m[gate]["range_rmse_m"] < m[no_gate]["range_rmse_m"]),
    ]
    for x in ("eeclb-los", "eeclb-nlos"):
        checks.append(
            (
                f"gating moves the {LABELS[x]} error CDF left (lower p90)",
                m[f"{x}/gated"]["summary"]["p90_m"] < m[f"{x}/earliest"]["summary"]["p90_m"],
            )
        )
    return checks


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _csv(path: Path, cols: dict[str, Any]) -> Path:
    names = list(cols)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*(np.asarray(cols[n]) for n in names), strict=True):
            w.writerow([f"{float(v):.9g}" for v in row])
    return path


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="v2x-study", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=100, help="Monte Carlo runs (default 100)")
    parser.add_argument("--out", type=Path, default=Path("study"), help="output directory (default study/)")
    parser.add_argument("--seed", type=int, default=1, help="seed of run 0; run i uses seed + i")
    parser.add_argument("--scene", type=Path, default=None, help="scene YAML (default: built-in intersection)")
    parser.add_argument("--params", type=Path, default=None, help="ROS parameter file (estimator/tracker settings)")
    parser.add_argument("--max-exchanges", type=int, default=None, help="truncate each run (for quick looks)")
    add_engine_arguments(parser)
    args = parser.parse_args(argv)
    try:
        scene: Scene = load_scene(args.scene) if args.scene else default_scene()
        params = load_params(args.params)
        cfg = StudyConfig(runs=args.runs, seed=args.seed, max_exchanges=args.max_exchanges, **params)
    except (StudyError, OSError, ValueError) as exc:
        print(f"v2x-study: {exc}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    cache = None if args.no_cache else (args.cache or args.out / "cache")
    try:
        with interrupts(), engine_from_args(args) as engine:
            _, _, summary = run_study(scene, cfg, engine=engine, cache_dir=cache, progress=Progress("v2x-study"))
    except StudyError as exc:
        print(f"v2x-study: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\n" + interrupted_message("v2x-study", cache, [StudyJob(scene, cfg)]), file=sys.stderr)
        return 130
    wall_s = time.monotonic() - t0
    summary["wall_time_s"] = wall_s
    summary["engine"] = engine_name(args)
    files = write_outputs(summary, args.out)
    print(report_markdown(summary))
    print(f"wall time {wall_s:.1f} s on {summary['engine']}; outputs in {args.out}/:")
    for name, path in files.items():
        print(f"  {name}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
