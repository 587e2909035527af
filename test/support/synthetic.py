"""Path sets built from geometry, for tests and benchmarks (no channel estimation; a test
fixture, not part of the installed package).

The LoS path of each link has the parameters of geometry.los_channel_parameters and the
free-space gain rho = sqrt(P_T / S) lambda / (4 pi L) exp(-j 2 pi f_c L / c) (docs/conventions.md,
"Propagation and signals"; isotropic elements). Extra paths are given by a point (an image source or a scatterer) seen
from the RSU: the path length is |x_RSU - image| (+ extra_length), the UL angles are those of
the image, the gain is ``amplitude`` times the free-space gain of that length.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import geometry
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core.fix import rsu_rotation

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ExtraPath:
    """A non-LoS path arriving from ``source_m`` [3] with path length
    |x_RSU - source| + extra_length_m and complex amplitude factor ``amplitude``."""

    source_m: tuple[float, float, float]
    amplitude: complex = 0.5
    extra_length_m: float = 0.0


def free_space_gain(length_m: float, cfg: SystemConfig) -> complex:
    """sqrt(P_T/S) lambda / (4 pi L) exp(-j 2 pi f_c L / c) [sqrt(W)]."""
    amp = np.sqrt(cfg.tx_power_per_subcarrier_w) * cfg.wavelength_m / (4.0 * np.pi * length_m)
    return complex(amp * np.exp(-2j * np.pi * cfg.carrier_hz * length_m / SPEED_OF_LIGHT_MPS))


def ground_image(position_m: npt.ArrayLike) -> tuple[float, float, float]:
    """Image of a point in the ground plane z = 0 (the ground bounce source)."""
    p = np.asarray(position_m, dtype=np.float64)
    return (float(p[0]), float(p[1]), float(-p[2]))


def path_sets(
    position_m: npt.ArrayLike,
    cfg: SystemConfig,
    *,
    stamp_ns: int = 0,
    clock_bias_s: float = 0.0,
    extra: Sequence[ExtraPath] = (),
) -> tuple[PathSet, PathSet]:
    """(DL, UL) PathSets of the LoS (index 0) and the ``extra`` paths (in order)."""
    rot = rsu_rotation(cfg)
    pos = np.asarray(position_m, dtype=np.float64)
    rsu = cfg.rsu_position
    sources = [pos, *[np.asarray(e.source_m, dtype=np.float64) for e in extra]]
    extra_len = [0.0, *[e.extra_length_m for e in extra]]
    amps = [1.0 + 0j, *[complex(e.amplitude) for e in extra]]
    delays_dl, delays_ul, az, el, gains = [], [], [], [], []
    for src, dl_extra, amp in zip(sources, extra_len, amps, strict=True):
        r, a, e = geometry.range_azel(src, rsu, rot)
        length = r + dl_extra
        delays_dl.append(length / SPEED_OF_LIGHT_MPS + clock_bias_s)
        delays_ul.append(length / SPEED_OF_LIGHT_MPS - clock_bias_s)
        az.append(a)
        el.append(e)
        gains.append(amp * free_space_gain(length, cfg))
    n = len(sources)
    dl = PathSet(Link.DL, stamp_ns, np.array(delays_dl), np.zeros(n), np.zeros(n), np.array(gains))
    ul = PathSet(Link.UL, stamp_ns, np.array(delays_ul), np.array(az), np.array(el), np.array(gains))
    return dl, ul
