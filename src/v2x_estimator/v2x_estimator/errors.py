"""Errors of v2x_estimator. The message names the field and the offending value."""

from __future__ import annotations

from v2x_msgs_py.errors import V2xError


class EstimatorError(V2xError, ValueError):
    """Bad estimator parameter or input (the message names the field and its value)."""


__all__ = ["EstimatorError"]
