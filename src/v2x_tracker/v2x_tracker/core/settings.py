"""Settings of tracker_node beyond the tracker's own (docs/parameters.md).

The node's parameters are the settings of :data:`NODE_SCHEMAS`: these, the tracker's
:class:`~v2x_tracker.core.tracker.TrackerParams`, the shared radio settings
:class:`~v2x_msgs_py.types.SystemConfig` and the time policy
:class:`~v2x_msgs_py.core.timepolicy.StampPolicy`.
"""

from __future__ import annotations

from dataclasses import dataclass

from v2x_msgs_py.core.schema import setting
from v2x_msgs_py.core.timepolicy import StampPolicy
from v2x_msgs_py.types import SystemConfig

from .tracker import TrackerParams


@dataclass(frozen=True)
class TrackerNodeSettings:
    """Pairing of the two links' path sets, predictions, and the per-message path cap."""

    pairing_timeout_s: float = setting(
        0.5, "wait for the other link of an exchange at most this long (steady wall clock)", unit="s", lo=0.001,
        hi=60.0, group="node",
    )
    buffer_size: int = setting(16, "maximum number of exchanges waiting for their pair", unit="1", lo=1, hi=10000,
                               group="node")
    publish_predictions: bool = setting(
        False, "publish predictions every predict_step_s of the node clock on v2x/track_predicted", group="node"
    )
    max_paths: int = setting(32, "a path set with more paths is rejected (bounds the work per message)",
                             unit="paths", lo=1, hi=4096, group="node")


#: Every schema whose settings are tracker_node parameters (one parameter-file section).
NODE_SCHEMAS: tuple[type, ...] = (TrackerNodeSettings, TrackerParams, SystemConfig, StampPolicy)

__all__ = ["NODE_SCHEMAS", "TrackerNodeSettings"]
