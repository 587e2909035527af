"""The Dask engine of ``v2x-study``, ``v2x-sweep`` and ``v2x-map`` (docs/sweeps.md, "Engine").

:func:`open_engine` gives an engine for the task graphs of :mod:`.core.engine`:

- ``workers=0``: :class:`~.core.engine.SerialEngine`, every task in this process;
- no ``scheduler``: a Dask ``LocalCluster`` on this machine: ``workers`` processes with one
  thread each and BLAS pinned to one thread (OPENBLAS/OMP/MKL_NUM_THREADS=1), scheduler,
  workers, nannies and dashboard all bound to 127.0.0.1 (Dask's own default dashboard
  address listens on every interface);
- ``scheduler="tcp://HOST:8786"``: an existing cluster (``dask scheduler`` and ``dask worker``
  processes with this project's packages installed), nothing else changes;
- ``scheduler="tls://HOST:8786"``: the same over TLS, with distributed's TLS settings read
  from the file ``tls_config`` names (a Dask configuration fragment, docs/sweeps.md,
  "Security").

The workers must run the same code as this process: their :func:`~.core.codeversion.code_versions`
is checked at connection, since it is part of every cache key.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any, TextIO

import yaml

from ..errors import StudyError
from .core.codeversion import code_versions
from .core.engine import Engine, SerialEngine

#: Environment of every worker process: BLAS on one thread (one task per core).
WORKER_ENV: dict[str, str] = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
LOOPBACK = "127.0.0.1"
DEFAULT_DASHBOARD = f"{LOOPBACK}:8787"


class Progress:
    """A one-line progress bar on stderr (done/total, elapsed, estimated time left)."""

    def __init__(self, label: str, stream: TextIO = sys.stderr, *, interval_s: float = 0.25) -> None:
        self.label, self.stream, self.t0, self.interval_s = label, stream, time.monotonic(), interval_s
        self._last = -math.inf

    def __call__(self, done: int, total: int) -> None:
        now = time.monotonic()
        if done < total and now - self._last < self.interval_s:
            return
        self._last = now
        width = 30
        filled = int(width * done / max(total, 1))
        elapsed = now - self.t0
        eta = elapsed / done * (total - done) if done else 0.0
        self.stream.write(
            f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} "
            f"{elapsed:6.1f} s (eta {eta:5.1f} s)"
        )
        if done == total:
            self.stream.write("\n")
        self.stream.flush()


class DaskEngine:
    """:class:`~.core.engine.Engine` on a ``distributed.Client``: a task is a future with the
    given key (equal keys = one task), dependencies are futures passed as arguments, and a
    worker that dies has its tasks run again elsewhere by the scheduler."""

    def __init__(self, client: Any) -> None:
        self.client = client

    def submit(self, key: str, fn: Callable[..., Any], *args: Any) -> Any:
        return self.client.submit(fn, *args, key=key, pure=False)

    def put(self, key: str, value: Any) -> Any:
        del key  # scattered data get a fresh key from Dask
        return self.client.scatter([value], hash=False)[0]  # a list: never unpack the value itself

    def as_completed(self, handles: Sequence[Any]) -> Iterator[tuple[Any, Any]]:
        from distributed import as_completed

        if not handles:
            return iter(())
        return iter(as_completed(list(handles), with_results=True))


def read_tls_config(path: Path) -> Any:
    """A ``distributed.Security`` from a Dask configuration fragment (docs/sweeps.md,
    "Security"); relative certificate paths are taken from the file's directory."""
    from dask import config as dask_config
    from distributed import Security

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except OSError as exc:
        raise StudyError(f"--tls-config={str(path)!r} cannot be read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise StudyError(f"--tls-config={str(path)!r} is not valid YAML: {exc}") from None
    tls = (((data.get("distributed") or {}).get("comm") or {}).get("tls")) if isinstance(data, dict) else None
    if not isinstance(tls, dict):
        raise StudyError(f"--tls-config={str(path)!r} has no distributed.comm.tls section")
    tls = dict(tls)
    for dotted in ("ca-file", "client.cert", "client.key"):
        head, _, tail = dotted.partition(".")
        holder = tls if not tail else dict(tls.get(head) or {})
        name = holder.get(tail or head)
        if not name:
            if dotted == "client.key":
                continue  # the key may be inside the certificate file
            raise StudyError(f"--tls-config={str(path)!r}: distributed.comm.tls.{dotted} is missing")
        file = (path.parent / str(name)).resolve()
        if not file.is_file():
            raise StudyError(f"--tls-config={str(path)!r}: distributed.comm.tls.{dotted}={name!r} does not exist")
        holder[tail or head] = str(file)
        if tail:
            tls[head] = holder
    merged = dask_config.merge(dask_config.get("distributed.comm.tls"), tls)
    with dask_config.set({"distributed.comm.tls": merged, "distributed.comm.require-encryption": True}):
        return Security()


def _check_versions(client: Any) -> None:
    mine = code_versions()
    theirs = client.run(code_versions)
    bad = {w: v for w, v in theirs.items() if tuple(v) != mine}  # a tuple may travel as a list
    if bad:
        worker, version = next(iter(bad.items()))
        raise StudyError(
            f"worker {worker} runs code version {version}, this process {mine}: install the same "
            f"packages on every worker ({len(bad)} of {len(theirs)} differ)"
        )


@contextmanager
def open_engine(
    *,
    scheduler: str | None = None,
    workers: int = 2,
    tls_config: Path | None = None,
    dashboard_address: str = DEFAULT_DASHBOARD,
    stream: TextIO = sys.stderr,
) -> Iterator[Engine]:
    """The engine of the module doc; prints the scheduler and the dashboard address."""
    if scheduler is not None and not scheduler.startswith(("tcp://", "tls://")):
        raise StudyError(f"--scheduler={scheduler!r} must be tcp://HOST:PORT or tls://HOST:PORT")
    if scheduler is not None and scheduler.startswith("tls://") and tls_config is None:
        raise StudyError(f"--scheduler={scheduler!r} needs --tls-config FILE (distributed's TLS settings)")
    if tls_config is not None and (scheduler is None or not scheduler.startswith("tls://")):
        raise StudyError(f"--tls-config={str(tls_config)!r} applies to a tls:// --scheduler only")
    if scheduler is None and workers < 0:
        raise StudyError(f"--workers={workers} must be >= 0 (0: serial, in this process)")
    if scheduler is None and workers == 0:
        stream.write("engine: serial (this process)\n")
        yield SerialEngine()
        return
    from distributed import Client, LocalCluster

    if scheduler is None:
        os.environ.update(WORKER_ENV)
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host=LOOPBACK,
            scheduler_port=0,
            dashboard_address=dashboard_address,
            worker_dashboard_address=f"{LOOPBACK}:0",
            env=dict(WORKER_ENV),
        )
        try:
            with Client(cluster) as client:
                stream.write(
                    f"engine: LocalCluster, {workers} worker process(es) x 1 thread, scheduler "
                    f"{cluster.scheduler_address}\ndashboard: {client.dashboard_link}\n"
                )
                stream.flush()
                _check_versions(client)
                yield DaskEngine(client)
        finally:
            cluster.close()
        return
    security = read_tls_config(tls_config) if tls_config is not None else None
    try:
        client = Client(scheduler, security=security, timeout="20s")
    except OSError as exc:
        raise StudyError(f"--scheduler={scheduler!r}: cannot connect ({exc})") from None
    with client:
        n = len(client.scheduler_info().get("workers", {}))
        stream.write(f"engine: cluster at {scheduler}, {n} worker(s)\ndashboard: {client.dashboard_link}\n")
        stream.flush()
        _check_versions(client)
        yield DaskEngine(client)


