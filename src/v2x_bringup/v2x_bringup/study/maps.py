"""``v2x-map``: the position error bound of the RTT fix over a scene's ground plane.

At every grid point the ray-traced paths, the Fisher information of both links and the
equivalent 2 x 2 information of the position (``v2x_bringup.study.core.boundmap``); the map shows
sqrt(trace) of its inverse, the area without LoS marked, and the bounds across and along the
lane. The rows of the grid are tasks on the same engine as ``v2x-sweep`` (a local Dask
cluster by default, ``--scheduler`` for an existing one, ``--workers 0`` in this process).
Writes into ``--out`` (default ``map/``): ``fig_bound_map.png``, ``bound_map.npz``,
``bound_map.csv``, ``lane.csv``, ``summary.json`` and ``report.md`` (docs/sweeps.md,
"Bound maps").
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads BLAS

import argparse  # noqa: E402
import csv  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from v2x_channel_sim.core.scene import Scene, default_scene, load_scene  # noqa: E402

from ..errors import StudyError  # noqa: E402
from ..outputs import jsonable  # noqa: E402
from .cluster import Progress, add_engine_arguments, engine_from_args, engine_name, interrupts  # noqa: E402
from .core import boundmap as bm  # noqa: E402
from .core.codeversion import MAP_ROOTS, code_version  # noqa: E402
from .core.engine import Engine  # noqa: E402

LABELS = {
    "los": "LoS only",
    "scene": "all paths, bounces following the position (scene known)",
    "free": "all paths, free nuisance",
}


def compute_map(
    engine: Engine, scene: Scene, grid: bm.MapGrid, *, bounds: tuple[str, ...] = bm.GRID_BOUNDS, progress: Any = None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the map [Ny, Nx, ...] of ``bounds``, the lane [K, ...] of every bound, each with its
    ``bounds`` names): one task per grid row and one for the trajectory's own positions."""
    text = f"{scene!r}{grid.x_m.tobytes()!r}{grid.height_m!r}{bounds!r}{code_version(MAP_ROOTS)}"
    key = hashlib.sha256(text.encode()).hexdigest()[:16]
    lane_pts = scene.build_trajectory().positions_m
    handles = [engine.submit(f"map-{key}-{j}", bm.map_chunk, scene, grid.row(j), bounds) for j in range(grid.shape[0])]
    lane_h = engine.submit(f"map-{key}-lane", bm.map_chunk, scene, lane_pts, bm.BOUNDS)
    index = {h: j for j, h in enumerate(handles)}
    rows: list[Any] = [None] * len(handles)
    lane: dict[str, Any] = {}
    total = len(handles) + 1
    for done, (h, value) in enumerate(engine.as_completed([*handles, lane_h]), start=1):
        if h is lane_h:
            lane = value
        else:
            rows[index[h]] = value
        if progress is not None:
            progress(done, total)
    lane["position_m"] = lane_pts
    lane["bounds"] = np.array(bm.BOUNDS)
    m = bm.stack_chunks(rows, grid.shape)
    m["bounds"] = np.array(bounds)
    return m, lane


