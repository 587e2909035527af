"""Delay-only start for the downlink (single antenna): ESPRIT / matrix pencil.

docs/conventions.md, "Channel-parameter estimation".

For y[k] = sum_i rho_i z_i^k + noise, z_i = exp(-j 2 pi df tau_i), the Hankel matrix
H[m, n] = y[m + n] (L x (S - L + 1)) has a rank-P signal subspace U_s; the rotational
invariance U_s[1:] = U_s[:-1] Phi gives eig(Phi) = z_i and tau_i = -angle(z_i) / (2 pi df).
The number of components is the count of singular values above ``factor`` times the white-noise
edge sigma (sqrt(L) + sqrt(S - L + 1)) (a start only; the GLRT decides the order).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


def hankel(y: ComplexArray, rows: int) -> ComplexArray:
    """H[m, n] = y[m + n], shape [rows, S - rows + 1]."""
    cols = y.shape[0] - rows + 1
    idx = np.arange(rows)[:, None] + np.arange(cols)[None, :]
    return np.asarray(y[idx], dtype=np.complex128)


def esprit_delays(
    y: ComplexArray,
    subcarrier_spacing_hz: float,
    noise_variance_w: float,
    *,
    max_paths: int,
    rows: int = 32,
    factor: float = 2.0,
) -> FloatArray:
    """Delays [s] of the ESPRIT start (at most ``max_paths``, possibly none)."""
    rows = max(2, min(rows, y.shape[0] // 2))
    h = hankel(y, rows)
    u, sv, _ = np.linalg.svd(h, full_matrices=False)
    edge = factor * math.sqrt(noise_variance_w) * (math.sqrt(h.shape[0]) + math.sqrt(h.shape[1]))
    rank = min(int(np.count_nonzero(sv > edge)), max_paths, rows - 1)
    if rank == 0:
        return np.zeros(0)
    us = u[:, :rank]
    phi = np.linalg.lstsq(us[:-1], us[1:], rcond=None)[0]
    z = np.linalg.eigvals(phi)
    return np.asarray(-np.angle(z) / (2 * math.pi * subcarrier_spacing_hz), dtype=np.float64)


__all__ = ["esprit_delays", "hankel"]
