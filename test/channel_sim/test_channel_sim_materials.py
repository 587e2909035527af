"""Materials (ITU-R P.2040-2 Table 3) and Fresnel coefficients against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from v2x_channel_sim.core.materials import (
    EPSILON_0_F_M,
    ITU_MATERIALS,
    SOURCE,
    fresnel_te_tm,
    material_by_name,
    relative_permittivity,
)
from v2x_channel_sim.errors import SceneError


def test_table_has_source_and_required_rows() -> None:
    assert "P.2040-2" in SOURCE and "Table 3" in SOURCE
    for name in ("concrete", "brick", "glass", "wood", "metal", "very_dry_ground", "medium_dry_ground"):
        assert name in ITU_MATERIALS
    assert material_by_name("Very dry ground") is ITU_MATERIALS["very_dry_ground"]
    # the rows of docs/conventions.md, "Frames and geometry"
    c, b = ITU_MATERIALS["concrete"], ITU_MATERIALS["brick"]
    assert (c.a, c.b, c.c, c.d) == (5.24, 0.0, 0.0462, 0.7822)
    assert (b.a, b.b, b.c, b.d) == (3.91, 0.0, 0.0238, 0.16)


def test_unknown_material_names_the_value() -> None:
    with pytest.raises(SceneError, match="unobtainium"):
        material_by_name("unobtainium")


@pytest.mark.parametrize("name", ["concrete", "brick", "medium_dry_ground", "glass"])
def test_permittivity_power_law(name: str) -> None:
    m = ITU_MATERIALS[name]
    f_hz = 5.9e9
    eta = relative_permittivity(m, f_hz)
    sigma = m.c * 5.9**m.d
    assert eta.real == pytest.approx(m.a * 5.9**m.b, rel=1e-14)
    assert -eta.imag == pytest.approx(sigma / (2 * math.pi * f_hz * EPSILON_0_F_M), rel=1e-14)


def test_concrete_at_carrier_by_hand() -> None:
    # sigma = 0.0462 * 5.9^0.7822 = 0.18520 S/m; sigma / (omega eps0) = 0.5642
    eta = relative_permittivity(ITU_MATERIALS["concrete"], 5.9e9)
    assert eta.real == 5.24
    assert eta.imag == pytest.approx(-0.5642, abs=1e-4)


@pytest.mark.parametrize("eta", [5.24 - 0.5642j, 3.91 - 0.0964j, 2.0 + 0.0j, 81.0 - 30.0j])
def test_normal_incidence_closed_form(eta: complex) -> None:
    te, tm = fresnel_te_tm(eta, 1.0)
    expected = abs((1 - np.sqrt(eta)) / (1 + np.sqrt(eta)))
    assert abs(te) == pytest.approx(expected, rel=1e-13)
    assert abs(tm) == pytest.approx(expected, rel=1e-13)
    # with e_TM = e_TE x k on both waves the two coefficients are opposite at normal incidence
    assert complex(tm) == pytest.approx(-complex(te), rel=1e-13)


@pytest.mark.parametrize("eps", [2.0, 3.91, 5.24, 9.0])
def test_brewster_angle_lossless(eps: float) -> None:
    theta_b = math.atan(math.sqrt(eps))  # from the normal
    te, tm = fresnel_te_tm(complex(eps, 0.0), math.cos(theta_b))
    assert abs(tm) < 1e-14
    assert abs(te) > 0.1
    # TM changes sign through the Brewster angle
    _, tm_lo = fresnel_te_tm(eps, math.cos(theta_b - 0.05))
    _, tm_hi = fresnel_te_tm(eps, math.cos(theta_b + 0.05))
    assert np.real(tm_lo) * np.real(tm_hi) < 0


@pytest.mark.parametrize("eta", [5.24 - 0.5642j, 3.91 - 0.0964j, 15.0 - 2.0j])
def test_grazing_goes_to_minus_one(eta: complex) -> None:
    for cos_t in (1e-6, 1e-9):
        te, tm = fresnel_te_tm(eta, cos_t)
        assert abs(complex(te) + 1) < 10 * cos_t * abs(np.sqrt(eta - 1)) + 1e-12
        assert abs(complex(tm) + 1) < 10 * cos_t * abs(eta) / abs(np.sqrt(eta - 1)) + 1e-12
    te0, tm0 = fresnel_te_tm(eta, 0.0)
    assert abs(complex(te0) + 1) < 1e-15 and abs(complex(tm0) + 1) < 1e-15


def test_perfect_conductor_limit_and_passivity() -> None:
    # |Gamma -+ 1| ~ 2 / (cos t sqrt|eta|) and 2 cos t / sqrt|eta| for a good conductor
    te, tm = fresnel_te_tm(1.0 - 1e12j, np.linspace(0.05, 1.0, 20))
    np.testing.assert_allclose(te, -1.0, atol=1e-5)
    np.testing.assert_allclose(tm, 1.0, atol=1e-4)
    cos_t = np.linspace(0.0, 1.0, 201)
    for eta in (5.24 - 0.5642j, 3.91 - 0.0964j):
        te, tm = fresnel_te_tm(eta, cos_t)
        assert np.all(np.abs(te) <= 1 + 1e-15) and np.all(np.abs(tm) <= 1 + 1e-15)
