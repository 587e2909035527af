"""The shared observation model against its definitions (docs/conventions.md, "Frames and
geometry", "Propagation and signals"): steering, mu, its Jacobian against central differences,
the separable Fisher information against the Jacobian form (support.fisher_oracle)."""

from __future__ import annotations

import numpy as np
import pytest
from support.fisher_oracle import jacobian_fisher_information, schur
from v2x_msgs_py.core import geometry, model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.types import Link, PathSet, SystemConfig

CFG = SystemConfig()
SIGMA2 = CFG.noise_variance_w
RNG = np.random.default_rng(20261213)


@pytest.mark.parametrize("trial", range(20))
def test_steering_vector_is_plane_wave_at_element_positions(trial: int) -> None:
    """[a]_{n_x N_z + n_z} = exp(j 2 pi / lambda p(n_x, n_z) . u) to 1e-12 (docs/conventions.md,
    "Frames and geometry")."""
    az, el = RNG.uniform(-np.pi / 2, np.pi / 2), RNG.uniform(-np.pi / 2, np.pi / 2)
    a = model.steering_vector(az, el, CFG)
    u = geometry.direction_local(az, el)
    for n_x in range(CFG.n_x):
        for n_z in range(CFG.n_z):
            p = np.array([n_x * CFG.d_x_m, 0.0, n_z * CFG.d_z_m])
            expected = np.exp(1j * 2 * np.pi / CFG.wavelength_m * p @ u)
            assert abs(a[n_x * CFG.n_z + n_z] - expected) < 1e-12


def test_mu_is_sum_of_outer_products() -> None:
    tau, az, el, g = [1e-7, 1.3e-7], [0.2, -0.4], [-0.3, 0.1], [1 + 2j, -0.5j]
    y = model.mu(tau, az, el, g, CFG, Link.UL)
    k = np.arange(CFG.n_subcarriers)
    ref = np.zeros((CFG.n_z, CFG.n_x, CFG.n_subcarriers), dtype=complex)
    for i in range(2):
        a_z = model.steering_z(el[i], CFG)[0]
        a_x = model.steering_x(az[i], el[i], CFG)[0]
        d = np.exp(-2j * np.pi * k * CFG.subcarrier_spacing_hz * tau[i])
        ref += g[i] * np.einsum("z,x,k->zxk", a_z, a_x, d)
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-12)
    dl = model.mu(tau, az, el, g, CFG, Link.DL)
    assert dl.shape == (1, 1, CFG.n_subcarriers)
    np.testing.assert_allclose(dl[0, 0], ref[0, 0], atol=1e-12)  # element (0, 0) = reference point


def _real_params(link: Link, tau: np.ndarray, az: np.ndarray, el: np.ndarray, g: np.ndarray) -> np.ndarray:
    rows = [tau, az, el, g.real, g.imag] if link is Link.UL else [tau, g.real, g.imag]
    return np.stack(rows, axis=1).ravel()


def _mu_of(link: Link, xi: np.ndarray) -> np.ndarray:
    n = model.params_per_path(link)
    p = xi.reshape(-1, n)
    if link is Link.UL:
        return model.mu(p[:, 0], p[:, 1], p[:, 2], p[:, 3] + 1j * p[:, 4], CFG, link).ravel()
    zero = np.zeros(p.shape[0])
    return model.mu(p[:, 0], zero, zero, p[:, 1] + 1j * p[:, 2], CFG, link).ravel()


@pytest.mark.parametrize("link", list(Link))
def test_jacobian_matches_central_differences(link: Link) -> None:
    tau = np.array([1.0e-7, 1.2e-7, 2.1e-7])
    az = np.array([0.3, -0.7, 1.1])
    el = np.array([-0.2, 0.15, 0.05])
    g = np.array([1e-6 + 2e-6j, -3e-7j, 5e-7])
    jac = model.mu_jacobian(tau, az, el, g, CFG, link)
    xi = _real_params(link, tau, az, el, g)
    steps = np.where(np.arange(xi.size) % model.params_per_path(link) == 0, 1e-12, 1e-6)
    if link is Link.UL:
        steps = np.tile([1e-12, 1e-6, 1e-6, 1e-9, 1e-9], 3)
    else:
        steps = np.tile([1e-12, 1e-9, 1e-9], 3)
    for col in range(xi.size):
        e = np.zeros_like(xi)
        e[col] = steps[col]
        fd = (_mu_of(link, xi + e) - _mu_of(link, xi - e)) / (2 * steps[col])
        scale = np.max(np.abs(jac[:, col]))
        assert np.max(np.abs(fd - jac[:, col])) <= 1e-6 * scale, f"column {col}"


