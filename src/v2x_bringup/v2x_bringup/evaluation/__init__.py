"""Evaluation: the ``v2x-score`` scorer, the metrics and the posterior CRB (docs/bags.md, "Scoring").

Modules: ``score`` (``v2x-score``: a recorded run against its truth, without rclpy),
``core.metrics`` (RMSE, percentiles, NEES/NIS with their chi-square bands, CDFs),
``core.bounds`` (the posterior CRB of a pass through a scene). The names below are the API for
the other roles and for users; importing this package imports none of them until first use
(``v2x_bringup.lazy``). Core modules of other roles import ``core.metrics`` and
``core.bounds`` by path.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import exports

if TYPE_CHECKING:
    from .core import bounds, metrics
    from .core.bounds import BOUND_VARIANTS, PRIOR_COVARIANCE, lane_pcrb, position_bound_information, trajectory_pcrb
    from .score import ScoreResult, load_run, score_bag, score_run, write_outputs
    from .score import main as score_main

__all__ = [
    "BOUND_VARIANTS",
    "PRIOR_COVARIANCE",
    "ScoreResult",
    "bounds",
    "lane_pcrb",
    "load_run",
    "metrics",
    "position_bound_information",
    "score_bag",
    "score_main",
    "score_run",
    "trajectory_pcrb",
    "write_outputs",
]

__getattr__ = exports(__name__, __file__)
