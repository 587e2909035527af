"""``v2x-sweep GRID.yaml``: a grid of Monte Carlo studies on a Dask cluster (docs/sweeps.md).

Every (cell, run) is a task of one graph (``v2x_bringup.study.core.engine``): a local cluster of
``--workers`` processes by default, ``--scheduler tcp://HOST:8786`` for an existing cluster,
``--workers 0`` in this process. Results are cached by content (the cell's full settings, the
seed and the code version), so an interrupted sweep resumes and an extended grid reuses every
finished run. Writes into ``--out`` (default ``sweep/``): ``table.csv`` and ``table.parquet``
(one row per cell x method x identification), ``fig_<setting>.png`` per swept setting (RMSE
against the value, one line per method), ``summary.json`` and ``report.md``.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads BLAS

import argparse  # noqa: E402
import csv  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from v2x_channel_sim.core.scene import default_scene  # noqa: E402

from ..errors import StudyError  # noqa: E402
from ..outputs import jsonable  # noqa: E402
from .cluster import Progress, add_engine_arguments, engine_from_args, engine_name, interrupts  # noqa: E402
from .core import boundmap as bm  # noqa: E402
from .core import sweep as table  # noqa: E402
from .core.codeversion import MAP_ROOTS, code_version  # noqa: E402
from .core.engine import Engine, StudyDone, StudyJob, TaskCounts, interrupted_message, run_studies  # noqa: E402
from .core.grid import Base, Cell, GridError, expand, scene_to_dict, swept_keys, value_label  # noqa: E402
from .core.study import DEFAULT_METHOD, without_errors  # noqa: E402
from .study import LABELS, load_params  # noqa: E402


def _int_field(data: dict[str, Any], key: str, default: int | None, minimum: int) -> int | None:
    v = data.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise GridError(f"grid: {key}: {v!r} must be an int >= {minimum}")
    return v


def load_grid(
    path: Path, *, runs: int | None = None, seed: int | None = None, max_exchanges: int | None = None
) -> tuple[dict[str, Any], list[Cell]]:
    """The grid file's mapping and its validated cells (core.grid module doc)."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise GridError(f"grid file {str(path)!r} cannot be read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise GridError(f"grid file {str(path)!r} is not valid YAML: {first}") from None
    if not isinstance(data, dict):
        raise GridError(f"grid file {str(path)!r}: {data!r} must be a mapping with a grid: or a cells: section")
    here = path.parent
    scene_data: dict[str, Any]
    if data.get("scene"):
        scene_file = here / str(data["scene"])
        try:
            scene_data = yaml.safe_load(scene_file.read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as exc:
            raise GridError(f"grid: scene: {str(scene_file)!r} cannot be read as YAML ({exc})") from None
        if not isinstance(scene_data, dict):
            raise GridError(f"grid: scene: {str(scene_file)!r} is not a scene mapping")
    else:
        scene_data = scene_to_dict(default_scene())
    params_file = here / str(data["params"]) if data.get("params") else None
    if params_file is not None and not params_file.is_file():
        raise GridError(f"grid: params: {str(params_file)!r} does not exist")
    try:
        params = load_params(params_file)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise GridError(f"grid: params: {exc}") from None
    base = Base(
        scene=scene_data,
        estimator=params["estimator"],
        tracker=params["tracker"],
        default_tracker=params.get("default_tracker", {}),
        runs=runs if runs is not None else int(_int_field(data, "runs", 100, 1) or 100),
        seed=seed if seed is not None else int(_int_field(data, "seed", 1, 0) or 0),
        max_exchanges=max_exchanges if max_exchanges is not None else _int_field(data, "max_exchanges", None, 2),
    )
    return data, expand(data, base)


def submit_lane_bounds(engine: Engine, cells: Sequence[Cell]) -> list[Any]:
    """Per cell, the task of its lane columns (core.sweep.lane_bound_task: the bounds along the
    lane and the PCRB of the pass; one per distinct scene, tracker and truncation). Submitted
    before the studies, they run beside them."""
    handles: dict[str, Any] = {}
    out = []
    for c in cells:
        text = f"{c.scene!r}{c.cfg.tracker!r}{c.cfg.max_exchanges}{code_version(MAP_ROOTS)}"
        key = f"lane-bound-{hashlib.sha256(text.encode()).hexdigest()[:16]}"
        if key not in handles:
            handles[key] = engine.submit(key, table.lane_bound_task, c.scene, c.cfg)
        out.append(handles[key])
    return out


def gather(engine: Engine, handles: Sequence[Any]) -> list[Any]:
    """The results of ``handles`` in their order."""
    unique = list(dict.fromkeys(handles))
    got = dict(engine.as_completed(unique))
    return [got[h] for h in handles]


def write_table(rows: list[dict[str, Any]], columns: list[str], out: Path) -> dict[str, Path]:
    """table.csv and table.parquet (same columns; a setting column is numeric where every
    cell gives a number, else text)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "table.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({c: (f"{v:.9g}" if isinstance(v, float) else v) for c, v in r.items()})
    cols = table.columns_of(rows, columns)
    arrays = {}
    for name, values in cols.items():
        present = [v for v in values if v is not None]
        if present and table.is_numeric(present) and not all(isinstance(v, int) for v in present):
            arrays[name] = pa.array([None if v is None else float(v) for v in values], type=pa.float64())
        elif present and table.is_numeric(present):
            arrays[name] = pa.array(values, type=pa.int64())
        else:
            arrays[name] = pa.array([None if v is None else str(v) for v in values], type=pa.string())
    parquet_path = out / "table.parquet"
    pq.write_table(pa.table(arrays), parquet_path)
    return {"table_csv": csv_path, "table_parquet": parquet_path}


def _slug(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", key).strip("_")


def write_figures(rows: list[dict[str, Any]], keys: list[str], out: Path) -> dict[str, Path]:
    """One figure per swept setting: RMSE against its value, one line per method and the
    posterior CRB of the pass (dashed), without gating (left) and gated (middle), and the
    fraction of the lane whose position error bound is <= 0.5 m and that behind the array's
    plane (right); a row of panels per combination of the other settings."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(r["method"] for r in rows))
    files: dict[str, Path] = {}
    for key in keys:
        panels = table.slices(rows, key, keys)
        if not panels:
            continue
        fig, axes = plt.subplots(len(panels), 3, figsize=(14, 3.4 * len(panels)), squeeze=False,
                                 gridspec_kw={"width_ratios": [1, 1, 0.7]}, layout="constrained")
        for (where, values), ax_row in zip(panels, axes, strict=True):
            numeric = table.is_numeric(values)
            x = list(values) if numeric else list(range(len(values)))
            context = ", ".join(f"{k}={value_label(v)}" for k, v in where.items() if v is not None)
            for ax, ident in zip(ax_row[:2], ("earliest", "gated"), strict=True):
                for m in methods:
                    sel = table.SHIPPED if ident == "gated" and m == DEFAULT_METHOD else ident
                    got = [table.select(rows, where, m, sel, key, v) for v in values]
                    y = [r["rmse_m"] if r is not None else float("nan") for r in got]
                    if any(np.isfinite(y)):
                        ax.semilogy(x, y, "o-", ms=3, lw=2.5 if m == DEFAULT_METHOD else 1.5, label=LABELS.get(m, m))
                ref = [table.select(rows, where, methods[0], ident, key, v) for v in values]
                y = [r.get("pcrb_scene_rms_m", float("nan")) if r is not None else float("nan") for r in ref]
                ax.semilogy(x, y, "k--", lw=1.5, label="PCRB (all paths, scene known)")
                ax.set_ylabel("position RMSE [m]")
                ax.set_title(("gated" if ident == "gated" else "no gating") + (f"; {context}" if context else ""),
                             fontsize=8)
            ax = ax_row[2]
            first = [table.select(rows, where, methods[0], "earliest", key, v) for v in values]
            for b, style in zip(bm.BOUNDS, ("s:", "s-", "s-."), strict=False):
                y = [r[f"lane_bound_{b}_fraction"] if r is not None else float("nan") for r in first]
                ax.plot(x, y, style, ms=3, color="k", label=f"bound <= {bm.LANE_THRESHOLD_M:g} m ({b})")
            y = [r["lane_behind_array_fraction"] if r is not None else float("nan") for r in first]
            ax.plot(x, y, "v--", ms=3, color="tab:red", label="behind the array's plane")
            ax.set_ylim(-0.02, 1.02)
            ax.set_ylabel("fraction of the lane")
            ax.set_title("position error bound along the lane", fontsize=8)
            for a in ax_row:
                if not numeric:
                    a.set_xticks(x, [value_label(v) for v in values], rotation=20, fontsize=7)
                elif len(values) <= 12:
                    a.set_xticks(x)
                a.set_xlabel(key)
                a.grid(True, which="both", alpha=0.3)
        axes[0][1].legend(fontsize=7)
        axes[0][2].legend(fontsize=7)
        path = out / f"fig_{_slug(key)}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files[f"fig_{_slug(key)}"] = path
    return files


def report_markdown(
    name: str, cells: Sequence[Cell], done: Sequence[StudyDone], counts: TaskCounts | None, meta: dict[str, Any],
    figures: dict[str, Path],
) -> str:
    keys = swept_keys(list(cells))
    first = done[0].summary
    methods = [k for k in first["methods"] if k.endswith("/gated") or "/" not in k]
    lines = [
        f"# Sweep {name}: {len(cells)} cells x {first['runs']} runs x {first['exchanges']} exchanges",
        "",
        f"Engine: {meta['engine']}; wall time {meta['wall_time_s']:.1f} s.",
    ]
    if counts is not None:
        lines.append(
            f"Tasks run: {counts.submitted['pass1']} pass 1, {counts.submitted['pass2']} pass 2 "
            f"({counts.submitted['mse']} MSE, {counts.submitted['trace']} tracing); {counts.cached} results "
            f"from the cache."
        )
    lines += [
        "",
        "Position RMSE [m] with gated LoS identification (the graph's default; `table.csv` has every "
        "method, identification and statistic), with its 95 % bootstrap interval over runs:",
        "",
        "| cell | " + " | ".join(keys) + " | " + " | ".join(LABELS.get(m.split("/")[0], m) for m in methods) + " |",
        "|---" * (1 + len(keys) + len(methods)) + "|",
    ]
    for c, d in zip(cells, done, strict=True):
        vals = [value_label(c.settings[k]) if k in c.settings else "" for k in keys]
        rmse = []
        for m in methods:
            e = d.summary["methods"][m]
            lo, hi = table.rmse_interval(e["errors_m"], int(d.summary["runs"]))
            rmse.append(f"{e['summary']['rmse_m']:.3f} [{lo:.2g}, {hi:.2g}]")
        lines.append(f"| {c.index} | " + " | ".join(vals) + " | " + " | ".join(rmse) + " |")
    lines += ["", "Average NEES (2 dof) of the same rows:", ""]
    lines += ["| cell | " + " | ".join(LABELS.get(m.split("/")[0], m) for m in methods) + " |",
              "|---" * (1 + len(methods)) + "|"]
    for c, d in zip(cells, done, strict=True):
        lines.append(f"| {c.index} | " + " | ".join(f"{d.summary['methods'][m]['average_nees']:.3g}" for m in methods)
                     + " |")
    lines += [""] + [f"![{k}]({p.name})" for k, p in figures.items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="v2x-sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("grid", type=Path, help="grid file (YAML; docs/sweeps.md)")
    parser.add_argument("--runs", type=int, default=None, help="runs per cell (default: the grid file's, else 100)")
    parser.add_argument("--seed", type=int, default=None, help="seed of run 0 of each cell (default: the file's)")
    parser.add_argument("--max-exchanges", type=int, default=None, help="truncate every run (quick looks)")
    parser.add_argument("--out", type=Path, default=Path("sweep"), help="output directory (default sweep/)")
    add_engine_arguments(parser)
    args = parser.parse_args(argv)
    try:
        if args.runs is not None and args.runs < 1:
            raise StudyError(f"--runs={args.runs} must be >= 1")
        data, cells = load_grid(args.grid, runs=args.runs, seed=args.seed, max_exchanges=args.max_exchanges)
    except StudyError as exc:
        print(f"v2x-sweep: {exc}", file=sys.stderr)
        return 2
    name = str(data.get("name") or args.grid.stem)
    keys = swept_keys(cells)
    cache = None if args.no_cache else (args.cache or args.out / "cache")
    print(f"v2x-sweep: {len(cells)} cells x {cells[0].cfg.runs} runs over {', '.join(keys)}", file=sys.stderr)
    t0 = time.monotonic()
    counts: list[TaskCounts] = []
    try:
        with interrupts(), engine_from_args(args) as engine:
            lane_handles = submit_lane_bounds(engine, cells)
            done = run_studies(
                engine, [StudyJob(c.scene, c.cfg) for c in cells], cache_dir=cache, progress=Progress("v2x-sweep"),
                on_counts=counts.append,
            )
            bounds = gather(engine, lane_handles)
    except StudyError as exc:
        print(f"v2x-sweep: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        jobs = [StudyJob(c.scene, c.cfg) for c in cells]
        print("\n" + interrupted_message("v2x-sweep", cache, jobs), file=sys.stderr)
        return 130
    meta = {
        "engine": engine_name(args),
        "wall_time_s": time.monotonic() - t0,
        "tasks": {"submitted": counts[0].submitted, "cached": counts[0].cached} if counts else None,
    }
    rows = table.table_rows(cells, done, bounds)
    files = write_table(rows, table.table_columns(keys), args.out)
    figures = write_figures(rows, keys, args.out)
    files.update(figures)
    summary = {
        "name": name,
        "grid_file": str(args.grid),
        "settings": keys,
        **meta,
        "cells": [
            {
                "cell": c.index,
                "settings": c.settings,
                "compute_s": d.compute_s,
                "computed": {"pass1": d.computed_pass1, "pass2": d.computed_pass2},
                "summary": without_errors(d.summary),
            }
            for c, d in zip(cells, done, strict=True)
        ],
    }
    files["summary_json"] = args.out / "summary.json"
    files["summary_json"].write_text(json.dumps(jsonable(summary), indent=2, allow_nan=True))
    report = report_markdown(name, cells, done, counts[0] if counts else None, meta, figures)
    files["report_md"] = args.out / "report.md"
    files["report_md"].write_text(report)
    print(report)
    print(f"outputs in {args.out}/:")
    for k, p in files.items():
        print(f"  {k}: {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
