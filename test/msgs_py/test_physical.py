"""Physical validation at the conversion boundary (docs/reliability.md, "Physical validation"):
the link-budget bounds in closed form, each domain's edges, and errors naming field, index,
value; NaN entries are left to the consumer."""

from __future__ import annotations

import math

import numpy as np
import pytest
from v2x_msgs_py.errors import PhysicalRangeError
from v2x_msgs_py.types import (
    ANTENNA_PAIR_GAIN_BOUND_DB,
    CSI_PATH_BOUND,
    ChannelObservation,
    Link,
    PathSet,
    PhysicalLimits,
    SystemConfig,
)

from v2x_msgs_py import conversions as cv

CFG = SystemConfig()
LIM = PhysicalLimits.for_config(CFG, max_paths=8)


def test_limits_follow_the_link_budget() -> None:
    # P_T = 10 dBm over S = 288 subcarriers: sqrt(1e-2 / 288) sqrt(W) per subcarrier, times 10 (20 dB)
    assert LIM.max_gain == pytest.approx(math.sqrt(1e-2 / 288) * 10 ** (ANTENNA_PAIR_GAIN_BOUND_DB / 20), rel=1e-12)
    sigma = math.sqrt(10 ** (-174 / 10) * 1e-3 * 60e3 * 10 ** 0.8 / 12)
    assert LIM.max_csi == pytest.approx(CSI_PATH_BOUND * LIM.max_gain + 10 * sigma, rel=1e-12)
    assert LIM.delay_period_s == pytest.approx(1 / 60e3, rel=1e-15) and LIM.max_paths == 8


def _paths(**over: object) -> PathSet:
    base = {"delay_s": np.array([1e-7, -2e-7]), "azimuth_rad": np.array([0.3, -math.pi]),
            "elevation_rad": np.array([math.pi / 2, -0.1]), "gain": np.array([1e-6 + 0j, 0.05j])}  # fmt: skip
    base.update(over)  # type: ignore[arg-type]
    return PathSet(Link.UL, 1, **base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("over", "words"),
    [
        ({"delay_s": np.array([1e-7, 1.7e-5])}, "delay_s[1]=1.7e-05 is outside (-1.66667e-05, 1.66667e-05) s"),
        ({"delay_s": np.array([-1.0, 0.0])}, "delay_s[0]=-1.0"),
        ({"azimuth_rad": np.array([0.0, 3.2])}, "azimuth_rad[1]=3.2 is outside [-pi, pi]"),
        ({"elevation_rad": np.array([1.6, 0.0])}, "elevation_rad[0]=1.6 is outside [-pi/2, pi/2]"),
        ({"gain": np.array([0.06 + 0j, 0j])}, "gain[0] has magnitude 0.06 sqrt(W), above the link-budget bound"),
    ],
)
def test_each_domain_names_field_index_and_value(over: dict[str, object], words: str) -> None:
    with pytest.raises(PhysicalRangeError) as exc:
        cv.paths_from_ros(cv.paths_to_ros(_paths(**over)), limits=LIM)
    assert words in str(exc.value), str(exc.value)


def test_edges_pass_nan_is_left_to_the_consumer_and_the_count_is_capped() -> None:
    ok = _paths()  # elevation exactly pi/2, azimuth exactly -pi, |gain| 0.05 < bound
    assert cv.paths_from_ros(cv.paths_to_ros(ok), limits=LIM) == ok
    nan = _paths(delay_s=np.array([np.nan, 1e-7]))
    assert np.isnan(cv.paths_from_ros(cv.paths_to_ros(nan), allow_nonfinite=True, limits=LIM).delay_s[0])
    many = PathSet(Link.UL, 1, np.zeros(9), np.zeros(9), np.zeros(9), np.zeros(9, dtype=np.complex128))
    with pytest.raises(PhysicalRangeError, match=r"width=9: 9 paths in one message exceed max_paths=8"):
        cv.paths_from_ros(cv.paths_to_ros(many), limits=LIM)
    assert len(cv.paths_from_ros(cv.paths_to_ros(many))) == 9  # no limits: no check (bag tools)


def test_csi_of_absurd_magnitude_is_refused() -> None:
    data = np.full((2, 4, 288), 1e-6 + 0j)
    data[1, 2, 7] = 2 * LIM.max_csi
    msg = cv.observation_to_ros(ChannelObservation(Link.UL, 1, data))
    with pytest.raises(PhysicalRangeError, match=r"\(row, subcarrier\) at \(5, 7\) has magnitude"):
        cv.observation_from_ros(msg, limits=LIM)  # row = n_x N_z + n_z = 2 * 2 + 1
    data[1, 2, 7] = 0.99 * LIM.max_csi
    assert cv.observation_from_ros(cv.observation_to_ros(ChannelObservation(Link.UL, 1, data)), limits=LIM)
