"""Posterior CRB and the per-position information (v2x_tracker.core.pcrb) against a direct Fisher
computation (central differences of the observation model through the image geometry), the
ordering of the variants, the dead-reckoning closed form and the batch (smoothing) information of
a whole pass."""

from __future__ import annotations

import numpy as np
import pytest
from support import synthetic as syn
from v2x_msgs_py.core import geometry, model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.types import Link, SystemConfig
from v2x_tracker.core import kalman
from v2x_tracker.core import pcrb as B
from v2x_tracker.core.fix import rsu_rotation
from v2x_tracker.errors import TrackerError

CFG = SystemConfig()
SIGMA2 = CFG.noise_variance_w
GROUND = B.PathGeometry.from_reflections([[0.0, 0.0, 1.0]], [0.0])
WALL = B.PathGeometry.from_reflections([[-1.0, 0.0, 0.0]], [-20.0])  # the face x = 20 m, normal -x
WALL_GROUND = B.PathGeometry.from_reflections([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]], [0.0, -20.0])
PATHS = (B.PathGeometry.los(), GROUND, WALL, WALL_GROUND)


def _gains(position: np.ndarray, geometry: tuple[B.PathGeometry, ...], amplitudes: list[complex]) -> np.ndarray:
    rsu = CFG.rsu_position
    return np.array([a * syn.free_space_gain(float(np.linalg.norm(g.image(position) - rsu)), CFG)
                     for g, a in zip(geometry, amplitudes, strict=True)])


def _direct_information(position: np.ndarray, geometry: tuple[B.PathGeometry, ...], g_dl: np.ndarray,
                        g_ul: np.ndarray, variant: str, height_known: bool) -> np.ndarray:
    """Y by central differences of model.mu with respect to theta = [x, y, (z), beta, free path
    parameters, gain factors], the gains as rho (1 + a + j c) (a reparametrisation of the
    nuisance that leaves the position information unchanged); Schur complement by inversion."""
    rot = rsu_rotation(CFG)
    n = len(geometry) if variant != "los" else 1
    geometry = geometry[:n]
    n_pos = 2 if height_known else 3
    x0 = position.copy()
    free = [i for i in range(n) if variant == "free" and i > 0]
    length0 = [float(np.linalg.norm(g.image(x0) - CFG.rsu_position)) for g in geometry]
    q0 = [geometry_q(g.image(x0), rot) for g in geometry]

    def observe(theta: np.ndarray) -> np.ndarray:
        x = x0.copy()
        x[:n_pos] = theta[:n_pos]
        beta = theta[n_pos]
        rest = theta[n_pos + 1:]
        y_dl, y_ul = np.zeros(CFG.n_subcarriers, complex), np.zeros((CFG.n_z, CFG.n_x, CFG.n_subcarriers), complex)
        for i, g in enumerate(geometry):
            if i in free:  # free on each link separately (as the EECLB-NLOS)
                j = free.index(i)
                d_dl, d_ul, d_ux, d_uz = rest[4 * j:4 * j + 4]
                len_dl, len_ul = length0[i] + d_dl, length0[i] + d_ul
                ux, uz = q0[i][0] + d_ux, q0[i][1] + d_uz
            else:
                len_dl = len_ul = float(np.linalg.norm(g.image(x) - CFG.rsu_position))
                ux, uz = geometry_q(g.image(x), rot)
            el = np.arcsin(uz)
            az = np.arcsin(ux / np.cos(el))
            a_dl, c_dl, a_ul, c_ul = rest[4 * len(free) + 4 * i:4 * len(free) + 4 * i + 4]
            rho_dl = g_dl[i] * (1 + a_dl + 1j * c_dl)
            rho_ul = g_ul[i] * (1 + a_ul + 1j * c_ul)
            y_dl += model.mu([(len_dl + beta) / SPEED_OF_LIGHT_MPS], [0.0], [0.0], [rho_dl], CFG, Link.DL).ravel()
            y_ul += model.mu([(len_ul - beta) / SPEED_OF_LIGHT_MPS], [az], [el], [rho_ul], CFG, Link.UL)
        return np.concatenate([y_dl, y_ul.ravel()])

    theta0 = np.concatenate([x0[:n_pos], [0.0], np.zeros(4 * len(free) + 4 * n)])
    steps = np.concatenate([np.full(n_pos, 1e-4), [1e-4], np.tile([1e-4, 1e-4, 1e-7, 1e-7], len(free)),
                            np.full(4 * n, 1e-6)])
    cols = []
    for i, h in enumerate(steps):
        e = np.zeros(theta0.size)
        e[i] = h
        cols.append((observe(theta0 + e) - observe(theta0 - e)) / (2 * h))
    jac = np.stack(cols, axis=1)
    fim = (2.0 / SIGMA2) * np.real(jac.conj().T @ jac)
    return np.linalg.inv(np.linalg.inv(fim)[:2, :2])


