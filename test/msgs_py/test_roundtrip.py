"""Core -> message -> core round trips, bit-exact, directly, through rclpy serialisation
bytes and through rosbags deserialisation."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from v2x_msgs_py.types import (
    ChannelObservation,
    DiagnosticLevel,
    DiagnosticReport,
    GroundTruth,
    Link,
    PathSet,
    PositionFix,
    SceneMarkers,
    TrackEstimate,
)

from v2x_msgs_py import conversions as cv

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e12, max_value=1e12)
STAMPS = st.integers(min_value=0, max_value=2**31 * 1_000_000_000 - 1)


def _complex_array(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    return st.tuples(
        hnp.arrays(np.float64, shape, elements=FINITE), hnp.arrays(np.float64, shape, elements=FINITE)
    ).map(lambda ri: ri[0] + 1j * ri[1])


def _through_bytes(msg: Any) -> tuple[Any, Any]:
    """The message after rclpy serialisation, and the same bytes decoded by rosbags."""
    raw = serialize_message(msg)
    again = deserialize_message(raw, type(msg))
    msgtype = type(msg).__module__.split(".")[0] + "/msg/" + type(msg).__name__
    return again, TYPESTORE.deserialize_cdr(raw, msgtype)


@st.composite
def observations(draw: st.DrawFn) -> ChannelObservation:
    link = draw(st.sampled_from(list(Link)))
    n_z, n_x = (1, 1) if link is Link.DL else (draw(st.integers(1, 3)), draw(st.integers(1, 5)))
    s = draw(st.integers(1, 40))
    return ChannelObservation(link, draw(STAMPS), draw(_complex_array((n_z, n_x, s))))


@settings(max_examples=40, deadline=None)
@given(observations())
def test_observation_round_trip(obs: ChannelObservation) -> None:
    msg = cv.observation_to_ros(obs)
    assert msg.encoding == "64FC2" and msg.step == 16 * msg.width
    n_z = obs.data.shape[0]
    assert cv.observation_from_ros(msg, n_z=n_z) == obs
    for again in _through_bytes(msg):
        assert cv.observation_from_ros(again, n_z=n_z) == obs


def test_image_rows_order_nz_fastest() -> None:
    """Row n_x N_z + n_z of the Image holds element (n_z, n_x) (docs/conventions.md, "ROS 2 contract")."""
    data = np.zeros((2, 4, 3), dtype=np.complex128)
    for nz in range(2):
        for nx in range(4):
            data[nz, nx, :] = 10 * nx + nz
    msg = cv.observation_to_ros(ChannelObservation(Link.UL, 1, data))
    rows = np.frombuffer(bytes(msg.data), dtype="<c16").reshape(8, 3)
    for nz in range(2):
        for nx in range(4):
            assert rows[nx * 2 + nz, 0] == 10 * nx + nz


@st.composite
def path_sets(draw: st.DrawFn) -> PathSet:
    n = draw(st.integers(0, 8))
    arr = hnp.arrays(np.float64, (n,), elements=FINITE)
    return PathSet(
        draw(st.sampled_from(list(Link))), draw(STAMPS), draw(arr), draw(arr), draw(arr), draw(_complex_array((n,)))
    )


@settings(max_examples=40, deadline=None)
@given(path_sets())
def test_paths_round_trip(paths: PathSet) -> None:
    msg = cv.paths_to_ros(paths)
    assert cv.paths_from_ros(msg) == paths
    for again in _through_bytes(msg):
        assert cv.paths_from_ros(again) == paths


def _sym(n: int) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (n, n), elements=st.floats(-1e6, 1e6, allow_nan=False)).map(lambda a: a + a.T)


@settings(max_examples=40, deadline=None)
@given(STAMPS, hnp.arrays(np.float64, (3,), elements=FINITE), _sym(2))
def test_fix_round_trip(stamp: int, pos: np.ndarray, cov: np.ndarray) -> None:
    fix = PositionFix(stamp, pos, cov, dl_index=1, ul_index=2, covariance_mode="eeclb-los")
    msg = cv.fix_to_ros(fix)
    kw = {"dl_index": 1, "ul_index": 2, "covariance_mode": "eeclb-los"}
    assert cv.fix_from_ros(msg, **kw) == fix
    for again in _through_bytes(msg):
        assert cv.fix_from_ros(again, **kw) == fix


@settings(max_examples=40, deadline=None)
@given(STAMPS, hnp.arrays(np.float64, (4,), elements=FINITE), _sym(2), _sym(2), FINITE, st.booleans())
def test_track_round_trip(
    stamp: int, state: np.ndarray, p_pos: np.ndarray, p_vel: np.ndarray, h: float, up: bool
) -> None:
    cov = np.zeros((4, 4))
    cov[:2, :2], cov[2:, 2:] = p_pos, p_vel
    track = TrackEstimate(stamp, state, cov, h, up)
    msg = cv.track_to_ros(track)
    assert msg.header.frame_id == "map" and msg.child_frame_id == "cru"
    assert cv.track_from_ros(msg, updated=up) == track
    for again in _through_bytes(msg):
        assert cv.track_from_ros(again, updated=up) == track


def test_track_cross_covariance_is_not_carried() -> None:
    cov = np.eye(4)
    cov[0, 2] = cov[2, 0] = 0.5
    back = cv.track_from_ros(cv.track_to_ros(TrackEstimate(5, np.zeros(4), cov)))
    assert back.covariance[0, 2] == 0.0 and back.covariance[0, 0] == 1.0


@settings(max_examples=40, deadline=None)
@given(STAMPS, hnp.arrays(np.float64, (3,), elements=FINITE), hnp.arrays(np.float64, (3,), elements=FINITE))
def test_truth_round_trip(stamp: int, pos: np.ndarray, vel: np.ndarray) -> None:
    truth = GroundTruth(stamp, pos, vel, exchange_index=7, clock_bias_s=1e-7)
    msg = cv.truth_to_ros(truth)
    kw = {"exchange_index": 7, "clock_bias_s": 1e-7}
    assert cv.truth_from_ros(msg, **kw) == truth
    for again in _through_bytes(msg):
        assert cv.truth_from_ros(again, **kw) == truth


TEXT = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=12)


@settings(max_examples=30, deadline=None)
@given(
    STAMPS,
    st.lists(
        st.builds(
            DiagnosticReport,
            name=TEXT,
            level=st.sampled_from(list(DiagnosticLevel)),
            message=TEXT,
            values=st.lists(st.tuples(TEXT, TEXT), max_size=4).map(tuple),
            hardware_id=TEXT,
        ),
        max_size=4,
    ),
)
def test_diagnostics_round_trip(stamp: int, reports: list[DiagnosticReport]) -> None:
    msg = cv.diagnostics_to_ros(stamp, reports)
    assert cv.diagnostics_from_ros(msg) == (stamp, reports)
    for again in _through_bytes(msg):
        assert cv.diagnostics_from_ros(again) == (stamp, reports)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 5), st.integers(0, 6), st.data())
def test_scene_round_trip(n_boxes: int, n_lane: int, data: st.DataObject) -> None:
    f = st.floats(-1e4, 1e4, allow_nan=False, width=32).map(float)
    scene = SceneMarkers(
        data.draw(hnp.arrays(np.float64, (n_boxes, 3), elements=f)),
        data.draw(hnp.arrays(np.float64, (n_boxes, 3), elements=f)),
        data.draw(hnp.arrays(np.float64, (3,), elements=f)),
        data.draw(hnp.arrays(np.float64, (n_lane, 3), elements=f)),
    )
    msg = cv.scene_to_ros(scene, 11)
    assert cv.scene_from_ros(msg) == scene
    for again in _through_bytes(msg):
        assert cv.scene_from_ros(again) == scene


def test_stamp_split() -> None:
    t = cv.stamp_to_ros(3_000_000_017)
    assert (t.sec, t.nanosec) == (3, 17)
    assert cv.stamp_from_ros(t) == 3_000_000_017


@pytest.mark.parametrize("link", list(Link))
def test_link_travels_in_frame_id(link: Link) -> None:
    paths = PathSet(link, 1, [1e-7], [0.0], [0.0], [1.0 + 0j])
    assert cv.paths_from_ros(cv.paths_to_ros(paths)).link is link
