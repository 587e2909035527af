"""Pipeline: the ``v2x-pipeline`` harness that runs the whole graph into a bag (docs/pipeline.md).

Modules: ``pipeline`` (``v2x-pipeline``: every node in one process on the ordered executor, or
one process per node with ``--processes``; the run's verdict), ``executor`` (the
SingleThreadedExecutor that serves the nodes in the graph's order). The names below are the API
for users; importing this package imports none of them until first use (``v2x_bringup.lazy``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import exports

if TYPE_CHECKING:
    from .executor import OrderedExecutor
    from .pipeline import (
        GRAPH,
        SERVING_ORDER,
        RunOptions,
        RunVerdict,
        run_in_process,
        run_processes,
        run_verdict,
        study_prior_params,
    )

__all__ = [
    "GRAPH",
    "SERVING_ORDER",
    "OrderedExecutor",
    "RunOptions",
    "RunVerdict",
    "run_in_process",
    "run_processes",
    "run_verdict",
    "study_prior_params",
]

__getattr__ = exports(__name__, __file__)