def geometry_q(point: np.ndarray, rot: np.ndarray) -> tuple[float, float]:
    v = rot.T @ (point - CFG.rsu_position)
    u = v / np.linalg.norm(v)
    return float(u[0]), float(u[2])


@pytest.mark.parametrize("variant", ["los", "scene", "free"])
@pytest.mark.parametrize("position", [(1.6, -12.0, 1.5), (6.0, 25.0, 1.5)])
def test_position_information_equals_a_direct_fisher_computation(variant: str, position: tuple) -> None:
    """Y of the three variants against central differences of the observation model (relative
    1e-5 in the whitened metric: the differences are accurate to about 1e-7)."""
    pos = np.array(position)
    geometry = PATHS[:3]
    g_dl = _gains(pos, geometry, [1.0, -0.6 + 0.2j, 0.4j])
    g_ul = g_dl * np.exp(1j * np.array([0.3, -1.1, 2.0]))
    for height_known in (True, False):
        got = B.position_information(pos, geometry, g_dl, g_ul, CFG, variant=variant,  # type: ignore[arg-type]
                                     height_known=height_known)
        ref = _direct_information(pos, geometry, g_dl, g_ul, variant, height_known)
        ell = np.linalg.cholesky(np.linalg.inv(ref))
        np.testing.assert_allclose(ell.T @ got @ ell, np.eye(2), atol=1e-5)


def test_the_los_variant_is_the_eeclb_of_the_true_los_with_the_height_known() -> None:
    """LoS only, height free: Y = R^-1 of the EECLB-LOS at the true parameters (a different code
    path: closed-form one-path information, fix Jacobian); the known height adds information."""
    from v2x_tracker.core.eeclb import eeclb_detail

    pos = np.array([3.0, -30.0, 1.5])
    dl, ul = syn.path_sets(pos, CFG, clock_bias_s=1e-7)
    res = eeclb_detail(dl, ul, 0, 0, pos, CFG, mode="los")
    y_free = B.position_information(pos, PATHS[:1], dl.gain, ul.gain, CFG, variant="los", height_known=False)
    ell = np.linalg.cholesky(res.covariance_m2)
    np.testing.assert_allclose(ell.T @ y_free @ ell, np.eye(2), atol=1e-9)
    y_known = B.position_information(pos, PATHS[:1], dl.gain, ul.gain, CFG, variant="los")
    assert np.linalg.eigvalsh(y_known - y_free)[0] >= -1e-9 * np.max(np.abs(y_free))


@pytest.mark.parametrize("y_m", [-68.0, -40.0, -8.0, 30.0])
def test_free_nuisance_carries_less_information_than_the_scene(y_m: float) -> None:
    """Every path constrained by the scene, or the same paths with free parameters: the scene's
    information is the larger (Y_scene - Y_free PSD); the free bound sits near the LoS-only one
    only when the other paths are resolvable."""
    pos = np.array([1.6, y_m, 1.5])
    g = _gains(pos, PATHS, [1.0, -0.7 + 0.1j, 0.5, -0.3j])
    y_scene = B.position_information(pos, PATHS, g, g, CFG, variant="scene")
    y_free = B.position_information(pos, PATHS, g, g, CFG, variant="free")
    diff = np.linalg.eigvalsh(y_scene - y_free)
    assert diff[0] >= -1e-7 * np.max(np.linalg.eigvalsh(y_scene))