def add_engine_arguments(parser: argparse.ArgumentParser, *, cache: bool = True) -> None:
    """The engine (and cache) options shared by v2x-study, v2x-sweep and v2x-map."""
    g = parser.add_argument_group("engine (docs/sweeps.md)")
    g.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1,
        help="worker processes of the local Dask cluster (default: the cores; 0: serial, in this process)",
    )
    g.add_argument("--scheduler", default=None, help="an existing Dask cluster: tcp://HOST:8786 or tls://HOST:8786")
    g.add_argument("--tls-config", type=Path, default=None, help="distributed's TLS settings for a tls:// scheduler")
    g.add_argument(
        "--dashboard-address", default=DEFAULT_DASHBOARD,
        help=f"local cluster's dashboard (default {DEFAULT_DASHBOARD}; port 0: any free port)",
    )
    if cache:
        g.add_argument("--cache", type=Path, default=None, help="cache directory (default OUT/cache)")
        g.add_argument("--no-cache", action="store_true", help="recompute every task")


def engine_from_args(args: argparse.Namespace) -> AbstractContextManager[Engine]:
    return open_engine(
        scheduler=args.scheduler,
        workers=args.workers,
        tls_config=args.tls_config,
        dashboard_address=args.dashboard_address,
    )


def engine_name(args: argparse.Namespace) -> str:
    """How the reports name the engine: the scheduler address, "serial" or the local cluster."""
    if args.scheduler:
        return str(args.scheduler)
    return "serial" if args.workers == 0 else f"LocalCluster x {args.workers}"


@contextmanager
def interrupts() -> Iterator[None]:
    """SIGINT and SIGTERM raise KeyboardInterrupt inside the block, so that the CLIs close their
    cluster, keep every finished result in the cache and exit 130, also when started as a
    background job (which inherits SIGINT ignored: Python then installs no handler). The
    previous handlers are restored after the block (only the main thread can set them)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in before:
        signal.signal(sig, stop)
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
