"""Study: the paper's Monte Carlo study, parameter sweeps and bound maps on Dask (docs/sweeps.md).

Modules: ``study`` (``v2x-study``), ``sweep`` (``v2x-sweep``), ``maps`` (``v2x-map``),
``cluster`` (the Dask distributed engine: a local cluster or an existing scheduler); the core:
``core.study`` (one run's passes, the methods, the aggregate), ``core.engine`` (the task graph
and its cache), ``core.grid`` (sweep grids), ``core.sweep`` (the sweep's table),
``core.boundmap`` (bound maps), ``core.codeversion`` (the code version in the cache keys). The
names below are the API for the other roles and for users; importing this package imports
none of them until first use (``v2x_bringup.lazy``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import exports

if TYPE_CHECKING:
    from .cluster import open_engine
    from .core.codeversion import code_version
    from .core.engine import SerialEngine, StudyJob, run_studies
    from .core.study import (
        DEFAULT_METHOD,
        METHODS,
        StudyConfig,
        estimate_run,
        estimator_params,
        prior_for_run,
        run_study,
        tracker_params,
    )
    from .maps import compute_map
    from .study import LABELS, load_params
    from .sweep import load_grid

__all__ = [
    "DEFAULT_METHOD",
    "LABELS",
    "METHODS",
    "SerialEngine",
    "StudyConfig",
    "StudyJob",
    "code_version",
    "compute_map",
    "estimate_run",
    "estimator_params",
    "load_grid",
    "load_params",
    "open_engine",
    "prior_for_run",
    "run_studies",
    "run_study",
    "tracker_params",
]

__getattr__ = exports(__name__, __file__)
