"""The observation model of SPEC section 3, in one place.

Link l gives Y[n_z, n_x, k] = sum_i rho_i [a_z(el_i)]_{n_z} [a_x(az_i, el_i)]_{n_x}
[d(tau_i)]_k + noise, with (paper eq. steering, SPEC section 2)

    [a_x]_n = exp(+j 2 pi / lambda d_x n cos(el) sin(az)),
    [a_z]_n = exp(+j 2 pi / lambda d_z n sin(el)),
    [d(tau)]_k = exp(-j 2 pi k df tau),  k = 0..S-1.

The uplink (RSU array) has the shape [N_z, N_x, S]; the downlink (single CRU antenna,
no angles) [1, 1, S]. Jacobians are taken with respect to the real parameter vector
xi = [xi_0, xi_1, ...] stacked path by path, xi_i = (tau, az, el, Re rho, Im rho) on the UL
and (tau, Re rho, Im rho) on the DL. The Fisher information is the paper's eq. FIM_compute,
Xi = 2 / sigma^2 Re{J^H J}, with sigma^2 the per-entry noise variance [W].

Flattening: the model functions return [N_z, N_x, S] arrays; Jacobian rows follow the C
order of that array (the FIM does not depend on the row order).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ..types import Link, SystemConfig

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

PARAMS_UL: tuple[str, ...] = ("delay_s", "azimuth_rad", "elevation_rad", "gain_re", "gain_im")
PARAMS_DL: tuple[str, ...] = ("delay_s", "gain_re", "gain_im")


def mirror_alias_threshold(n_elements: int, kd_rad: float = np.pi) -> float:
    """|u| beyond which a direction cosine u and its mirror -u are within one Rayleigh cell on
    an axis of ``n_elements`` elements with phase step ``kd_rad`` per unit cosine (2 pi d /
    lambda; pi at lambda/2). With the grating period P = 2 pi / kd the mirror lies P - 2|u|
    away modulo P and a Rayleigh cell is P / N, so the threshold is P/2 (1 - 1/N): 1 - 1/N at
    lambda/2. inf when it falls outside the visible range |u| < 1 (no near-alias).
    """
    if n_elements < 2:
        return float("inf")  # one element: no phase, no direction, nothing to alias
    period = 2.0 * np.pi / kd_rad
    thr = 0.5 * period * (1.0 - 1.0 / n_elements)
    return float(thr) if thr < 1.0 else float("inf")


def params_per_path(link: Link) -> int:
    return len(PARAMS_UL) if Link(link) is Link.UL else len(PARAMS_DL)


def array_shape(cfg: SystemConfig, link: Link) -> tuple[int, int, int]:
    """Observation shape [N_z, N_x, S] of a link."""
    if Link(link) is Link.UL:
        return (cfg.n_z, cfg.n_x, cfg.n_subcarriers)
    return (1, 1, cfg.n_subcarriers)


def steering_x(azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike, cfg: SystemConfig) -> ComplexArray:
    """a_x [P, N_x] (paper eq. steering)."""
    az = np.atleast_1d(np.asarray(azimuth_rad, dtype=np.float64))
    el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
    n = np.arange(cfg.n_x)
    phase = (2 * np.pi / cfg.wavelength_m) * cfg.d_x_m * np.cos(el) * np.sin(az)
    return np.exp(1j * phase[:, None] * n[None, :])


def steering_z(elevation_rad: npt.ArrayLike, cfg: SystemConfig) -> ComplexArray:
    """a_z [P, N_z] (paper eq. steering)."""
    el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
    n = np.arange(cfg.n_z)
    phase = (2 * np.pi / cfg.wavelength_m) * cfg.d_z_m * np.sin(el)
    return np.exp(1j * phase[:, None] * n[None, :])


def steering_vector(azimuth_rad: float, elevation_rad: float, cfg: SystemConfig) -> ComplexArray:
    """a = a_x kron a_z [N_x N_z], antenna index n_x N_z + n_z (n_z fastest)."""
    return np.kron(steering_x(azimuth_rad, elevation_rad, cfg)[0], steering_z(elevation_rad, cfg)[0])


def delay_response(delay_s: npt.ArrayLike, cfg: SystemConfig) -> ComplexArray:
    """d(tau) [P, S], [d]_k = exp(-j 2 pi k df tau)."""
    tau = np.atleast_1d(np.asarray(delay_s, dtype=np.float64))
    k = np.arange(cfg.n_subcarriers)
    return np.exp(-2j * np.pi * cfg.subcarrier_spacing_hz * tau[:, None] * k[None, :])


def path_factors(
    delay_s: npt.ArrayLike, azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike, cfg: SystemConfig, link: Link
) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
    """The separable factors of each path's atom: a_z [P, N_z], a_x [P, N_x], d [P, S] (DL: ones
    [P, 1] for both array factors); path_atoms = a_z (x) a_x (x) d."""
    tau = np.atleast_1d(np.asarray(delay_s, dtype=np.float64))
    d = delay_response(tau, cfg)
    if Link(link) is Link.DL:
        ones = np.ones((tau.shape[0], 1), dtype=np.complex128)
        return ones, ones, d
    return steering_z(elevation_rad, cfg), steering_x(azimuth_rad, elevation_rad, cfg), d


def path_atoms(
    delay_s: npt.ArrayLike, azimuth_rad: npt.ArrayLike, elevation_rad: npt.ArrayLike, cfg: SystemConfig, link: Link
) -> ComplexArray:
    """Unit-gain responses of each path [P, N_z, N_x, S]."""
    a_z, a_x, d = path_factors(delay_s, azimuth_rad, elevation_rad, cfg, link)
    return a_z[:, :, None, None] * a_x[:, None, :, None] * d[:, None, None, :]


def mu(
    delay_s: npt.ArrayLike,
    azimuth_rad: npt.ArrayLike,
    elevation_rad: npt.ArrayLike,
    gain: npt.ArrayLike,
    cfg: SystemConfig,
    link: Link,
) -> ComplexArray:
    """Noise-free observation mu(xi) [N_z, N_x, S] (or [1, 1, S] on the DL):
    mu[z, x, k] = sum_p g_p a_z[p, z] a_x[p, x] d[p, k], one [N_z N_x, P] x [P, S] product
    (an einsum with optimize=True searched its contraction path on every call)."""
    g = np.atleast_1d(np.asarray(gain, dtype=np.complex128))
    a_z, a_x, d = path_factors(delay_s, azimuth_rad, elevation_rad, cfg, link)
    spatial = (a_z[:, :, None] * a_x[:, None, :]).reshape(a_z.shape[0], -1) * g[:, None]
    return np.asarray((spatial.T @ d).reshape(a_z.shape[1], a_x.shape[1], d.shape[1]), dtype=np.complex128)


def mu_jacobian(
    delay_s: npt.ArrayLike,
    azimuth_rad: npt.ArrayLike,
    elevation_rad: npt.ArrayLike,
    gain: npt.ArrayLike,
    cfg: SystemConfig,
    link: Link,
) -> ComplexArray:
    """J = d vec(mu) / d xi [N_z N_x S, n P] (n = 5 on the UL, 3 on the DL; module doc)."""
    link = Link(link)
    g = np.atleast_1d(np.asarray(gain, dtype=np.complex128))
    tau = np.atleast_1d(np.asarray(delay_s, dtype=np.float64))
    n_paths = tau.shape[0]
    atoms = path_atoms(tau, azimuth_rad, elevation_rad, cfg, link)  # [P, Z, X, S]
    k = np.arange(cfg.n_subcarriers)
    d_tau = (-2j * np.pi * cfg.subcarrier_spacing_hz) * k
    cols: list[ComplexArray]
    if link is Link.DL:
        cols = [g[:, None, None, None] * atoms * d_tau[None, None, None, :], atoms, 1j * atoms]
    else:
        az = np.atleast_1d(np.asarray(azimuth_rad, dtype=np.float64))
        el = np.atleast_1d(np.asarray(elevation_rad, dtype=np.float64))
        kw = 2 * np.pi / cfg.wavelength_m
        n_x = np.arange(cfg.n_x)[None, :]
        n_z = np.arange(cfg.n_z)[None, :]
        d_az = 1j * kw * cfg.d_x_m * (np.cos(el) * np.cos(az))[:, None] * n_x  # [P, X]
        d_el_x = -1j * kw * cfg.d_x_m * (np.sin(el) * np.sin(az))[:, None] * n_x  # [P, X]
        d_el_z = 1j * kw * cfg.d_z_m * np.cos(el)[:, None] * n_z  # [P, Z]
        ga = g[:, None, None, None] * atoms
        cols = [
            ga * d_tau[None, None, None, :],
            ga * d_az[:, None, :, None],
            ga * (d_el_x[:, None, :, None] + d_el_z[:, :, None, None]),
            atoms,
            1j * atoms,
        ]
    stacked = np.stack(cols, axis=1)  # [P, n, Z, X, S]
    return stacked.reshape(n_paths * len(cols), -1).T


def fisher_information(
    delay_s: npt.ArrayLike,
    azimuth_rad: npt.ArrayLike,
    elevation_rad: npt.ArrayLike,
    gain: npt.ArrayLike,
    cfg: SystemConfig,
    link: Link,
    noise_variance_w: float,
) -> FloatArray:
    """Xi(xi) = 2 / sigma^2 Re{J^H J} [n P, n P] (paper eq. FIM_compute)."""
    if not noise_variance_w > 0:
        raise ValueError(f"noise_variance_w={noise_variance_w!r} must be positive")
    jac = mu_jacobian(delay_s, azimuth_rad, elevation_rad, gain, cfg, link)
    fim = (2.0 / noise_variance_w) * np.real(jac.conj().T @ jac)
    return 0.5 * (fim + fim.T)  # exactly symmetric (the product is only up to rounding)


def crb(
    delay_s: npt.ArrayLike,
    azimuth_rad: npt.ArrayLike,
    elevation_rad: npt.ArrayLike,
    gain: npt.ArrayLike,
    cfg: SystemConfig,
    link: Link,
    noise_variance_w: float,
) -> FloatArray:
    """Cramer-Rao bound Xi^{-1} [n P, n P] (paper eq. FIMCRB)."""
    fim = fisher_information(delay_s, azimuth_rad, elevation_rad, gain, cfg, link, noise_variance_w)
    return np.asarray(np.linalg.inv(fim), dtype=np.float64)
