"""Every malformed message raises a MessageError subclass naming the field and the value."""

from __future__ import annotations

import math

import numpy as np
import pytest
from v2x_msgs_py.errors import (
    CovarianceError,
    EncodingError,
    FieldError,
    MessageError,
    NonFiniteError,
    ShapeError,
    ValueCheckError,
)
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, PositionFix, TrackEstimate

from v2x_msgs_py import conversions as cv


def _image(link: Link = Link.UL) -> object:
    shape = (2, 4, 6) if link is Link.UL else (1, 1, 6)
    return cv.observation_to_ros(ChannelObservation(link, 10, np.ones(shape, dtype=np.complex128)))


def _cloud() -> object:
    return cv.paths_to_ros(PathSet(Link.UL, 10, [1e-7, 2e-7], [0.1, 0.2], [0.0, -0.1], [1 + 1j, 2.0]))


def test_errors_share_one_base() -> None:
    for cls in (EncodingError, ShapeError, NonFiniteError, FieldError, CovarianceError):
        assert issubclass(cls, MessageError)


def test_image_wrong_encoding() -> None:
    msg = _image()
    msg.encoding = "32FC2"
    with pytest.raises(EncodingError, match=r"encoding='32FC2'"):
        cv.observation_from_ros(msg)


def test_image_big_endian() -> None:
    msg = _image()
    msg.is_bigendian = 1
    with pytest.raises(EncodingError, match="is_bigendian=1"):
        cv.observation_from_ros(msg)


def test_image_step_mismatch() -> None:
    msg = _image()
    msg.step = 15 * msg.width
    with pytest.raises(ShapeError, match=r"step=90 does not match 16 \* width = 96"):
        cv.observation_from_ros(msg)


def test_image_height_mismatch() -> None:
    msg = _image()
    msg.height = 7
    with pytest.raises(ShapeError, match=r"data has 768 bytes, expected step \* height = 672"):
        cv.observation_from_ros(msg)


def test_image_height_not_multiple_of_nz() -> None:
    msg = _image()
    with pytest.raises(ShapeError, match="height=8 is not a multiple of n_z=3"):
        cv.observation_from_ros(msg, n_z=3)


def test_image_dl_height() -> None:
    msg = _image()
    msg.header.frame_id = "cru_antenna"
    with pytest.raises(ShapeError, match="height=8 on the DL"):
        cv.observation_from_ros(msg)


def test_image_unknown_frame() -> None:
    msg = _image()
    msg.header.frame_id = "camera"
    with pytest.raises(EncodingError, match="frame_id='camera'"):
        cv.observation_from_ros(msg)


def test_image_nan() -> None:
    msg = _image()
    raw = bytearray(bytes(msg.data))
    raw[16:24] = np.float64(np.nan).tobytes()
    msg.data = bytes(raw)
    with pytest.raises(
        NonFiniteError, match=r"Image.data \(row, subcarrier\) holds a non-finite value \(nan\+0j\) at index \(0, 1\)"
    ):
        cv.observation_from_ros(msg)


def test_cloud_missing_field() -> None:
    msg = _cloud()
    msg.fields = [f for f in msg.fields if f.name != "gain_im"]
    with pytest.raises(FieldError, match="lacks 'gain_im'"):
        cv.paths_from_ros(msg)


def test_cloud_mistyped_field() -> None:
    msg = _cloud()
    msg.fields[0].datatype = 7  # FLOAT32
    with pytest.raises(FieldError, match="'delay_s' has datatype=7"):
        cv.paths_from_ros(msg)


def test_cloud_field_outside_point() -> None:
    msg = _cloud()
    msg.fields[4].offset = 36
    with pytest.raises(FieldError, match="'gain_im' offset=36 outside point_step=40"):
        cv.paths_from_ros(msg)


def test_cloud_data_size() -> None:
    msg = _cloud()
    msg.data = bytes(bytes(msg.data)[:-8])
    with pytest.raises(ShapeError, match="data has 72 bytes"):
        cv.paths_from_ros(msg)


def test_cloud_row_step() -> None:
    msg = _cloud()
    msg.row_step = 10
    with pytest.raises(ShapeError, match="row_step=10"):
        cv.paths_from_ros(msg)


def test_cloud_nan_raises_unless_allowed() -> None:
    msg = _cloud()
    raw = bytearray(bytes(msg.data))
    raw[40:48] = np.float64(math.inf).tobytes()
    msg.data = bytes(raw)
    with pytest.raises(NonFiniteError, match=r"field 'delay_s' holds a non-finite value inf at index \(1,\)"):
        cv.paths_from_ros(msg)
    kept = cv.paths_from_ros(msg, allow_nonfinite=True)
    assert kept.finite_mask().tolist() == [True, False]


def test_fix_asymmetric_covariance() -> None:
    msg = cv.fix_to_ros(PositionFix(1, [1.0, 2.0, 1.5], np.eye(2)))
    cov = list(msg.pose.covariance)
    cov[1] = 0.3
    msg.pose.covariance = cov
    with pytest.raises(CovarianceError, match=r"not symmetric: \[0,1\]=0.3 but \[1,0\]=0.0"):
        cv.fix_from_ros(msg)


def test_fix_nan_position() -> None:
    msg = cv.fix_to_ros(PositionFix(1, [1.0, 2.0, 1.5], np.eye(2)))
    msg.pose.pose.position.x = math.nan
    with pytest.raises(NonFiniteError, match="pose.pose.position"):
        cv.fix_from_ros(msg)


def test_track_wrong_frame_and_nan_covariance() -> None:
    msg = cv.track_to_ros(TrackEstimate(1, np.zeros(4), np.eye(4)))
    msg.header.frame_id = "odom"
    with pytest.raises(EncodingError, match="frame_id='odom'"):
        cv.track_from_ros(msg)
    msg.header.frame_id = "map"
    cov = list(msg.twist.covariance)
    cov[7] = math.nan
    msg.twist.covariance = cov
    with pytest.raises(NonFiniteError, match="twist.covariance"):
        cv.track_from_ros(msg)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"stamp_ns": -1}, "stamp_ns=-1"),
        ({"data": np.ones((2, 4))}, r"data has shape \(2, 4\)"),
        ({"data": np.full((1, 1, 3), np.nan)}, "non-finite"),
    ],
)
def test_core_types_validate(kwargs: dict[str, object], pattern: str) -> None:
    base: dict[str, object] = {"link": Link.UL, "stamp_ns": 0, "data": np.ones((1, 1, 3))}
    base.update(kwargs)
    with pytest.raises(ValueCheckError, match=pattern):
        ChannelObservation(**base)  # type: ignore[arg-type]


def test_pathset_length_mismatch() -> None:
    with pytest.raises(ValueCheckError, match=r"azimuth_rad has shape \(1,\), expected \(2,\)"):
        PathSet(Link.UL, 0, [1.0, 2.0], [0.0], [0.0, 0.0], [1.0, 1.0])
