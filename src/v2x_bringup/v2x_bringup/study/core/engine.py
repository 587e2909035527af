r"""Task graphs of the Monte Carlo study and the sweep, and the engines that run them.

A task is a module-level function of picklable arguments; an argument that is the handle of
another task is a dependency. An :class:`Engine` takes tasks and hands back their results as
they finish: :class:`SerialEngine` runs them in this process (the reference), and
``v2x_bringup.study.cluster.DaskEngine`` on Dask distributed (a ``LocalCluster`` by default, or an
existing cluster). The graph, the cache and the arithmetic are the same whichever engine runs
them, and every task is a deterministic function of its arguments (randomness enters only as
seeds), so results are bit-identical serial, on a cluster, resumed from the cache, or after a
worker died and Dask ran its tasks again (docs/sweeps.md, "Engine").

The study of one cell (a scene and a :class:`~.study.StudyConfig`; docs/pipeline.md,
"v2x-study") is the graph

    trace --> pass1[run 0] ... pass1[run M-1] --> mse --> pass2[run 0] ... pass2[run M-1]
      \--> pcrb (the posterior CRB of the pass, :func:`.study.study_pcrb`)

with pass2[i] also taking pass1[i]: BM1's R_k and BM2's R are Monte Carlo moments over ALL
runs' pass-1 fixes (:func:`.study.mse_from_pass1`), so the ``mse`` task depends on every
pass-1 task of its cell and every pass-2 task on ``mse``. The cells of a sweep are one graph,
so one cell's pass 2 runs while another's pass 1 does.

Cache (``cache_dir``): ``run_<key>_<seed>.npz`` holds a run's pass 1 and
``pass2_<key>_<first seed>x<runs>_<seed>.npz`` its pass 2, where ``key`` =
:meth:`.study.StudyConfig.key` hashes the cell's full settings and the code version. Pass 2
also depends on the set of runs (through R), hence the run range in its name. Only the
process that drives the graph reads and writes the cache (the workers of a remote cluster
need no shared file system); a task whose result is in the cache is not submitted at all.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
from v2x_channel_sim.core.scene import Scene
from v2x_channel_sim.core.simulate import trace_trajectory

from .study import (
    RunEstimates,
    StudyConfig,
    TrackOutcome,
    combine,
    load_pass1,
    load_pass2,
    mse_from_pass1,
    pass1,
    pass2,
    save_pass1,
    save_pass2,
    study_pcrb,
)


class Engine(Protocol):
    """Where tasks run. ``submit`` returns a handle at once; a handle given as an argument to
    another ``submit`` is a dependency; ``as_completed`` yields (handle, result) as each of the
    given handles finishes; ``put`` makes a handle of a known value."""

    def submit(self, key: str, fn: Callable[..., Any], *args: Any) -> Any: ...

    def put(self, key: str, value: Any) -> Any: ...

    def as_completed(self, handles: Sequence[Any]) -> Iterator[tuple[Any, Any]]: ...


@dataclass(eq=False)
class _Thunk:
    fn: Callable[..., Any] | None
    args: tuple[Any, ...]
    done: bool = False
    value: Any = None


@dataclass
class SerialEngine:
    """Every task in this process, in submission order (dependencies first); the reference
    the distributed engines are compared with. Tasks with the same key are run once."""

    _tasks: dict[str, _Thunk] = field(default_factory=dict)

    def submit(self, key: str, fn: Callable[..., Any], *args: Any) -> _Thunk:
        return self._tasks.setdefault(key, _Thunk(fn, args))

    def put(self, key: str, value: Any) -> _Thunk:
        return self._tasks.setdefault(key, _Thunk(None, (), True, value))

    def as_completed(self, handles: Sequence[Any]) -> Iterator[tuple[Any, Any]]:
        for h in handles:
            yield h, self._evaluate(h)

    def _evaluate(self, h: _Thunk) -> Any:
        if not h.done:
            assert h.fn is not None
            h.value = h.fn(*(self._evaluate(a) if isinstance(a, _Thunk) else a for a in h.args))
            h.done, h.fn, h.args = True, None, ()
        return h.value


class Timed(NamedTuple):
    """A task's value and the seconds it took where it ran."""

    value: Any
    seconds: float


# --------------------------------------------------------------------------- tasks
def trace_task(scene: Scene) -> list[Any]:
    """The ray tracing of the scene's trajectory, done once per cell."""
    return trace_trajectory(scene)


