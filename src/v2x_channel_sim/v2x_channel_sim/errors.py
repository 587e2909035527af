"""Errors of v2x_channel_sim. Every message names the offending key (or parameter) and value."""

from __future__ import annotations

from v2x_msgs_py.errors import V2xError


class ChannelSimError(V2xError):
    """Base of the channel simulator's errors."""


class SceneError(ChannelSimError, ValueError):
    """A scene (YAML file or dataclass) is ill formed: the message names the key and the value."""


class TraceError(ChannelSimError, ValueError):
    """A ray-tracing request is ill formed (e.g. a terminal inside a building or below ground)."""


class ParameterError(ChannelSimError, ValueError):
    """A node parameter is invalid; the node refuses to start and names the parameter."""
