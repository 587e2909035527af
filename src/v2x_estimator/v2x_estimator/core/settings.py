"""Settings of estimator_node beyond the estimator's own (docs/parameters.md).

The node's parameters are the settings of :data:`NODE_SCHEMAS`: these, the estimator's
:class:`~v2x_estimator.core.estimator.EstimatorParams`, the shared radio settings
:class:`~v2x_msgs_py.types.SystemConfig` and the time policy
:class:`~v2x_msgs_py.core.timepolicy.StampPolicy`.
"""

from __future__ import annotations

from dataclasses import dataclass

from v2x_msgs_py.core.schema import setting
from v2x_msgs_py.core.timepolicy import StampPolicy
from v2x_msgs_py.types import SystemConfig

from .estimator import EstimatorParams


@dataclass(frozen=True)
class EstimatorNodeSettings:
    """Which link the node serves and how it runs the estimator over a sequence."""

    link: str = setting("ul", "receiving side: ul (RSU array, frame rsu_array) or dl (CRU antenna, cru_antenna)",
                        choices=("ul", "dl"), group="node")
    warm_start: bool = setting(True, "ml: start from the previous exchange", group="node")
    warm_extrapolate: bool = setting(
        True, "ml: extrapolate the last two exchanges' paths linearly to the new stamp", group="node"
    )
    ul_paths_timeout_s: float = setting(
        0.5, "dl with joint_dl: longest wait (steady wall clock) for the same exchange's UL paths on ul_paths; "
        "then the DL alone", unit="s", lo=1e-3, hi=60.0, group="node",
    )
    ul_paths_buffer: int = setting(
        16, "dl with joint_dl: observations waiting for their UL paths (the oldest goes alone beyond it), and UL "
        "path sets waiting for their observation", unit="exchanges", lo=1, hi=10000, group="node",
    )


#: Every schema whose settings are estimator_node parameters (one parameter-file section).
NODE_SCHEMAS: tuple[type, ...] = (EstimatorNodeSettings, EstimatorParams, SystemConfig, StampPolicy)

__all__ = ["NODE_SCHEMAS", "EstimatorNodeSettings"]