def pass1_task(scene: Scene, cfg: StudyConfig, run_index: int, traced: Any) -> Timed:
    t0 = time.perf_counter()
    value = pass1(scene, cfg, run_index, traced)
    return Timed(value, time.perf_counter() - t0)


def mse_task(*pass1_results: Timed) -> tuple[dict[str, Any], dict[str, Any]]:
    """BM1's R_k and BM2's R of a cell from all its runs' pass 1 (:func:`.study.mse_from_pass1`)."""
    return mse_from_pass1([p.value for p in pass1_results])


def pass2_task(
    scene: Scene, cfg: StudyConfig, p1: Timed, r: tuple[dict[str, Any], dict[str, Any]]
) -> Timed:
    t0 = time.perf_counter()
    run: RunEstimates = p1.value["run"]
    value = pass2(scene, cfg, run, r[0], r[1])
    return Timed(value, time.perf_counter() - t0)


# --------------------------------------------------------------------------- the study graph
@dataclass(frozen=True)
class StudyJob:
    """One cell: the scene and the study settings."""

    scene: Scene
    cfg: StudyConfig


@dataclass
class StudyDone:
    """A finished cell: every run's estimates and outcomes, the aggregate (:func:`.study.combine`),
    the seconds its tasks took (as recorded when they ran, also for cached ones), and how many
    pass-1 / pass-2 tasks ran (the rest came from the cache)."""

    job: StudyJob
    runs: list[RunEstimates]
    outcomes: list[dict[str, TrackOutcome]]
    summary: dict[str, Any]
    compute_s: float
    computed_pass1: int
    computed_pass2: int


@dataclass(frozen=True)
class TaskCounts:
    """Tasks of a graph: submitted per kind, and found in the cache."""

    submitted: dict[str, int]
    cached: int

    @property
    def total(self) -> int:
        return sum(self.submitted.values())


def cache_paths(cache_dir: Path, job: StudyJob) -> tuple[list[Path], list[Path]]:
    """(pass-1 files, pass-2 files) of every run of a cell (module doc)."""
    cfg = job.cfg
    key = cfg.key(job.scene)
    p1 = [cache_dir / f"run_{key}_{s:06d}.npz" for s in cfg.seeds]
    p2 = [cache_dir / f"pass2_{key}_{cfg.seed}x{cfg.runs}_{s:06d}.npz" for s in cfg.seeds]
    return p1, p2


def interrupted_message(prog: str, cache_dir: Path | None, jobs: Sequence[StudyJob]) -> str:
    """What an interrupted study or sweep tells its user: how many of its runs' pass-1 results are
    in the cache (whole files only; a write cut by the signal is its temporary file) and resume."""
    if cache_dir is None:
        return f"{prog}: interrupted; nothing is cached (--no-cache), a rerun starts again"
    total = done = 0
    for job in jobs:
        p1, _ = cache_paths(cache_dir, job)
        total += len(p1)
        done += sum(1 for path in p1 if path.exists())
    if done == 0:
        return f"{prog}: interrupted before any of the {total} runs finished; nothing to resume in {cache_dir}"
    return f"{prog}: interrupted; {done} of {total} runs are cached in {cache_dir} and resume next time"


def _try_load(path: Path | None, loader: Callable[[Path], tuple[Any, float]]) -> Timed | None:
    if path is None or not path.exists():
        return None
    try:
        value, seconds = loader(path)
    except (OSError, ValueError, KeyError, EOFError):
        path.unlink(missing_ok=True)  # unreadable: computed again
        return None
    return Timed(value, seconds)


