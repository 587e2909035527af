"""The joint UL/DL path model's structure: tied_paths builds a DL path set from the UL paths, one
offset and one complex factor (plus DL-only extras), and find_tie recovers exactly that structure
and nothing else (v2x_msgs_py.core.reciprocity)."""

from __future__ import annotations

import numpy as np
from v2x_msgs_py.core import reciprocity as R
from v2x_msgs_py.types import Link, PathSet, SystemConfig

CFG = SystemConfig()
PERIOD = 1.0 / CFG.subcarrier_spacing_hz
W = CFG.bandwidth_hz


def _ul(rng: np.random.Generator, n: int, stamp: int = 7) -> PathSet:
    delay = 2e-7 + rng.uniform(0.0, 3e-7, n)
    gain = (rng.standard_normal(n) + 1j * rng.standard_normal(n)) * 1e-6
    return PathSet(Link.UL, stamp, delay, rng.uniform(-1.0, 1.0, n), rng.uniform(-0.5, 0.2, n), gain)


def test_find_tie_recovers_offset_scale_mapping_and_extras() -> None:
    rng = np.random.default_rng(3)
    for trial in range(20):
        ul = _ul(rng, 1 + trial % 5)
        s = float(rng.uniform(-0.49, 0.49) * PERIOD)  # any offset in the period (wrapped)
        c = complex(rng.standard_normal() + 1j * rng.standard_normal())
        n_extra = trial % 3
        extra_d = rng.uniform(-1e-6, 1e-6, n_extra)
        extra_g = (rng.standard_normal(n_extra) + 1j * rng.standard_normal(n_extra)) * 1e-6
        dl = R.tied_paths(ul, s, c, extra_d, extra_g, PERIOD)
        assert dl.link is Link.DL and dl.stamp_ns == ul.stamp_ns and len(dl) == len(ul) + n_extra
        assert np.all(np.diff(dl.delay_s) >= 0.0) and np.all(dl.azimuth_rad == 0.0)
        tie = R.find_tie(dl, ul, PERIOD, W)
        assert tie is not None
        # s to the rounding of one sum of delays, c to that of one product
        assert abs(float(R.wrap_delay(tie.offset_s - s, PERIOD))) < 1e-20
        assert abs(tie.scale - c) <= 1e-14 * abs(c)
        for i in range(len(ul)):
            k = int(tie.dl_of_ul[i])
            assert abs(float(R.wrap_delay(dl.delay_s[k] - ul.delay_s[i] - s, PERIOD))) < 1e-20
            assert abs(dl.gain[k] - c * ul.gain[i]) <= 1e-14 * abs(c * ul.gain[i])
        assert sorted(tie.extras.tolist()) == sorted(set(range(len(dl))) - set(tie.dl_of_ul.tolist()))
        np.testing.assert_allclose(np.sort(dl.delay_s[tie.extras]), np.sort(R.wrap_delay(extra_d, PERIOD)))


def test_duplicate_ul_paths_each_take_their_own_dl_path() -> None:
    rng = np.random.default_rng(5)
    ul = _ul(rng, 2)
    ul = PathSet(Link.UL, ul.stamp_ns, np.repeat(ul.delay_s[:1], 3), np.zeros(3), np.zeros(3),
                 np.array([1e-6, 1e-6, 0.5e-6]) + 0j)
    dl = R.tied_paths(ul, 3e-8, 0.7 - 0.2j, [], [], PERIOD)
    tie = R.find_tie(dl, ul, PERIOD, W)
    assert tie is not None and sorted(tie.dl_of_ul.tolist()) == [0, 1, 2] and tie.extras.size == 0


def test_a_dl_estimate_made_without_the_ul_is_not_tied() -> None:
    rng = np.random.default_rng(11)
    ul = _ul(rng, 3)
    dl = R.tied_paths(ul, 1e-7, 1.0, [], [], PERIOD)
    # one delay moved by 1e-6 of a cell (5.8e-14 s): far beyond rounding, no tie
    moved = dl.delay_s.copy()
    moved[1] += 1e-6 / W
    assert R.find_tie(PathSet(Link.DL, dl.stamp_ns, moved, dl.azimuth_rad, dl.elevation_rad, dl.gain), ul,
                      PERIOD, W) is None
    # one gain off by 1e-6 relative
    gain = dl.gain.copy()
    gain[2] *= 1.0 + 1e-6
    assert R.find_tie(PathSet(Link.DL, dl.stamp_ns, dl.delay_s, dl.azimuth_rad, dl.elevation_rad, gain), ul,
                      PERIOD, W) is None
    # fewer DL paths than UL paths, an empty UL, a DL of free paths
    assert R.find_tie(dl.subset([0, 1]), ul, PERIOD, W) is None
    assert R.find_tie(dl, PathSet.empty(Link.UL, 7), PERIOD, W) is None
    free = PathSet(Link.DL, 7, ul.delay_s + 1e-7 + rng.uniform(0, 1e-9, 3), np.zeros(3), np.zeros(3), ul.gain)
    assert R.find_tie(free, ul, PERIOD, W) is None


def test_a_single_ul_path_ties_any_dl_path_as_the_per_link_model_does() -> None:
    """With one UL path the joint model has a free DL delay (offset) and gain (factor): any DL
    estimate is that model, so reading it as tied is exact (module docstring)."""
    ul = PathSet(Link.UL, 1, [1e-7], [0.3], [-0.1], [2e-6 + 1e-6j])
    dl = PathSet(Link.DL, 1, [3.1e-7, 4.0e-7], [0.0, 0.0], [0.0, 0.0], [1e-6 + 0j, 3e-7j])
    tie = R.find_tie(dl, ul, PERIOD, W)
    assert tie is not None and tie.extras.size == 1
