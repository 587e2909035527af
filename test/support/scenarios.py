"""Synthetic multipath scenes for the estimator tests and bench/estimator.py (a test fixture).

Realistic inputs without the ray tracer: the image method (docs/conventions.md, "Propagation
and signals") on the default intersection: a CRU antenna at (1.6, y, 1.5) m, the RSU
reference at (0, 0, 10) m with yaw -90 deg, the ground plane z = 0 and the building faces
x = +20 m and x = -20 m (treated as infinite mirrors; the wall echoes here are meant as
plausible, resolvable extra paths, not as the ray tracer's visibility). Each path has
|rho| = sqrt(P_T / S) |Gamma| lambda / (4 pi L), phase -2 pi L / lambda + arg Gamma, delay
L / c (+ a clock bias), and the arrival angles of the image point seen from the array.
Observations are ``v2x_msgs_py.core.model.mu`` plus circular complex Gaussian noise of the
configuration's per-entry variance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.core.geometry import range_azel, rotation_matrix
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, SystemConfig

FloatArray = npt.NDArray[np.float64]

#: Reflection coefficients used for the synthetic paths (magnitude, phase): ground ~ concrete
#: near grazing (opposite phase), walls ~ brick.
GROUND_REFLECTION = 0.45 * np.exp(1j * (math.pi - 0.15))
WALL_REFLECTION = 0.4 * np.exp(1j * (math.pi - 0.3))
WALL2_REFLECTION = 0.35 * np.exp(1j * (math.pi - 0.5))

#: Path labels in the order they are added (1..4 paths).
PATH_KINDS: tuple[str, ...] = ("los", "ground", "wall", "wall2")


@dataclass(frozen=True)
class Scene:
    """True UL and DL path sets of one CRU position."""

    ul: PathSet
    dl: PathSet
    kinds: tuple[str, ...]


def _image_points(position_m: FloatArray) -> dict[str, tuple[FloatArray, complex]]:
    x, y, z = position_m
    return {
        "los": (np.array([x, y, z]), 1.0 + 0j),
        "ground": (np.array([x, y, -z]), complex(GROUND_REFLECTION)),
        "wall": (np.array([40.0 - x, y, z]), complex(WALL_REFLECTION)),
        "wall2": (np.array([-40.0 - x, y, z]), complex(WALL2_REFLECTION)),
    }


def scene(
    cfg: SystemConfig,
    distance_m: float,
    kinds: tuple[str, ...] = ("los",),
    *,
    lane_x_m: float = 1.6,
    cru_height_m: float = 1.5,
    clock_bias_s: float = 0.0,
    stamp_ns: int = 0,
) -> Scene:
    """Paths of a CRU at (lane_x_m, -distance_m, cru_height_m) for the listed path kinds."""
    for k in kinds:
        if k not in PATH_KINDS:
            raise ValueError(f"kinds holds {k!r}, expected some of {PATH_KINDS}")
    rot = rotation_matrix(*cfg.rsu_rpy_rad)
    pos = np.array([lane_x_m, -distance_m, cru_height_m])
    images = _image_points(pos)
    amp0 = math.sqrt(cfg.tx_power_per_subcarrier_w) * cfg.wavelength_m / (4 * math.pi)
    delay, az, el, gain = [], [], [], []
    for k in kinds:
        point, refl = images[k]
        length_m, a, e = range_azel(point, cfg.rsu_position_m, rot)
        # A planar array sees az and pi - az alike (docs/conventions.md, "Frames and geometry"): fold into the front.
        ux = math.cos(e) * math.sin(a)
        a = math.asin(max(-1.0, min(1.0, ux / math.cos(e))))
        delay.append(length_m / SPEED_OF_LIGHT_MPS)
        az.append(a)
        el.append(e)
        gain.append(refl * amp0 / length_m * np.exp(-2j * math.pi * length_m / cfg.wavelength_m))
    d = np.array(delay)
    g = np.array(gain, dtype=np.complex128)
    ul = PathSet(Link.UL, stamp_ns, d - clock_bias_s, np.array(az), np.array(el), g)
    dl = PathSet(Link.DL, stamp_ns, d + clock_bias_s, np.zeros(len(d)), np.zeros(len(d)), g)
    return Scene(ul, dl, tuple(kinds))


def observe(
    cfg: SystemConfig, paths: PathSet, rng: np.random.Generator | None, *, noise_scale: float = 1.0
) -> ChannelObservation:
    """mu(paths) plus CN(0, noise_scale^2 sigma^2) noise (``rng=None``: noise-free)."""
    data = model.mu(paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain, cfg, paths.link)
    if rng is not None:
        sigma = noise_scale * math.sqrt(cfg.noise_variance_w / 2.0)
        data = data + sigma * (rng.standard_normal(data.shape) + 1j * rng.standard_normal(data.shape))
    return ChannelObservation(paths.link, paths.stamp_ns, data)


#: Input sequences of :func:`sequence`.
SEQUENCE_CASES: tuple[str, ...] = ("los", "los+far-echo", "los+ground", "lane")
#: Stamp step of :func:`sequence` [ns] (10 Hz exchanges).
SEQUENCE_STEP_NS = 100_000_000


def sequence(cfg: SystemConfig, case: str, n_positions: int, rng: np.random.Generator) -> list[PathSet]:
    """True UL paths of one input sequence, stamps ``SEQUENCE_STEP_NS`` apart.

    ``los``: independent positions 10-70 m on either side of the RSU, LoS only;
    ``los+far-echo``: independent positions 10-70 m, LoS plus an echo 25-60 m longer from a
    random direction (azimuth within +-60 deg, elevation -20..+5 deg) at 0.3-1.2 times the LoS
    amplitude and a random phase; ``los+ground``: independent positions 15-45 m, LoS + ground
    bounce; ``lane``: the default lane y = -70..70 m in 1.4 m steps in order, LoS + ground
    bounce (``n_positions`` and ``rng`` unused).
    """
    if case not in SEQUENCE_CASES:
        raise ValueError(f"case={case!r}, expected one of {SEQUENCE_CASES}")
    if case == "lane":
        ys = np.arange(-70.0, 70.0 + 1e-9, 1.4)
        return [scene(cfg, -y, ("los", "ground"), stamp_ns=k * SEQUENCE_STEP_NS).ul for k, y in enumerate(ys)]
    lo, hi = (15.0, 45.0) if case == "los+ground" else (10.0, 70.0)
    kinds = ("los", "ground") if case == "los+ground" else ("los",)
    out: list[PathSet] = []
    for k in range(n_positions):
        y = float(rng.uniform(lo, hi)) * (1.0 if rng.uniform() < 0.5 else -1.0)
        ul = scene(cfg, -y, kinds, stamp_ns=k * SEQUENCE_STEP_NS).ul
        if case == "los+far-echo":
            extra_m = float(rng.uniform(25.0, 60.0))
            az = math.radians(float(rng.uniform(-60.0, 60.0)))
            el = math.radians(float(rng.uniform(-20.0, 5.0)))
            gain = float(rng.uniform(0.3, 1.2)) * ul.gain[0] * np.exp(2j * math.pi * float(rng.uniform()))
            ul = PathSet(
                Link.UL,
                ul.stamp_ns,
                np.array([ul.delay_s[0], ul.delay_s[0] + extra_m / SPEED_OF_LIGHT_MPS]),
                np.array([ul.azimuth_rad[0], az]),
                np.array([ul.elevation_rad[0], el]),
                np.array([ul.gain[0], gain]),
            )
        out.append(ul)
    return out


__all__ = ["PATH_KINDS", "SEQUENCE_CASES", "SEQUENCE_STEP_NS", "Scene", "observe", "scene", "sequence"]
