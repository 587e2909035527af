"""Per-entry noise variance from the data itself (when it is not taken from the link budget).

Paths of this scene have delays below a few microseconds, i.e. in the first few (and, for a
negative clock-biased delay, the last few) bins of the S-point inverse DFT of each antenna's
frequency response (bin width 1 / (S df) = 57.9 ns). The middle third of the delay axis
(S/3..2S/3, here 5.6-11.1 us, 1.7-3.3 km of excess path) holds only noise, once a
Blackman-Harris window (sidelobes below -92 dB) keeps the strong paths' leakage out. For white
noise of variance sigma^2 each windowed bin has variance sigma^2 sum_k w_k^2, so

    sigma^2 = mean over antennas and middle bins of |IDFT(w y)|^2 * S^2 / sum_k w_k^2

(numpy's ifft divides by S). About N_z N_x S / 3 = 768 samples on the UL: a few per cent of
relative error.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]


@lru_cache(maxsize=8)
def _window(n: int) -> FloatArray:
    """4-term Blackman-Harris window of length n."""
    k = np.arange(n) / max(n - 1, 1)
    a0, a1, a2, a3 = 0.35875, 0.48829, 0.14128, 0.01168
    w = a0 - a1 * np.cos(2 * np.pi * k) + a2 * np.cos(4 * np.pi * k) - a3 * np.cos(6 * np.pi * k)
    w.setflags(write=False)
    return w


def estimate_noise_variance(ymat: ComplexArray) -> float:
    """sigma^2 [W] of the entries of ``ymat`` [antennas, S] (module doc)."""
    n_sub = ymat.shape[1]
    if n_sub < 6:
        raise ValueError(f"estimate_noise_variance needs at least 6 subcarriers, got S={n_sub}")
    w = _window(n_sub)
    z = np.fft.ifft(ymat * w[None, :], axis=1) * n_sub
    lo, hi = n_sub // 3, (2 * n_sub) // 3
    return float(np.mean(np.abs(z[:, lo:hi]) ** 2) / np.sum(w**2))


__all__ = ["estimate_noise_variance"]
