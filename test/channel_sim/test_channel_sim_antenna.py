"""TR 38.901 Table 7.3-1 element pattern and the isotropic pattern."""

from __future__ import annotations

import math

import numpy as np
import pytest
from v2x_channel_sim.core.antenna import gain_db, gain_lin, tr38901_gain_db


def test_boresight_and_half_power_points() -> None:
    assert tr38901_gain_db(0.0, 0.0) == pytest.approx(8.0, abs=1e-14)
    half = math.radians(65.0 / 2)
    for az, el in ((half, 0.0), (-half, 0.0), (0.0, half), (0.0, -half)):
        assert tr38901_gain_db(az, el) == pytest.approx(8.0 - 3.0, abs=1e-12)


def test_front_to_back_and_floor() -> None:
    assert tr38901_gain_db(math.pi, 0.0) == pytest.approx(8.0 - 30.0, abs=1e-12)
    assert tr38901_gain_db(-math.pi, 0.0) == pytest.approx(8.0 - 30.0, abs=1e-12)
    g = tr38901_gain_db(np.linspace(-np.pi, np.pi, 721)[:, None], np.linspace(-np.pi / 2, np.pi / 2, 181)[None, :])
    assert g.max() == pytest.approx(8.0) and g.min() == pytest.approx(-22.0)


def test_separable_sum_below_floor() -> None:
    az, el = math.radians(40.0), math.radians(-30.0)
    expected = 8.0 - (12 * (40 / 65) ** 2 + 12 * (30 / 65) ** 2)
    assert tr38901_gain_db(az, el) == pytest.approx(expected, abs=1e-12)
    # symmetric in az and in el
    assert tr38901_gain_db(-az, -el) == pytest.approx(expected, abs=1e-12)


def test_isotropic_and_names() -> None:
    assert np.all(gain_db("iso", np.ones(5), np.zeros(5)) == 0.0)
    assert gain_lin("tr38901", 0.0, 0.0) == pytest.approx(10**0.8)
    with pytest.raises(ValueError, match="dipole"):
        gain_db("dipole", 0.0, 0.0)
