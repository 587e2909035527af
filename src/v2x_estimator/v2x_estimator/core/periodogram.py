"""DFT periodogram peaks of an observation (the baseline, and the GLRT's proposals).

For Y[n_z, n_x, k] = rho e^{j psi_z n_z} e^{j psi_x n_x} e^{-j 2 pi df tau k}, the matched
filter sum_{z,x,k} Y e^{-j psi_z z} e^{-j psi_x x} e^{+j 2 pi df tau k} is a 3-D DFT (forward
along the array axes, inverse along frequency); its peak over a zero-padded grid gives
psi_z = kd_z sin(el) = kd_z u_z, psi_x = kd_x cos(el) sin(az) = kd_x u_x and tau (the
steering vectors of docs/conventions.md, "Frames and geometry").
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.types import Link

from .separable import Geometry

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


def _wrap(psi: float) -> float:
    return (psi + math.pi) % (2 * math.pi) - math.pi


def cosines_from_phases(psi_z: float, psi_x: float, geom: Geometry) -> tuple[float, float]:
    """(u_x, u_z) from the per-element phase steps psi_x = kd_x u_x, psi_z = kd_z u_z [rad]."""
    return _wrap(psi_x) / geom.kd_x, _wrap(psi_z) / geom.kd_z


def peak_3d(ymat: ComplexArray, geom: Geometry, *, oversample: tuple[int, int, int] = (4, 4, 4)) -> FloatArray:
    """theta [n] = (tau, u_x, u_z) (UL) or (tau,) (DL) of the largest bin of the zero-padded
    3-D periodogram (the baseline).

    ``oversample`` = (z, x, frequency) zero-padding factors; UL grid of N_z o_z x N_x o_x x S o_k.
    """
    n_sub = geom.n_subcarriers
    n_k = n_sub * oversample[2]
    if geom.link is Link.DL:
        spec = np.fft.ifft(ymat[0], n=n_k)
        m = int(np.argmax(np.abs(spec)))
        return np.array([m / (n_k * geom.subcarrier_spacing_hz)])
    cube = ymat.reshape(geom.n_z, geom.n_x, n_sub)
    n_z, n_x = geom.n_z * oversample[0], geom.n_x * oversample[1]
    spec = np.fft.ifft(np.fft.fft(np.fft.fft(cube, n=n_z, axis=0), n=n_x, axis=1), n=n_k, axis=2)
    iz, ix, ik = np.unravel_index(int(np.argmax(np.abs(spec))), spec.shape)
    ux, uz = cosines_from_phases(2 * math.pi * iz / n_z, 2 * math.pi * ix / n_x, geom)
    return np.array([ik / (n_k * geom.subcarrier_spacing_hz), ux, uz])


@lru_cache(maxsize=16)
def _dft_matrix(n_out: int, n_in: int) -> ComplexArray:
    """F[m, n] = exp(-2 pi j m n / n_out) [n_out, n_in]: the DFT of a length-n_in vector
    zero-padded to n_out (what numpy.fft.fft(x, n=n_out) computes)."""
    m = np.arange(n_out)[:, None] * np.arange(n_in)[None, :]
    f = np.exp(-2j * math.pi * m / n_out)
    f.setflags(write=False)
    return f


def peak_sequential(ymat: ComplexArray, geom: Geometry, *, oversample: int = 2) -> FloatArray:
    """Cheap proposal: the delay bin with the largest power summed over the antennas (zero-padded
    inverse DFT per antenna), then the spatial peak of that bin (zero-padded 2-D DFT)."""
    n_k = geom.n_subcarriers * oversample
    spec = np.fft.ifft(ymat, n=n_k, axis=1)
    ik = int(np.argmax(np.sum(np.abs(spec) ** 2, axis=0)))
    delay_s = ik / (n_k * geom.subcarrier_spacing_hz)
    if geom.link is Link.DL:
        return np.array([delay_s])
    snap = spec[:, ik].reshape(geom.n_z, geom.n_x)
    n_z, n_x = max(16, 8 * geom.n_z), max(32, 8 * geom.n_x)
    # the zero-padded 2-D DFT of the 2 x 4 snapshot as F_z snap F_x^T (small matrices)
    f_z, f_x = _dft_matrix(n_z, geom.n_z), _dft_matrix(n_x, geom.n_x)
    sp = f_z @ snap @ f_x.T
    iz, ix = np.unravel_index(int(np.argmax(np.abs(sp))), sp.shape)
    ux, uz = cosines_from_phases(2 * math.pi * iz / n_z, 2 * math.pi * ix / n_x, geom)
    return np.array([delay_s, ux, uz])


__all__ = ["cosines_from_phases", "peak_3d", "peak_sequential"]
