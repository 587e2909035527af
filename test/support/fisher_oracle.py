"""The Fisher information of the observation model in its literal Jacobian form, the oracle of
the fast separable-moment version (v2x_msgs_py.core.model.fisher_information).

Xi = 2 / sigma^2 Re{J^H J} with J = d vec(mu) / d xi = model.mu_jacobian (the [N_z N_x S, n P]
Jacobian, parameters per path (tau, az, el, Re rho, Im rho) on the UL, (tau, Re rho, Im rho) on
the DL). Slow (it builds the Jacobian); tests only.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import model
from v2x_msgs_py.types import Link, SystemConfig

FloatArray = npt.NDArray[np.float64]


def jacobian_fisher_information(
    delay_s: npt.ArrayLike, azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike, gain: npt.ArrayLike,
    cfg: SystemConfig, link: Link, noise_variance_w: float,
) -> FloatArray:
    """Xi = 2 / sigma^2 Re{J^H J} [n P, n P] from the explicit Jacobian."""
    if not noise_variance_w > 0:
        raise ValueError(f"noise_variance_w={noise_variance_w!r} must be positive")
    jac = model.mu_jacobian(delay_s, azimuth_rad, elevation_rad, gain, cfg, link)
    fim = (2.0 / noise_variance_w) * np.real(jac.conj().T @ jac)
    return np.asarray(0.5 * (fim + fim.T))


def schur(fim: FloatArray, n_keep: int) -> FloatArray:
    """Equivalent FIM of the first n_keep parameters: A - B D^-1 B^T."""
    a, b, d = fim[:n_keep, :n_keep], fim[:n_keep, n_keep:], fim[n_keep:, n_keep:]
    return np.asarray(a - b @ np.linalg.solve(d, b.T))
