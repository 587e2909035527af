"""Shared vocabulary of the v2x packages: core types, the observation model, ROS conversions."""

from __future__ import annotations

from .errors import MessageError, V2xError, ValueCheckError
from .types import (
    ChannelObservation,
    DiagnosticLevel,
    DiagnosticReport,
    GroundTruth,
    Link,
    PathSet,
    PositionFix,
    SceneMarkers,
    SystemConfig,
    TrackEstimate,
)

__all__ = [
    "ChannelObservation",
    "DiagnosticLevel",
    "DiagnosticReport",
    "GroundTruth",
    "Link",
    "MessageError",
    "PathSet",
    "PositionFix",
    "SceneMarkers",
    "SystemConfig",
    "TrackEstimate",
    "V2xError",
    "ValueCheckError",
]