def test_path_parameters_follow_the_image_method() -> None:
    """The ground image of x is (x, y, -z): L = |image - x_RSU| and the UL direction is that of
    the image seen from the array; derivatives against central differences."""
    pos = np.array([1.6, -30.0, 1.5])
    length, u, d_len, d_u = B.path_parameters(pos, PATHS[:2], CFG)
    image = np.array([1.6, -30.0, -1.5])
    assert length[1] == pytest.approx(float(np.linalg.norm(image - CFG.rsu_position)), rel=1e-14)
    _, az, el = geometry.range_azel(image, CFG.rsu_position, rsu_rotation(CFG))
    np.testing.assert_allclose(u[1], geometry.direction_local(az, el), atol=1e-14)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-5
        lp, up, _, _ = B.path_parameters(pos + e, PATHS[:2], CFG)
        lm, um, _, _ = B.path_parameters(pos - e, PATHS[:2], CFG)
        np.testing.assert_allclose(d_len[:, i], (lp - lm) / 2e-5, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(d_u[:, :, i], (up - um) / 2e-5, rtol=1e-6, atol=1e-10)


def test_dead_reckoning_is_the_closed_form_prediction() -> None:
    """Y = 0: P_k = F P_0 F^T + Q over the span (kalman.transition's closed form for the whole
    dt, independent of the stepwise recursion)."""
    stamps = 1_000_000_000 + 100_000_000 * np.arange(12)
    p0 = np.diag([1.0, 2.0, 0.5, 0.3])
    p = B.pcrb(np.zeros((12, 2, 2)), stamps, p0, sigma_a_mps2=0.1)
    f, q = kalman.transition(1.1, 0.1)
    np.testing.assert_allclose(p[-1], f @ p0 @ f.T + q, rtol=1e-12)
    np.testing.assert_array_equal(p[0], p0)


def test_pcrb_equals_the_batch_fisher_information_of_the_pass() -> None:
    """The last state's bound is the last block of the inverse of the batch information of all
    states: the prior factor P_0^-1, one factor (s_k - F s_{k-1})^T Q^-1 (.) per step and
    H^T Y_k H per exchange (a direct computation, no recursion)."""
    rng = np.random.default_rng(3)
    k_n = 6
    stamps = 100_000_000 * np.arange(k_n)
    ys = []
    for k in range(k_n):
        a = rng.normal(size=(2, 2))
        ys.append(a @ a.T * (10.0 if k % 2 else 1e-4))  # well and weakly informative fixes
    ys[3] = np.diag([0.0, 50.0])  # one with no information across
    p0 = np.eye(4)
    got = B.pcrb(np.array(ys), stamps, p0, sigma_a_mps2=0.3)
    f, q = kalman.transition(0.1, 0.3)
    big = np.zeros((4 * k_n, 4 * k_n))
    big[:4, :4] += np.linalg.inv(p0)
    qi = np.linalg.inv(q)
    h = np.hstack([np.eye(2), np.zeros((2, 2))])
    for k in range(k_n):
        s = slice(4 * k, 4 * k + 4)
        big[s, s] += h.T @ ys[k] @ h
        if k:
            d = np.zeros((4, 4 * k_n))
            d[:, 4 * k:4 * k + 4] = np.eye(4)
            d[:, 4 * k - 4:4 * k] = -f
            big += d.T @ qi @ d
    for k in range(k_n):  # the filtering bound at k: the batch of the first k + 1 exchanges
        sub = big[:4 * (k + 1), :4 * (k + 1)].copy()
        # remove the later steps' dynamics factors that the sub-matrix double counts on state k
        if k + 1 < k_n:
            d = np.zeros((4, 4 * k_n))
            d[:, 4 * (k + 1):4 * (k + 2)] = np.eye(4)
            d[:, 4 * k:4 * (k + 1)] = -f
            sub -= (d.T @ qi @ d)[:4 * (k + 1), :4 * (k + 1)]
        ref = np.linalg.inv(sub)[4 * k:, 4 * k:]
        ell = np.linalg.cholesky(ref)
        w = np.linalg.solve(ell, np.linalg.solve(ell, got[k]).T)
        np.testing.assert_allclose(w, np.eye(4), atol=1e-9)


def test_bad_input_is_named() -> None:
    pos = np.array([1.6, -30.0, 1.5])
    g = np.ones(1, complex) * 1e-6
    with pytest.raises(TrackerError, match="variant"):
        B.position_information(pos, PATHS[:1], g, g, CFG, variant="all")  # type: ignore[arg-type]
    with pytest.raises(TrackerError, match="dl_gain"):
        B.position_information(pos, PATHS[:2], g, g, CFG)
    with pytest.raises(TrackerError, match="position_m"):
        B.position_information([np.nan, 0.0, 1.5], PATHS[:1], g, g, CFG)
    with pytest.raises(TrackerError, match="orthogonal"):
        B.PathGeometry(2.0 * np.eye(3), np.zeros(3))
    with pytest.raises(TrackerError, match="stamps_ns must increase"):
        B.pcrb(np.zeros((2, 2, 2)), [5, 5], np.eye(4))