def run_studies(
    engine: Engine,
    jobs: Sequence[StudyJob],
    *,
    cache_dir: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
    on_counts: Callable[[TaskCounts], None] | None = None,
) -> list[StudyDone]:
    """Every cell's study as one task graph (module doc) on ``engine``; results in job order.

    ``progress(done, total)`` is called after every finished task, ``on_counts`` once the
    graph is submitted. A finished task's result is written to the cache at once, so an
    interrupted run resumes with what was done."""
    p1_val: list[list[Timed | None]] = []
    p2_val: list[list[Timed | None]] = []
    p1_file: list[list[Path | None]] = []
    p2_file: list[list[Path | None]] = []
    for job in jobs:
        n = job.cfg.runs
        if cache_dir is None:
            f1: list[Path | None] = [None] * n
            f2: list[Path | None] = [None] * n
        else:
            a, b = cache_paths(cache_dir, job)
            f1, f2 = list(a), list(b)
        p1_file.append(f1)
        p2_file.append(f2)
        p2_val.append([_try_load(p, load_pass2) for p in f2])
        p1_val.append([_try_load(p, load_pass1) for p in f1])
    # submit what the cache does not hold; pass 1 is also needed wherever a pass 2 is missing.
    # Cells with equal settings have equal keys and share their tasks.
    handles: dict[str, Any] = {}

    def submit(key: str, fn: Callable[..., Any], *args: Any) -> tuple[Any, bool]:
        new = key not in handles
        if new:
            handles[key] = engine.submit(key, fn, *args)
        return handles[key], new

    pending: dict[Any, list[tuple[str, int, int]]] = {}
    pcrb_handles: list[Any] = [None] * len(jobs)
    submitted = {"trace": 0, "pass1": 0, "mse": 0, "pass2": 0}
    cached = 0
    computed = [{"pass1": 0, "pass2": 0} for _ in jobs]
    seen: set[str] = set()
    for c, job in enumerate(jobs):
        key = job.cfg.key(job.scene)
        if key not in seen:  # cells with equal settings share their results: count them once
            seen.add(key)
            cached += sum(v is not None for v in p1_val[c]) + sum(v is not None for v in p2_val[c])
        need_p2 = [i for i, v in enumerate(p2_val[c]) if v is None]
        need_p1 = [i for i, v in enumerate(p1_val[c]) if v is None]
        traced = None
        if need_p1:
            traced, new = submit(f"trace-{key}", trace_task, job.scene)
            submitted["trace"] += new
        # the PCRB of the pass (deterministic, not cached): beside the runs
        pcrb_handles[c], _ = submit(f"pcrb-{key}", study_pcrb, job.scene, job.cfg, traced)
        if not need_p1 and not need_p2:
            continue
        h1: list[Any] = []
        for i, seed in enumerate(job.cfg.seeds):
            v = p1_val[c][i]
            if v is None:
                h, new = submit(f"pass1-{key}-{seed}", pass1_task, job.scene, job.cfg, i, traced)
                pending.setdefault(h, []).append(("pass1", c, i))
                submitted["pass1"] += new
                computed[c]["pass1"] += new
            elif need_p2:
                h = handles.get(f"pass1-{key}-{seed}")
                if h is None:
                    h = handles[f"pass1-{key}-{seed}"] = engine.put(f"pass1-{key}-{seed}", v)
            else:
                continue
            h1.append(h)
        if not need_p2:
            continue
        runs_key = f"{key}-{job.cfg.seed}x{job.cfg.runs}"
        r, new = submit(f"mse-{runs_key}", mse_task, *h1)
        submitted["mse"] += new
        for i in need_p2:
            h, new = submit(f"pass2-{runs_key}-{job.cfg.seed + i}", pass2_task, job.scene, job.cfg, h1[i], r)
            pending.setdefault(h, []).append(("pass2", c, i))
            submitted["pass2"] += new
            computed[c]["pass2"] += new
    counts = TaskCounts(submitted, cached)
    if on_counts is not None:
        on_counts(counts)
    total = len(pending)
    for done, (handle, result) in enumerate(engine.as_completed(list(pending)), start=1):
        for kind, c, i in pending.pop(handle):
            values, files, save = (p1_val, p1_file, save_pass1) if kind == "pass1" else (p2_val, p2_file, save_pass2)
            values[c][i] = result
            path = files[c][i]
            if path is not None:
                save(path, result.value, compute_s=result.seconds)
        if progress is not None:
            progress(done, total)
    unique = list(dict.fromkeys(pcrb_handles))
    pcrb = dict(engine.as_completed(unique))
    out: list[StudyDone] = []
    for c, job in enumerate(jobs):
        v1 = [v for v in p1_val[c] if v is not None]
        v2 = [v for v in p2_val[c] if v is not None]
        assert len(v1) == len(v2) == job.cfg.runs
        values1, values2 = [v.value for v in v1], [v.value for v in v2]
        runs, outcomes, summary = combine(job.scene, values1, values2, pcrb[pcrb_handles[c]])
        seconds = float(np.sum([v.seconds for v in v1]) + np.sum([v.seconds for v in v2]))
        out.append(StudyDone(job, runs, outcomes, summary, seconds, computed[c]["pass1"], computed[c]["pass2"]))
    return out