def write_npz_csv(grid: bm.MapGrid, m: dict[str, Any], lane: dict[str, Any], out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    arrays: dict[str, Any] = {"x_m": grid.x_m, "y_m": grid.y_m, "height_m": np.array(grid.height_m)}
    arrays.update({k: v for k, v in m.items()})
    arrays.update({f"lane_{k}": v for k, v in lane.items()})
    files["bound_map_npz"] = out / "bound_map.npz"
    np.savez_compressed(files["bound_map_npz"], **arrays)
    cols = ["x_m", "y_m", "inside", "los", "behind", "n_paths"]
    grid_bounds = [str(b) for b in m["bounds"]]
    for b in grid_bounds:
        cols += [f"bound_{b}_m", f"lateral_{b}_m", f"along_{b}_m"]
    xx, yy = np.meshgrid(grid.x_m, grid.y_m)
    files["bound_map_csv"] = out / "bound_map.csv"
    with files["bound_map_csv"].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for j in range(grid.shape[0]):
            for i in range(grid.shape[1]):
                row: list[Any] = [f"{xx[j, i]:.6g}", f"{yy[j, i]:.6g}", int(m["inside"][j, i]), int(m["los"][j, i]),
                                  int(m["behind"][j, i]), int(m["n_paths"][j, i])]
                for bi in range(len(grid_bounds)):
                    row += [f"{m[k][j, i, bi]:.6g}" for k in ("bound_m", "lateral_m", "along_m")]
                w.writerow(row)
    files["lane_csv"] = out / "lane.csv"
    with files["lane_csv"].open("w", newline="") as fh:
        w = csv.writer(fh)
        names = [f"{k}_{b}_m" for b in bm.BOUNDS for k in ("bound", "lateral", "along")]
        w.writerow(["x_m", "y_m", "los", "behind", *names])
        for k in range(lane["position_m"].shape[0]):
            p = lane["position_m"][k]
            vals = [f"{lane[n][k, b]:.6g}" for b in range(len(bm.BOUNDS)) for n in ("bound_m", "lateral_m", "along_m")]
            w.writerow([f"{p[0]:.6g}", f"{p[1]:.6g}", int(lane["los"][k]), int(lane["behind"][k]), *vals])
    return files


def write_figure(scene: Scene, grid: bm.MapGrid, m: dict[str, Any], out: Path, *, vmin_m: float = 1e-3,
                 vmax_m: float = 1e2) -> Path:
    """Four panels on a log colour scale: the scene's bound (all paths, bounces following the
    position; the first of the grid's bounds if it has no ``scene``), the LoS-only bound, and the
    scene's across and along the lane; buildings, lane, RSU, its boresight and the array's plane
    drawn, the area without LoS hatched."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Rectangle

    names = [str(b) for b in m["bounds"]]
    main_b = names.index("scene") if "scene" in names else 0
    los_b = names.index("los") if "los" in names else main_b
    panels = [
        ("bound_m", main_b, f"sqrt(tr J^-1), {LABELS[names[main_b]]}"),
        ("bound_m", los_b, f"sqrt(tr J^-1), {LABELS[names[los_b]]}"),
        ("lateral_m", main_b, "across the lane"),
        ("along_m", main_b, "along the lane"),
    ]
    fig, axes = plt.subplots(2, 2, figsize=(11, 10), sharex=True, sharey=True, layout="constrained")
    lane = scene.build_trajectory().positions_m
    rsu = scene.rsu_position
    bore = bm.boresight(scene)
    plane = np.array([bore[1], -bore[0]]) / max(float(np.hypot(bore[0], bore[1])), 1e-12)  # array plane at z
    norm = LogNorm(vmin=vmin_m, vmax=vmax_m)
    image: Any = None
    for ax, (name, b, title) in zip(axes.ravel(), panels, strict=True):
        val = np.clip(np.where(np.isfinite(m[name][..., b]), m[name][..., b], vmax_m), vmin_m, vmax_m)
        val = np.where(m["inside"], np.nan, val)
        image = ax.pcolormesh(grid.x_m, grid.y_m, val, norm=norm, cmap="viridis", shading="nearest")
        no_los = (~m["los"] & ~m["inside"]).astype(float)
        if np.any(no_los):
            ax.contourf(grid.x_m, grid.y_m, no_los, levels=[0.5, 1.5], colors="none", hatches=["////"])
            ax.contour(grid.x_m, grid.y_m, no_los, levels=[0.5], colors="w", linewidths=0.6)
        for box in scene.boxes:
            lo, hi = box.lo_m, box.hi_m
            ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fc="0.75", ec="0.3", lw=0.8))
        ax.plot(lane[:, 0], lane[:, 1], "-", color="tab:red", lw=1.2, label="lane")
        ax.plot(rsu[0] + 200 * np.array([-plane[0], plane[0]]), rsu[1] + 200 * np.array([-plane[1], plane[1]]), "--",
                color="tab:orange", lw=0.9, label="array plane (behind it: mirrored fixes)")
        ax.set_xlim(grid.x_m[0], grid.x_m[-1])
        ax.set_ylim(grid.y_m[0], grid.y_m[-1])
        ax.plot(rsu[0], rsu[1], "^", color="tab:orange", ms=9, mec="k", label="RSU")
        ax.annotate("", xy=(rsu[0] + 15 * bore[0], rsu[1] + 15 * bore[1]), xytext=(rsu[0], rsu[1]),
                    arrowprops={"arrowstyle": "->", "color": "tab:orange", "lw": 1.6})
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal")
    for ax in axes[1]:
        ax.set_xlabel("x [m]")
    for ax in axes[:, 0]:
        ax.set_ylabel("y [m]")
    axes[0, 0].legend(loc="lower left", fontsize=7)
    fig.colorbar(image, ax=axes, shrink=0.8, label="position error bound [m] (hatched: no LoS)")
    fig.suptitle(f"{scene.name}: RTT fix bound at height {grid.height_m:g} m")
    path = out / "fig_bound_map.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summarise(scene: Scene, grid: bm.MapGrid, m: dict[str, Any], lane: dict[str, Any]) -> dict[str, Any]:
    outdoor = ~m["inside"]
    out: dict[str, Any] = {
        "scene": scene.name,
        "grid": {"nx": grid.shape[1], "ny": grid.shape[0], "height_m": grid.height_m,
                 "x_m": [float(grid.x_m[0]), float(grid.x_m[-1])], "y_m": [float(grid.y_m[0]), float(grid.y_m[-1])]},
        "points": int(m["inside"].size),
        "outdoor_points": int(outdoor.sum()),
        "fraction_outdoor_without_los": float(np.mean(~m["los"][outdoor])) if outdoor.any() else float("nan"),
        "lane_without_los": int(np.sum(~lane["los"])),
        "fraction_outdoor_behind_array": float(np.mean(m["behind"][outdoor])) if outdoor.any() else float("nan"),
        "lane_fraction_behind_array": float(np.mean(lane["behind"])),
        "lane": {b: bm.lane_statistics(lane["bound_m"][:, i]) for i, b in enumerate(bm.BOUNDS)},
        "lane_lateral": {b: bm.lane_statistics(lane["lateral_m"][:, i]) for i, b in enumerate(bm.BOUNDS)},
        "lane_along": {b: bm.lane_statistics(lane["along_m"][:, i]) for i, b in enumerate(bm.BOUNDS)},
    }
    return out


def report_markdown(summary: dict[str, Any], wall_s: float, engine: str) -> str:
    g = summary["grid"]
    lines = [
        f"# Bound map of {summary['scene']}: {g['nx']} x {g['ny']} points at height {g['height_m']:g} m",
        "",
        f"{summary['outdoor_points']} points outside buildings, {100 * summary['fraction_outdoor_without_los']:.1f} % "
        f"of them without LoS; {summary['lane_without_los']} lane positions without LoS; "
        f"{100 * summary['lane_fraction_behind_array']:.0f} % of the lane behind the array's plane (mirrored fixes). "
        f"Wall time {wall_s:.1f} s on {engine}.",
        "",
        "Along the lane (the trajectory's positions):",
        "",
        "| bound | fraction <= 0.5 m | median [m] | p90 [m] | max [m] | across p90 [m] | along p90 [m] |",
        "|---|---|---|---|---|---|---|",
    ]
    for b, s in summary["lane"].items():
        lat, alg = summary["lane_lateral"][b], summary["lane_along"][b]
        lines.append(f"| {LABELS[b]} | {s['fraction_at_most_threshold']:.3f} | {s['median_m']:.4g} | "
                     f"{s['p90_m']:.4g} | {s['max_m']:.4g} | {lat['p90_m']:.4g} | {alg['p90_m']:.4g} |")
    lines += ["", "![bound map](fig_bound_map.png)"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="v2x-map", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", type=Path, default=None, help="scene YAML (default: built-in intersection)")
    parser.add_argument("--resolution", type=float, default=1.0, help="grid spacing [m] (default 1)")
    parser.add_argument("--height", type=float, default=None, help="CRU antenna height above the ground [m] "
                        "(default: the trajectory's)")
    parser.add_argument("--extent", type=float, nargs=4, default=None, metavar=("XMIN", "XMAX", "YMIN", "YMAX"),
                        help="area [m] (default: the buildings, the RSU and the lane)")
    parser.add_argument("--bounds", default=",".join(bm.GRID_BOUNDS),
                        help=f"bounds of the grid, comma-separated from {','.join(bm.BOUNDS)} (default "
                        f"{','.join(bm.GRID_BOUNDS)}; the lane always gets all)")
    parser.add_argument("--out", type=Path, default=Path("map"), help="output directory (default map/)")
    add_engine_arguments(parser, cache=False)
    args = parser.parse_args(argv)
    try:
        scene = load_scene(args.scene) if args.scene else default_scene()
        grid = bm.map_grid(scene, resolution_m=args.resolution, height_m=args.height,
                           extent_m=tuple(args.extent) if args.extent else None)
        bounds = tuple(b.strip() for b in str(args.bounds).split(",") if b.strip())
        bad = [b for b in bounds if b not in bm.BOUNDS]
        if bad or not bounds:
            raise StudyError(f"--bounds={args.bounds!r}: {bad or 'none'} not among {list(bm.BOUNDS)}")
    except (StudyError, OSError, ValueError) as exc:
        print(f"v2x-map: {exc}", file=sys.stderr)
        return 2
    print(f"v2x-map: {grid.shape[1]} x {grid.shape[0]} points of {scene.name}", file=sys.stderr)
    t0 = time.monotonic()
    try:
        with interrupts(), engine_from_args(args) as engine:
            m, lane = compute_map(engine, scene, grid, bounds=bounds, progress=Progress("v2x-map"))
    except StudyError as exc:
        print(f"v2x-map: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nv2x-map: interrupted", file=sys.stderr)
        return 130
    wall_s = time.monotonic() - t0
    engine_label = engine_name(args)
    files = write_npz_csv(grid, m, lane, args.out)
    files["fig_bound_map"] = write_figure(scene, grid, m, args.out)
    summary = summarise(scene, grid, m, lane)
    summary.update(wall_time_s=wall_s, engine=engine_label)
    files["summary_json"] = args.out / "summary.json"
    files["summary_json"].write_text(json.dumps(jsonable(summary), indent=2, allow_nan=True))
    files["report_md"] = args.out / "report.md"
    files["report_md"].write_text(report_markdown(summary, wall_s, engine_label))
    print(files["report_md"].read_text())
    for k, p in files.items():
        print(f"  {k}: {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