def test_fisher_information_single_path_delay_closed_form() -> None:
    """For one path the delay block of the FIM is 2|rho|^2/sigma^2 N_ant sum_k (2 pi k df)^2."""
    g, sigma2 = 3e-7 + 1e-7j, CFG.noise_variance_w
    fim = model.fisher_information([1e-7], [0.3], [-0.2], [g], CFG, Link.UL, sigma2)
    k = np.arange(CFG.n_subcarriers)
    expected = 2 * abs(g) ** 2 / sigma2 * CFG.n_z * CFG.n_x * np.sum((2 * np.pi * k * CFG.subcarrier_spacing_hz) ** 2)
    assert fim[0, 0] == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(fim, fim.T, rtol=0, atol=0)
    assert np.all(np.linalg.eigvalsh(fim) > 0)


def test_noise_variance_is_link_budget() -> None:
    """-174 dBm/Hz + 10 log10(60 kHz) + 8 dB - 10 log10(12) in watts."""
    expected_dbm = -174 + 10 * np.log10(60e3) + 8 - 10 * np.log10(12)
    assert 10 * np.log10(CFG.noise_variance_w) + 30 == pytest.approx(expected_dbm, abs=1e-12)
    assert CFG.tx_power_per_subcarrier_w == pytest.approx(1e-2 / 288, rel=1e-15)


def test_rotation_and_boresight() -> None:
    rot = geometry.rotation_matrix(*CFG.rsu_rpy_rad)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(rot @ [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], atol=1e-15)  # boresight +x
    r, az, el = geometry.range_azel([10.0, 0.0, 10.0], CFG.rsu_position, rot)
    assert (r, az, el) == pytest.approx((10.0, 0.0, 0.0), abs=1e-14)


@pytest.mark.parametrize("pos", [[1.6, -70.0, 1.5], [1.6, 3.0, 1.5], [25.0, 40.0, 1.5], [5.0, -12.0, 7.0]])
def test_geometry_jacobians_match_central_differences(pos: list[float]) -> None:
    rot = geometry.rotation_matrix(0.05, -0.1, -np.pi / 2 + 0.2)
    x0 = np.array(pos)
    m = geometry.range_azel_jacobian(x0, CFG.rsu_position, rot)
    j4 = geometry.los_channel_jacobian(x0, CFG.rsu_position, rot)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (
            geometry.range_azel(x0 + e, CFG.rsu_position, rot) - geometry.range_azel(x0 - e, CFG.rsu_position, rot)
        ) / (2 * h)
        np.testing.assert_allclose(m[:, i], fd, rtol=1e-6, atol=1e-12)
        fd4 = (
            geometry.los_channel_parameters(x0 + e, CFG.rsu_position, rot, 3e-8)
            - geometry.los_channel_parameters(x0 - e, CFG.rsu_position, rot, 3e-8)
        ) / (2 * h)
        np.testing.assert_allclose(j4[:, i], fd4, rtol=1e-6, atol=1e-15)
    np.testing.assert_array_equal(j4[:, 3], [1.0, -1.0, 0.0, 0.0])


def test_fix_inverts_range_azel_and_rtt_cancels_bias() -> None:
    rot = geometry.rotation_matrix(*CFG.rsu_rpy_rad)
    x = np.array([1.6, 33.3, 1.5])
    tau_dl, tau_ul, az, el = geometry.los_channel_parameters(x, CFG.rsu_position, rot, 2.5e-7)
    r = geometry.rtt_range_m(tau_dl, tau_ul)
    assert r == pytest.approx(np.linalg.norm(x - CFG.rsu_position), rel=1e-14)
    assert tau_dl - tau_ul == pytest.approx(5e-7, rel=1e-9)
    np.testing.assert_allclose(geometry.position_from_range_azel(r, az, el, CFG.rsu_position, rot), x, atol=1e-12)
    assert r / SPEED_OF_LIGHT_MPS == pytest.approx((tau_dl + tau_ul) / 2, rel=1e-15)


# ------------------------------------------------------------------ the Fisher information
def _random_paths(rng: np.random.Generator, link: Link, n: int) -> tuple[np.ndarray, ...]:
    tau = rng.uniform(30e-9, 300e-9, size=n)
    az = rng.uniform(-1.2, 1.2, size=n) if link is Link.UL else np.zeros(n)
    el = rng.uniform(-1.0, 0.5, size=n) if link is Link.UL else np.zeros(n)
    g = (rng.normal(size=n) + 1j * rng.normal(size=n)) * 1e-6
    return tau, az, el, g


