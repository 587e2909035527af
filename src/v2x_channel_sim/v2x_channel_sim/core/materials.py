"""Radio materials of ITU-R P.2040-2 (09/2023), Table 3, and Fresnel coefficients.

Table 3 gives the real relative permittivity and the conductivity of common building
materials as power laws of frequency (f in GHz, valid over the stated range):

    eps' = a f^b,        sigma = c f^d  [S/m].

The complex relative permittivity (P.2040-2 eq. 9b, time convention exp(+j omega t)) is

    eta = eps' - j sigma / (omega eps_0).

A wall is a dielectric half-space: the reflection coefficients are the Fresnel
coefficients of a plane wave incident from vacuum (P.2040-2 eqs. 31a/31b, mu_r = 1):

    Gamma_TE = (cos t - sqrt(eta - sin^2 t)) / (cos t + sqrt(eta - sin^2 t))
    Gamma_TM = (eta cos t - sqrt(eta - sin^2 t)) / (eta cos t + sqrt(eta - sin^2 t))

with t the angle of incidence from the surface normal. TE = electric field perpendicular
to the plane of incidence; TM = in it, with the field reference vectors e_TM = e_TE x k
for the incident and the reflected wave (so that a perfect conductor has Gamma_TM = +1 and
both coefficients tend to -1 at grazing incidence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..errors import SceneError

#: Permittivity of vacuum [F/m] (CODATA 2018).
EPSILON_0_F_M: float = 8.8541878128e-12

SOURCE = "ITU-R P.2040-2 (09/2023), Table 3: material properties, eps' = a f^b, sigma = c f^d (f in GHz)"


@dataclass(frozen=True)
class Material:
    """One row of ITU-R P.2040-2 Table 3.

    eps' = a f^b (dimensionless), sigma = c f^d [S/m], f in GHz; valid for
    f_min_ghz <= f <= f_max_ghz.
    """

    name: str
    a: float
    b: float
    c: float
    d: float
    f_min_ghz: float = 0.0
    f_max_ghz: float = math.inf


#: ITU-R P.2040-2 Table 3 (keys are the names used in scene files).
ITU_MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("vacuum", 1.0, 0.0, 0.0, 0.0, 0.001, 100.0),
        Material("concrete", 5.24, 0.0, 0.0462, 0.7822, 1.0, 100.0),
        Material("brick", 3.91, 0.0, 0.0238, 0.16, 1.0, 40.0),
        Material("plasterboard", 2.73, 0.0, 0.0085, 0.9395, 1.0, 100.0),
        Material("wood", 1.99, 0.0, 0.0047, 1.0718, 0.001, 100.0),
        Material("glass", 6.31, 0.0, 0.0036, 1.3394, 0.1, 100.0),
        Material("ceiling_board", 1.48, 0.0, 0.0011, 1.0750, 1.0, 100.0),
        Material("chipboard", 2.58, 0.0, 0.0217, 0.7800, 1.0, 100.0),
        Material("plywood", 2.71, 0.0, 0.33, 0.0, 1.0, 40.0),
        Material("marble", 7.074, 0.0, 0.0055, 0.9262, 1.0, 60.0),
        Material("floorboard", 3.66, 0.0, 0.0044, 1.3515, 50.0, 100.0),
        Material("metal", 1.0, 0.0, 1.0e7, 0.0, 1.0, 100.0),
        Material("very_dry_ground", 3.0, 0.0, 0.00015, 2.52, 1.0, 10.0),
        Material("medium_dry_ground", 15.0, -0.1, 0.035, 1.63, 1.0, 10.0),
        Material("wet_ground", 30.0, -0.4, 0.15, 1.30, 1.0, 10.0),
    )
}


def material_by_name(name: str, *, key: str = "material") -> Material:
    """Look a Table 3 material up by name (spaces and dashes read as underscores)."""
    norm = str(name).strip().lower().replace(" ", "_").replace("-", "_")
    try:
        return ITU_MATERIALS[norm]
    except KeyError:
        raise SceneError(
            f"{key}={name!r} is not an ITU-R P.2040-2 Table 3 material (known: {sorted(ITU_MATERIALS)})"
        ) from None


def conductivity_s_m(material: Material, freq_hz: float) -> float:
    """sigma = c f^d [S/m] with f in GHz (Table 3)."""
    return float(material.c * (freq_hz / 1e9) ** material.d)


def relative_permittivity(material: Material, freq_hz: float) -> complex:
    """Complex relative permittivity eta = a f^b - j c f^d / (2 pi f eps_0) (P.2040-2 eq. 9b)."""
    if not (math.isfinite(freq_hz) and freq_hz > 0):
        raise SceneError(f"freq_hz={freq_hz!r} must be a positive frequency")
    eps_real = material.a * (freq_hz / 1e9) ** material.b
    sigma = conductivity_s_m(material, freq_hz)
    return complex(eps_real, -sigma / (2 * math.pi * freq_hz * EPSILON_0_F_M))


def fresnel_te_tm(
    eps_complex: complex | npt.ArrayLike, cos_incidence: float | npt.ArrayLike
) -> tuple[npt.NDArray[np.complex128], npt.NDArray[np.complex128]]:
    """Fresnel reflection coefficients (Gamma_TE, Gamma_TM) of a half-space (module doc).

    eps_complex: relative permittivity eta (broadcasts); cos_incidence: cos of the angle
    between the incident direction and the surface normal, in [0, 1]. Returns complex
    arrays of the broadcast shape (0-d for scalar input).
    """
    eta = np.asarray(eps_complex, dtype=np.complex128)
    cos_t = np.clip(np.asarray(cos_incidence, dtype=np.float64), 0.0, 1.0)
    root = np.sqrt(eta - (1.0 - cos_t * cos_t))
    gamma_te = (cos_t - root) / (cos_t + root)
    gamma_tm = (eta * cos_t - root) / (eta * cos_t + root)
    return np.asarray(gamma_te, dtype=np.complex128), np.asarray(gamma_tm, dtype=np.complex128)
