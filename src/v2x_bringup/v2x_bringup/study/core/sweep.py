"""The tidy table of a sweep and the slices its figures draw (docs/sweeps.md, "Outputs").

One row per cell x method x LoS identification, with the cell's settings as columns (a
mapping or list value as compact JSON text), the study's statistics of that method
(docs/pipeline.md, "v2x-study"), the cell's position error bounds along the lane
(:mod:`.boundmap`) and its posterior CRB, and the seconds the cell's tasks took.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from v2x_channel_sim.core.scene import Scene
from v2x_channel_sim.core.simulate import trace_trajectory

from ...evaluation.core.bounds import lane_pcrb
from .boundmap import BOUNDS, lane_statistics, map_chunk
from .engine import StudyDone
from .grid import Cell, swept_keys, value_label
from .study import StudyConfig, prior_for_run, tracker_params

#: Statistics per row, from the study summary (``summary`` entry or the method entry).
SUMMARY_STATS: tuple[str, ...] = ("rmse_m", "median_m", "p68_m", "p90_m", "p95_m", "max_m")
METHOD_STATS: tuple[str, ...] = (
    "average_nees",
    "average_nis",
    "los_identification_rate",
    "fraction_without_update",
    "range_rmse_m",
)
FIXED_COLUMNS: tuple[str, ...] = ("cell", "method", "identification", "runs", "exchanges")
#: Percentile-bootstrap interval of the RMSE over runs (:func:`rmse_interval`).
INTERVAL_COLUMNS: tuple[str, ...] = ("rmse_ci95_lo_m", "rmse_ci95_hi_m")
BOOTSTRAP_DRAWS = 2000
BOOTSTRAP_SEED = 20240
#: Identification column of the study's default row (the shipped configuration, summary.json
#: ``default_method``), which has no paper identification.
SHIPPED = "shipped"
#: Columns that measure the machine, not the result (left out when tables are compared).
TIMING_COLUMNS: tuple[str, ...] = ("wall_time_s",)


#: Per cell, along the lane (its first ``max_exchanges`` positions), per bound b (core.boundmap):
#: ``lane_bound_<b>_fraction`` (of the lane with a bound <= 0.5 m), ``lane_bound_<b>_median_m``
#: and ``pcrb_<b>_rms_m``, sqrt(mean_k trace P_k) of the posterior CRB of the pass (the bound
#: on the RMSE column of an unbiased tracker with the study's motion model and prior); and the
#: fraction of the lane behind the array's plane (mirrored fixes).
def bound_columns() -> list[str]:
    per = [f"{prefix}_{b}_{s}" for b in BOUNDS for prefix, s in (("lane_bound", "fraction"),
                                                                   ("lane_bound", "median_m"), ("pcrb", "rms_m"))]
    return [*per, "lane_behind_array_fraction"]


def lane_bound_task(scene: Scene, cfg: StudyConfig) -> dict[str, dict[str, float]]:
    """The lane columns of a cell (:func:`bound_columns`): the bounds at the trajectory's
    positions (:func:`.boundmap.map_chunk`) and the PCRB of the pass
    (:func:`v2x_bringup.evaluation.core.bounds.lane_pcrb`, the tracker's sigma_a and step of ``cfg``)."""
    traced = trace_trajectory(scene)
    k_n = len(traced) if cfg.max_exchanges is None else min(len(traced), cfg.max_exchanges)
    chunk = map_chunk(scene, scene.build_trajectory().positions_m[:k_n], BOUNDS)
    params = tracker_params(cfg.tracker, scene, "eeclb-nlos", "gated", prior_for_run(np.zeros(4), 0))
    out: dict[str, dict[str, float]] = {"lane": {"fraction_behind_array": float(np.mean(chunk["behind"]))}}
    for i, b in enumerate(BOUNDS):
        out[b] = lane_statistics(chunk["bound_m"][:, i])
        pcrb = lane_pcrb(scene, traced, variant=b, sigma_a_mps2=params.sigma_a_mps2,
                         predict_step_s=params.predict_step_s)[:k_n]
        out[b]["pcrb_rms_m"] = float(np.sqrt(np.mean(pcrb**2)))
    return out


def table_columns(keys: Sequence[str]) -> list[str]:
    return [
        "cell", *keys, *FIXED_COLUMNS[1:], *SUMMARY_STATS, *INTERVAL_COLUMNS, *METHOD_STATS, *bound_columns(),
        *TIMING_COLUMNS,
    ]  # fmt: skip


def rmse_interval(errors_m: Any, runs: int, *, level: float = 0.95) -> tuple[float, float]:
    """Percentile-bootstrap interval of the RMSE over all runs and exchanges, resampling whole
    runs (the errors of one run are correlated through its track): ``errors_m`` [runs * K] in
    run-major order (the study's ``errors_m``); BOOTSTRAP_DRAWS draws with a fixed seed, so the
    table stays bit-identical. NaN errors (no estimate) are left out, as in the RMSE."""
    e = np.asarray(errors_m, dtype=np.float64).reshape(runs, -1)
    ok = np.isfinite(e)
    ss = np.where(ok, e * e, 0.0).sum(axis=1)
    n = ok.sum(axis=1)
    if n.sum() == 0:
        return math.nan, math.nan
    idx = np.random.default_rng(BOOTSTRAP_SEED).integers(0, runs, size=(BOOTSTRAP_DRAWS, runs))
    with np.errstate(invalid="ignore", divide="ignore"):
        draws = np.sqrt(ss[idx].sum(axis=1) / n[idx].sum(axis=1))
    draws = draws[np.isfinite(draws)]
    tail = 50.0 * (1.0 - level)
    return float(np.percentile(draws, tail)), float(np.percentile(draws, 100.0 - tail))


def _cell_value(v: Any) -> Any:
    return value_label(v) if isinstance(v, (dict, list, tuple)) else v


def table_rows(
    cells: Sequence[Cell], done: Sequence[StudyDone], bounds: Sequence[dict[str, dict[str, float]]] | None = None
) -> list[dict[str, Any]]:
    """The tidy table (module doc), cells in grid order, methods in the summary's order;
    ``bounds``: per cell, :func:`.boundmap.lane_statistics` per bound (NaN columns without)."""
    keys = swept_keys(list(cells))
    rows: list[dict[str, Any]] = []
    for n, (cell, d) in enumerate(zip(cells, done, strict=True)):
        lane = bounds[n] if bounds is not None else {}
        s = d.summary
        for method_key, entry in s["methods"].items():
            method, _, ident = method_key.partition("/")
            ident = ident or SHIPPED  # the default row: the shipped configuration, its own identification
            row: dict[str, Any] = {"cell": cell.index}
            row.update({k: _cell_value(cell.settings[k]) if k in cell.settings else None for k in keys})
            row.update(method=method, identification=ident, runs=int(s["runs"]), exchanges=int(s["exchanges"]))
            row.update({k: float(entry["summary"][k]) for k in SUMMARY_STATS})
            row["rmse_ci95_lo_m"], row["rmse_ci95_hi_m"] = rmse_interval(entry["errors_m"], int(s["runs"]))
            row.update({k: float(entry[k]) for k in METHOD_STATS})
            for b in BOUNDS:
                stats = lane.get(b, {})
                row[f"lane_bound_{b}_fraction"] = float(stats.get("fraction_at_most_threshold", math.nan))
                row[f"lane_bound_{b}_median_m"] = float(stats.get("median_m", math.nan))
                row[f"pcrb_{b}_rms_m"] = float(stats.get("pcrb_rms_m", math.nan))
            row["lane_behind_array_fraction"] = float(lane.get("lane", {}).get("fraction_behind_array", math.nan))
            row["wall_time_s"] = float(d.compute_s)
            rows.append(row)
    return rows


def columns_of(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> dict[str, list[Any]]:
    """Column-major form of the rows (the Parquet writer's input)."""
    return {c: [r.get(c) for r in rows] for c in columns}


def is_numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def slices(rows: Sequence[dict[str, Any]], key: str, keys: Sequence[str]) -> list[tuple[dict[str, Any], list[Any]]]:
    """The panels of the figure of setting ``key``: one per combination of the other swept
    settings under which ``key`` takes at least two values; each with its ``key`` values in
    grid order. Returns [(the other settings, values)]."""
    others = [k for k in keys if k != key]
    groups: dict[tuple[Any, ...], list[Any]] = {}
    fixed: dict[tuple[Any, ...], dict[str, Any]] = {}
    for r in rows:
        if r.get(key) is None:
            continue
        g = tuple(_hashable(r.get(k)) for k in others)
        fixed.setdefault(g, {k: r.get(k) for k in others})
        vals = groups.setdefault(g, [])
        if not any(_same(r[key], v) for v in vals):
            vals.append(r[key])
    return [(fixed[g], vals) for g, vals in groups.items() if len(vals) >= 2]


def _hashable(v: Any) -> Any:
    return v if not isinstance(v, float) or not math.isnan(v) else "nan"


def _same(a: Any, b: Any) -> bool:
    return bool(a == b)


def select(
    rows: Sequence[dict[str, Any]], where: dict[str, Any], method: str, identification: str, key: str, value: Any
) -> dict[str, Any] | None:
    """The row of ``method``/``identification`` with ``key == value`` and the ``where`` settings."""
    for r in rows:
        if (
            r["method"] == method
            and r["identification"] == identification
            and _same(r.get(key), value)
            and all(_same(r.get(k), v) for k, v in where.items())
        ):
            return r
    return None