@pytest.mark.parametrize("link", [Link.UL, Link.DL])
@pytest.mark.parametrize("n_paths", [1, 2, 3])
def test_separable_fisher_information_equals_the_jacobian_form(link: Link, n_paths: int) -> None:
    """model.fisher_information (separable moments) == 2/sigma^2 Re{J^H J} with the explicit
    Jacobian (the oracle) to 1e-11 of the largest entry, for two array sizes."""
    rng = np.random.default_rng(n_paths + (10 if link is Link.UL else 0))
    for cfg in (CFG, SystemConfig(n_z=3, n_x=5, n_subcarriers=64, subcarrier_spacing_hz=120e3)):
        for _ in range(3):
            p = _random_paths(rng, link, n_paths)
            ref = jacobian_fisher_information(*p, cfg, link, SIGMA2)
            fast = model.fisher_information(*p, cfg, link, SIGMA2)
            np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-11 * np.max(np.abs(ref)))


@pytest.mark.parametrize("link", [Link.UL, Link.DL])
def test_whitened_jacobian_is_a_factor_of_the_fisher_information(link: Link) -> None:
    """A^T A = Xi (to 1e-11 of the largest entry) on N_z N_x 2P compressed rows per part."""
    rng = np.random.default_rng(4)
    p = _random_paths(rng, link, 3)
    a = model.whitened_jacobian(*p, CFG, link, SIGMA2)
    fim = model.fisher_information(*p, CFG, link, SIGMA2)
    n_ant = CFG.n_z * CFG.n_x if link is Link.UL else 1
    assert a.shape == (2 * n_ant * 6, fim.shape[0])
    np.testing.assert_allclose(a.T @ a, fim, rtol=0, atol=1e-11 * np.max(np.abs(fim)))


@pytest.mark.parametrize("link", [Link.UL, Link.DL])
def test_single_path_information_equals_the_schur_complement_of_the_gains(link: Link) -> None:
    rng = np.random.default_rng(5)
    n_keep = 3 if link is Link.UL else 1
    for cfg in (CFG, SystemConfig(n_z=3, n_x=5, n_subcarriers=64, subcarrier_spacing_hz=120e3)):
        for _ in range(5):
            tau, az, el, g = _random_paths(rng, link, 1)
            ref = schur(jacobian_fisher_information(tau, az, el, g, cfg, link, SIGMA2), n_keep)
            got = model.single_path_information(tau[0], az[0], el[0], g[0], cfg, link, SIGMA2)
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9 * np.max(np.abs(ref)))


def test_angle_jacobian_reparametrises_the_fisher_information() -> None:
    """With G = d(u_x, u_z)/d(az, el) at the own angles it is the default; with G = (1, 0, 1) it
    is the information of the direction cosines, and the two are related by the chain rule."""
    rng = np.random.default_rng(9)
    tau, az, el, g = _random_paths(rng, Link.UL, 3)
    ref = model.fisher_information(tau, az, el, g, CFG, Link.UL, SIGMA2)
    own = model.fisher_information(tau, az, el, g, CFG, Link.UL, SIGMA2, angle_jacobian=model.angle_jacobian_at(az, el))
    np.testing.assert_array_equal(own, ref)
    native = model.fisher_information(tau, az, el, g, CFG, Link.UL, SIGMA2,
                                      angle_jacobian=np.tile([1.0, 0.0, 1.0], (3, 1)))
    grad = model.angle_jacobian_at(az, el)
    chain = np.eye(15)
    for i in range(3):
        chain[5 * i + 1:5 * i + 3, 5 * i + 1:5 * i + 3] = [[grad[i, 0], grad[i, 1]], [0.0, grad[i, 2]]]
    np.testing.assert_allclose(chain.T @ native @ chain, ref, rtol=0, atol=1e-11 * np.max(np.abs(ref)))


def test_fisher_information_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="noise_variance_w"):
        model.fisher_information([1e-7], [0.1], [0.0], [1e-6], CFG, Link.UL, 0.0)
    with pytest.raises(ValueError, match="gain has shape"):
        model.fisher_information([1e-7, 2e-7], [0.1, 0.2], [0.0, 0.0], [1e-6], CFG, Link.UL, SIGMA2)
    with pytest.raises(ValueError, match="angle_jacobian"):
        model.fisher_information([1e-7], [0.1], [0.0], [1e-6], CFG, Link.UL, SIGMA2, angle_jacobian=np.ones((2, 3)))


