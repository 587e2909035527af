"""Errors of v2x_bringup (recorder, player, bag tools, scoring).

Each message names the file, parameter or field and the offending value.
"""

from __future__ import annotations

from v2x_msgs_py.errors import V2xError


class BringupError(V2xError):
    """Base of the v2x_bringup errors."""


class ParameterError(BringupError, ValueError):
    """A node parameter is invalid; the node refuses to start."""


class MetricsError(BringupError, ValueError):
    """Ill-shaped or ill-valued input to a metric."""


class BagError(BringupError):
    """A bag is missing, empty, corrupt or lacks what a tool needs."""


class McapFormatError(BagError):
    """An MCAP file is not well formed (bad magic, truncated before its first chunk...)."""


class OutputExistsError(BringupError):
    """An output file exists and ``--force`` was not given."""
