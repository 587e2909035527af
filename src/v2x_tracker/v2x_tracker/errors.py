"""Errors of v2x_tracker. The message names the offending field and value."""

from __future__ import annotations

from v2x_msgs_py.errors import V2xError


class TrackerError(V2xError, ValueError):
    """Invalid tracker parameter or input (the message names the field)."""


class StampError(TrackerError):
    """A stamp older than or equal to the last processed one (docs/conventions.md, "Tracking filter")."""