def test_direction_cosines_are_compared_modulo_their_period() -> None:
    """u and u + 2 give the same steering vector at lambda/2, so their distance is 0; the mirror
    -u of an endfire direction u = 0.98 is 0.04 away, not 1.96."""
    a = model.steering_vector(np.arcsin(0.98), 0.0, CFG)
    u_alias = 0.98 - 2.0
    n_x = np.arange(CFG.n_x)
    alias = np.kron(np.exp(1j * np.pi * u_alias * n_x), np.ones(CFG.n_z))
    np.testing.assert_allclose(a, alias, atol=1e-12)
    np.testing.assert_allclose(model.wrap_direction_cosine([0.98 - (-0.98), 2.0, -1.0, 0.3]), [-0.04, 0.0, -1.0, 0.3],
                               atol=1e-12)
    # a general spacing: period 2 pi / kd
    assert float(model.wrap_direction_cosine(1.5, kd_rad=2.0 * np.pi)) == pytest.approx(-0.5)


def _three_paths(link: Link) -> PathSet:
    """Three paths 0.2-0.6 cells apart, away from endfire (azimuth and elevation 0 on the DL)."""
    w = CFG.bandwidth_hz
    tau = np.array([1e-7, 1e-7 + 0.2 / w, 1e-7 + 0.6 / w])
    az, el = np.array([0.3, -0.2, 0.5]), np.array([-0.2, -0.35, 0.1])
    if link is Link.DL:
        az, el = np.zeros(3), np.zeros(3)
    return PathSet(link, 0, tau, az, el, np.array([2e-6 + 1e-6j, -1e-6j, 5e-7 + 0j]))


@pytest.mark.parametrize("link", [Link.UL, Link.DL])
def test_delay_variance_is_the_diagonal_of_the_inverse_fisher_information(link: Link) -> None:
    """[Xi^-1]_tau,tau by QR of the whitened Jacobian (u-parametrised angles) against the inverse of
    the Jacobian-form FIM in (az, el) (support.fisher_oracle): a delay's bound does not depend on
    an invertible reparametrisation of the other parameters. Three paths 0.2-0.6 cells apart, away
    from endfire, so the inverse is good to ~1e-10; tolerance 1e-7."""
    paths = _three_paths(link)
    tau, az, el, g = paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain
    fim = jacobian_fisher_information(tau, az, el, g, CFG, link, SIGMA2)
    inv = np.linalg.inv(fim)
    n = model.params_per_path(link)
    for i in range(3):
        assert model.delay_variance_s2(paths, i, CFG, SIGMA2) == pytest.approx(inv[i * n, i * n], rel=1e-7)


def test_delay_variance_of_one_path_is_the_closed_form_and_of_a_double_path_infinite() -> None:
    """One path: 1 / the closed-form information (the gain's Schur complement); two identical paths:
    no information on either delay (inf); an index outside the set: ValueError."""
    one = PathSet(Link.UL, 0, np.array([1e-7]), np.array([0.4]), np.array([-0.2]), np.array([1e-6 + 0j]))
    j = model.single_path_information(1e-7, 0.4, -0.2, 1e-6 + 0j, CFG, Link.UL, SIGMA2)
    assert model.delay_variance_s2(one, 0, CFG, SIGMA2) == pytest.approx(1.0 / j[0, 0], rel=1e-9)
    double = PathSet(Link.DL, 0, np.array([1e-7, 1e-7]), np.zeros(2), np.zeros(2), np.array([1e-6, 2e-6 + 0j]))
    assert model.delay_variance_s2(double, 0, CFG, SIGMA2) == np.inf
    with pytest.raises(ValueError, match="index=2"):
        model.delay_variance_s2(one, 2, CFG, SIGMA2)


def _azel_to_u(az: float, el: float) -> np.ndarray:
    """d (tau, u_x, u_z) / d (tau, az, el) of one path (model.angle_jacobian_at)."""
    g = model.angle_jacobian_at(az, el)[0]
    return np.array([[1.0, 0.0, 0.0], [0.0, g[0], g[1]], [0.0, 0.0, g[2]]])


