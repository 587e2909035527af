"""Errors of v2x_msgs_py. The message text names the field and the offending value."""

from __future__ import annotations


class V2xError(Exception):
    """Base of every error raised by the v2x packages."""


class ValueCheckError(V2xError, ValueError):
    """A core type was built from an ill-formed value (wrong shape, NaN, bad stamp)."""


class SettingError(V2xError, ValueError):
    """A setting (node parameter, parameter-file entry, sweep key) is unknown or ill-valued;
    the message is one line naming where it came from, the setting and the value."""


class MessageError(V2xError, ValueError):
    """A ROS message could not be converted to a core type."""


class EncodingError(MessageError):
    """Wrong ``encoding``, endianness or frame id."""


class ShapeError(MessageError):
    """``height``/``width``/``step``/``data`` sizes do not agree."""


class NonFiniteError(MessageError):
    """A NaN or Inf where a finite number is required."""


class FieldError(MessageError):
    """A PointCloud2 field is missing, mistyped or misplaced."""


class CovarianceError(MessageError):
    """A covariance is not symmetric (or not finite)."""


class PhysicalRangeError(MessageError):
    """A value is finite but outside its physical domain (a delay beyond one period 1/df, an
    angle outside its interval, a gain or CSI magnitude beyond the link budget, too many paths)."""