def _geometry_tie(paths: PathSet) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(n, n_g, D in (tau, u_x, u_z) or tau, the same D in (tau, az, el)) of a tie of path 2's
    geometry to path 0's: D_azel = (d u / d(az, el) at path 2)^-1 D (d u / d(az, el) at path 0)."""
    n = model.params_per_path(paths.link)
    if paths.link is Link.DL:
        return n, 1, np.array([[0.7]]), np.array([[0.7]])
    az, el = paths.azimuth_rad, paths.elevation_rad
    d_u = np.array([[1.0, 0.0, 0.0], [2e-9, 0.9, 0.1], [-1e-9, 0.05, 1.1]])
    return n, 3, d_u, np.linalg.solve(_azel_to_u(az[2], el[2]), d_u @ _azel_to_u(az[0], el[0]))


@pytest.mark.parametrize("link", [Link.UL, Link.DL])
def test_tied_delay_variance_is_the_bound_of_the_reparametrised_model(link: Link) -> None:
    """Path 2's geometry tied to path 0's, d g_2 = D d g_0 (D in (tau, u_x, u_z) on the UL): the
    bound of path 0's delay against the inverse of T^T Xi T, Xi the Jacobian-form FIM in
    (tau, az, el, Re, Im) (support.fisher_oracle) and T the chain rule from the reduced
    parameters (path 2's gain kept), D carried into (az, el) by the two paths' d u / d(az, el).
    Three paths 0.2-0.6 cells apart away from endfire (inverse good to ~1e-10); tolerance 1e-7."""
    paths = _three_paths(link)
    tau, az, el, g = paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain
    n, n_geo, d_u, d_azel = _geometry_tie(paths)
    fim = jacobian_fisher_information(tau, az, el, g, CFG, link, SIGMA2)
    keep = [c for c in range(3 * n) if not 2 * n <= c < 2 * n + n_geo]
    t = np.zeros((3 * n, len(keep)))
    for col, c in enumerate(keep):
        t[c, col] = 1.0
    t[2 * n : 2 * n + n_geo, :n_geo] = d_azel
    inv = np.linalg.inv(t.T @ fim @ t)
    got = model.tied_delay_variance_s2(paths, 0, [(0, 2, d_u)], CFG, SIGMA2)
    assert got == pytest.approx(inv[0, 0], rel=1e-7)
    # D = 0: path 2's geometry known, the FIM with its geometric rows and columns removed
    known = np.linalg.inv(fim[np.ix_(keep, keep)])
    assert model.tied_delay_variance_s2(paths, 0, [(0, 2, np.zeros((n_geo, n_geo)))], CFG, SIGMA2) == pytest.approx(
        known[0, 0], rel=1e-7)
    # no tie: the untied bound, and the tie can only add information
    assert model.tied_delay_variance_s2(paths, 0, [], CFG, SIGMA2) == model.delay_variance_s2(paths, 0, CFG, SIGMA2)
    assert got < model.delay_variance_s2(paths, 0, CFG, SIGMA2)


def test_tied_delay_variance_refuses_a_bad_tie() -> None:
    """A tie of the bounded path, a path tied twice, a D or E of the wrong shape or not finite, an
    index outside the set: ValueError naming the tie."""
    paths = PathSet(Link.DL, 0, np.array([1e-7, 1.1e-7, 1.2e-7]), np.zeros(3), np.zeros(3),
                    np.array([1e-6, 2e-6, 1e-6 + 0j]))
    one = np.ones((1, 1))
    for ties, match in (([(1, 0, one)], "bounded"), ([(0, 1, one), (2, 1, one)], "tied twice"),
                        ([(0, 1, np.ones((2, 2)))], "shape"), ([(0, 1, np.full((1, 1), np.nan))], "finite"),
                        ([(0, 3, one)], r"tie \(0, 3\)"), ([(0, 1, one, np.ones(3))], "E has shape")):
        with pytest.raises(ValueError, match=match):
            model.tied_delay_variance_s2(paths, 0, ties, CFG, SIGMA2)


def _ratio_tie(paths: PathSet) -> tuple[int, int, np.ndarray, np.ndarray]:
    """:func:`_geometry_tie` with path 2's gain tied too, rho_2 = kappa rho_0 (kappa of the set):
    (n, n_g, D [n, n] in u, the same in (az, el))."""
    n, n_geo, d_u, d_azel = _geometry_tie(paths)
    kappa = complex(paths.gain[2] / paths.gain[0])
    d_full_u, d_full_azel = np.zeros((n, n)), np.zeros((n, n))
    d_full_u[:n_geo, :n_geo], d_full_azel[:n_geo, :n_geo] = d_u, d_azel
    d_full_u[n_geo:, n_geo:] = d_full_azel[n_geo:, n_geo:] = [[kappa.real, -kappa.imag], [kappa.imag, kappa.real]]
    return n, n_geo, d_full_u, d_full_azel


@pytest.mark.parametrize("link", [Link.UL, Link.DL])
def test_tied_delay_variance_with_a_known_gain_ratio_and_an_unknown_phase(link: Link) -> None:
    """Path 2 tied to path 0 in all its parameters, rho_2 = kappa rho_0 (D [n, n] with the gain
    block of kappa), then the same with kappa's phase unknown (one appended column E = d p_2 /
    d phi): against the inverse of T^T Xi T of the Jacobian-form FIM (T the chain rule, E its
    last column). The known ratio adds information to the free-gain tie, the unknown phase takes
    part of it back. Tolerance 1e-7 (as above)."""
    paths = _three_paths(link)
    tau, az, el, g = paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain
    n, n_geo, d_full_u, d_full_azel = _ratio_tie(paths)
    e_phase = np.zeros((n, 1))
    e_phase[n_geo:, 0] = [(1j * g[2]).real, (1j * g[2]).imag]
    fim = jacobian_fisher_information(tau, az, el, g, CFG, link, SIGMA2)
    t = np.zeros((3 * n, 2 * n + 1))
    t[: 2 * n, : 2 * n] = np.eye(2 * n)
    t[2 * n :, :n] = d_full_azel
    t[2 * n :, 2 * n :] = e_phase
    known = np.linalg.inv(t[:, : 2 * n].T @ fim @ t[:, : 2 * n])[0, 0]
    phase = np.linalg.inv(t.T @ fim @ t)[0, 0]
    got_known = model.tied_delay_variance_s2(paths, 0, [(0, 2, d_full_u)], CFG, SIGMA2)
    got_phase = model.tied_delay_variance_s2(paths, 0, [(0, 2, d_full_u, e_phase)], CFG, SIGMA2)
    assert got_known == pytest.approx(known, rel=1e-7)
    assert got_phase == pytest.approx(phase, rel=1e-7)
    free_gain = model.tied_delay_variance_s2(paths, 0, [(0, 2, d_full_u[:n_geo, :n_geo])], CFG, SIGMA2)
    assert got_known < got_phase <= free_gain * (1 + 1e-9)


@pytest.mark.parametrize("link", [Link.UL, Link.DL])
def test_tied_delay_bias_is_the_least_squares_step_of_the_misfit(link: Link) -> None:
    """tied_delay_bias_s against (T^T Xi T)^-1 T^T J^T r with the explicit Jacobian J of
    model.mu_jacobian in (tau, az, el, Re, Im) (rel 1e-6), for path 2 tied to path 0 with a known
    gain ratio and a misfit of path 2's gain ratio by +10 %; and the closed form: a misfit that is a
    move of path 0's delay by delta in the tied model (its image moved by D with it) is a bias of
    exactly delta (rel 1e-9); a bad misfit: ValueError."""
    paths = _three_paths(link)
    tau, az, el, g = paths.delay_s, paths.azimuth_rad, paths.elevation_rad, paths.gain
    n, n_geo, d_full_u, d_full_azel = _ratio_tie(paths)
    v = np.zeros(n)
    v[n_geo:] = [-0.1 * g[2].real, -0.1 * g[2].imag]
    jac = model.mu_jacobian(tau, az, el, g, CFG, link) * np.sqrt(2.0 / SIGMA2)
    a = np.concatenate([jac.real, jac.imag])
    t = np.zeros((3 * n, 2 * n))
    t[: 2 * n, : 2 * n] = np.eye(2 * n)
    t[2 * n :, :n] = d_full_azel
    at = a @ t
    ref = np.linalg.solve(at.T @ at, at.T @ (a[:, 2 * n : 3 * n] @ v))[0]
    got = model.tied_delay_bias_s(paths, 0, [(0, 2, d_full_u)], [(2, v)], CFG, SIGMA2)
    assert got == pytest.approx(ref, rel=1e-6)
    shift = np.zeros(n)
    shift[0] = 3e-11  # path 0's delay moved in the tied model: its image moves by D along with it
    misfit = [(0, shift), (2, d_full_u @ shift)]
    assert model.tied_delay_bias_s(paths, 0, [(0, 2, d_full_u)], misfit, CFG, SIGMA2) == pytest.approx(3e-11, rel=1e-9)
    with pytest.raises(ValueError, match="misfit of path 2"):
        model.tied_delay_bias_s(paths, 0, [], [(2, np.ones(n + 1))], CFG, SIGMA2)
