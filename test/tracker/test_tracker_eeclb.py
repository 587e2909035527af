"""EECLB and nuisance removal: the chain against a central-finite-difference Fisher information of
the observation model and against the literal Jacobian chain (support.eeclb_oracle), LOS vs NLOS
order, the resolution cell (direction cosines modulo their period), the joint UL/DL in-cell paths,
the Schur complement of nearly coincident paths and the singular cases."""

from __future__ import annotations

import numpy as np
import pytest
from support import synthetic as syn
from support.eeclb_oracle import eeclb_reference
from v2x_msgs_py.core import geometry, model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core import eeclb as E
from v2x_tracker.core import nuisance as N
from v2x_tracker.core.fix import rsu_rotation
from v2x_tracker.errors import TrackerError

CFG = SystemConfig()
SIGMA2 = CFG.noise_variance_w


def _fd_position_bound(position: np.ndarray, bias_s: float, g_dl: complex, g_ul: complex) -> np.ndarray:
    """[CRB]_{xy} from a Fisher information built by central differences of model.mu with
    respect to theta = [x, y, z, b, a_dl, c_dl, a_ul, c_ul], the gains as rho (1 + a + j c)
    (a reparametrisation of the nuisance that leaves the position bound unchanged)."""
    rot = rsu_rotation(CFG)

    def observe(theta: np.ndarray) -> np.ndarray:
        tau_dl, tau_ul, az, el = geometry.los_channel_parameters(theta[:3], CFG.rsu_position, rot, theta[3])
        rho_dl = g_dl * (1 + theta[4] + 1j * theta[5])
        rho_ul = g_ul * (1 + theta[6] + 1j * theta[7])
        y_dl = model.mu([tau_dl], [0.0], [0.0], [rho_dl], CFG, Link.DL).ravel()
        y_ul = model.mu([tau_ul], [az], [el], [rho_ul], CFG, Link.UL).ravel()
        return np.concatenate([y_dl, y_ul])

    theta0 = np.concatenate([position, [bias_s], np.zeros(4)])
    steps = np.array([1e-3, 1e-3, 1e-3, 1e-3 / SPEED_OF_LIGHT_MPS, 1e-4, 1e-4, 1e-4, 1e-4])
    cols = []
    for i, h in enumerate(steps):
        e = np.zeros(8)
        e[i] = h
        cols.append((observe(theta0 + e) - observe(theta0 - e)) / (2 * h))
    jac = np.stack(cols, axis=1)
    fim = (2.0 / SIGMA2) * np.real(jac.conj().T @ jac)
    return np.linalg.inv(fim)[:2, :2]


@pytest.mark.parametrize("position", [(1.6, -30.0, 1.5), (1.6, 12.0, 1.5), (25.0, 40.0, 1.5), (8.0, -69.0, 2.5)])
def test_single_path_eeclb_equals_finite_difference_fisher_bound(position: tuple[float, float, float]) -> None:
    pos = np.array(position)
    bias = 2.5e-7
    dl, ul = syn.path_sets(pos, CFG, clock_bias_s=bias)
    got = E.eeclb(dl, ul, 0, 0, pos, CFG, mode="los")
    ref = _fd_position_bound(pos, bias, complex(dl.gain[0]), complex(ul.gain[0]))
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6 * np.max(np.abs(ref)))
    # and the literal Jacobian chain (Jacobian-form FIM + los_channel_jacobian)
    np.testing.assert_allclose(got, eeclb_reference(dl, ul, 0, 0, pos, CFG), rtol=1e-10,
                               atol=1e-12 * np.max(np.abs(ref)))


def test_fast_equals_reference_chain_at_a_predicted_position_off_the_truth() -> None:
    pos = np.array([1.6, -30.0, 1.5])
    dl, ul = syn.path_sets(pos, CFG, clock_bias_s=1e-7, extra=[syn.ExtraPath(syn.ground_image(pos), -0.4)])
    pred = pos + np.array([0.4, -0.7, 0.0])
    for mode in ("los", "nlos"):
        got = E.eeclb(dl, ul, 0, 0, pred, CFG, mode=mode)  # type: ignore[arg-type]
        ref = eeclb_reference(dl, ul, 0, 0, pred, CFG, mode=mode)  # type: ignore[arg-type]
        np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-10 * np.max(np.abs(ref)))


@pytest.mark.parametrize("y_m", [-60.0, -30.0, -10.0, 15.0, 45.0])
def test_nlos_minus_los_is_psd_with_the_ground_bounce_in_the_cell(y_m: float) -> None:
    pos = np.array([1.6, y_m, 1.5])
    dl, ul = syn.path_sets(pos, CFG, extra=[syn.ExtraPath(syn.ground_image(pos), -0.5)])
    assert N.resolution_cell(ul, 0, CFG).tolist() == [0, 1]
    assert N.resolution_cell(dl, 0, CFG).tolist() == [0, 1]
    los = E.eeclb_detail(dl, ul, 0, 0, pos, CFG, mode="los")
    nlos = E.eeclb_detail(dl, ul, 0, 0, pos, CFG, mode="nlos")
    assert los.well_posed and nlos.well_posed and nlos.n_ul_in_cell == 2 and los.n_ul_in_cell == 1
    diff = nlos.covariance_m2 - los.covariance_m2
    eig = np.linalg.eigvalsh(0.5 * (diff + diff.T))
    assert eig[0] >= -1e-9 * np.max(np.abs(los.covariance_m2)), eig
    assert np.trace(diff) > 0.0


def test_nlos_equals_los_when_no_path_is_in_the_cell() -> None:
    pos = np.array([1.6, -50.0, 1.5])
    # A wall echo 40 m longer: outside |dtau| < 1/W (c / W = 17.3 m).
    far = syn.ExtraPath((40.0, -20.0, 1.5), 0.3, extra_length_m=40.0)
    dl, ul = syn.path_sets(pos, CFG, extra=[far])
    los = E.eeclb(dl, ul, 0, 0, pos, CFG, mode="los")
    nlos = E.eeclb(dl, ul, 0, 0, pos, CFG, mode="nlos")
    assert np.array_equal(los, nlos)
    # Same delay, resolvable in azimuth (|du_x| > 2 / N_x): outside the UL cell.
    # The LoS at y = -50 m arrives 80 deg off boresight (u_x ~ 0.98); this source is on
    # boresight (map +x, u_x ~ 0) at the same range, so the same delay.
    r_los = np.linalg.norm(pos - CFG.rsu_position)
    el = np.radians(-10.0)
    src = CFG.rsu_position + r_los * np.array([np.cos(el), 0.0, np.sin(el)])
    dl2, ul2 = syn.path_sets(pos, CFG, extra=[syn.ExtraPath(tuple(src), 0.5)])
    ux = np.cos(ul2.elevation_rad) * np.sin(ul2.azimuth_rad)
    assert abs(ux[1] - ux[0]) > 2.0 / CFG.n_x
    assert N.resolution_cell(ul2, 0, CFG).tolist() == [0]
    assert N.resolution_cell(dl2, 0, CFG).tolist() == [0, 1]  # the DL sees delay only


@pytest.mark.parametrize(("d_angle_rad", "d_delay_s"), [(1e-4, 1e-11), (1e-5, 1e-12), (3e-6, 3e-13)])
def test_nlos_schur_complement_is_accurate_for_nearly_coincident_in_cell_paths(
    d_angle_rad: float, d_delay_s: float
) -> None:
    """A nuisance path almost on top of the LoS (the merged ground bounce at the endfire lane
    end) makes the nuisance block near singular (scaled condition 1e14 .. inf): the Schur
    complement taken from the FIM then loses all digits of its small eigenvalue (it even comes
    out negative). The equivalent FIM used by the EECLB must equal an independent reference,
    J_k^T (I - U U^T) J_k with U an orthonormal basis (SVD) of the whitened nuisance columns of
    the shared model's Jacobian, formed as the norm of explicitly projected residual columns: to
    1e-10 of its largest entry and to 1e-4 relative on its smallest eigenvalue."""
    import math

    tau = np.array([2e-7, 2e-7 + d_delay_s])
    az = np.array([0.5, 0.5 + d_angle_rad])
    el = np.array([-0.2, -0.2 - d_angle_rad])
    gain = np.array([3e-6 + 1e-6j, -1e-6 + 2e-6j])
    s2 = CFG.noise_variance_w
    ul = PathSet(Link.UL, 0, tau, az, el, gain)
    got = N.los_information(ul, np.array([0, 1]), CFG, s2)
    jac = model.mu_jacobian(tau, az, el, gain, CFG, Link.UL)
    a = np.vstack([jac.real, jac.imag]) * math.sqrt(2.0 / s2)
    u, _, _ = np.linalg.svd(a[:, 3:], full_matrices=False)
    resid = a[:, :3] - u @ (u.T @ a[:, :3])
    ref = resid.T @ resid
    assert np.max(np.abs(got - ref)) <= 1e-10 * np.max(np.abs(ref))
    lam_got, lam_ref = np.linalg.eigvalsh(got), np.linalg.eigvalsh(ref)
    assert lam_got[0] == pytest.approx(lam_ref[0], rel=1e-4) and lam_ref[0] > 0.0
    fim = model.fisher_information(tau, az, el, gain, CFG, Link.UL, s2)
    assert N.scaled_condition(fim[3:, 3:]) > N.NUISANCE_CONDITION_MAX  # the hard case indeed


def test_nlos_with_in_cell_paths_on_one_link_only() -> None:
    pos = np.array([1.6, -30.0, 1.5])
    dl, ul = syn.path_sets(pos, CFG, extra=[syn.ExtraPath(syn.ground_image(pos), -0.5)])
    ul_los = ul.subset([0])
    dl_los = dl.subset([0])
    for d, u, n in ((dl, ul_los, (2, 1)), (dl_los, ul, (1, 2))):
        res = E.eeclb_detail(d, u, 0, 0, pos, CFG, mode="nlos")
        assert (res.n_dl_in_cell, res.n_ul_in_cell) == n and res.well_posed
        ref = eeclb_reference(d, u, 0, 0, pos, CFG, mode="nlos")
        np.testing.assert_allclose(res.covariance_m2, ref, rtol=1e-8, atol=1e-10 * np.max(np.abs(ref)))


def test_singular_information_gives_large_finite_covariance_and_a_flag() -> None:
    pos = np.array([1.6, -30.0, 1.5])
    dl, ul = syn.path_sets(pos, CFG)
    dead = PathSet(Link.UL, 0, ul.delay_s, ul.azimuth_rad, ul.elevation_rad, np.zeros(1, dtype=complex))
    res = E.eeclb_detail(dl, dead, 0, 0, pos, CFG)
    assert not res.well_posed and "information" in res.reason
    assert np.array_equal(res.covariance_m2, E.SINGULAR_COVARIANCE_M2 * np.eye(2))
    below = np.array([0.0, 0.0, 1.5])
    res = E.eeclb_detail(dl, ul, 0, 0, below, CFG)
    assert not res.well_posed and "below the RSU" in res.reason
    # az = +-90 deg from boresight (endfire) with the prediction on the array axis too (map
    # x = 0): no lateral information at all. Not ill-posed any more: information form, the
    # unobserved variance capped (test_tracker_endfire.py has the rest).
    endfire = PathSet(Link.UL, 0, ul.delay_s, [np.pi / 2], [0.0], ul.gain)
    res = E.eeclb_detail(dl, endfire, 0, 0, np.array([0.0, -30.0, 1.5]), CFG)
    assert res.well_posed and res.information_form and res.angles_from_prediction
    assert np.all(np.isfinite(res.covariance_m2))
    np.testing.assert_allclose(np.linalg.eigvalsh(res.covariance_m2)[1], E.SINGULAR_COVARIANCE_M2, rtol=1e-12)


def test_bad_arguments_name_the_field() -> None:
    pos = np.array([1.6, -30.0, 1.5])
    dl, ul = syn.path_sets(pos, CFG)
    with pytest.raises(TrackerError, match="mode="):
        E.eeclb(dl, ul, 0, 0, pos, CFG, mode="xyz")  # type: ignore[arg-type]
    with pytest.raises(TrackerError, match="ul_index=3"):
        E.eeclb(dl, ul, 0, 3, pos, CFG)
    with pytest.raises(TrackerError, match="dl.link"):
        E.eeclb(ul, dl, 0, 0, pos, CFG)
    with pytest.raises(TrackerError, match="predicted_position_m"):
        E.eeclb(dl, ul, 0, 0, [1.0, np.nan, 1.5], CFG)
    with pytest.raises(TrackerError, match="noise_variance_w"):
        E.eeclb(dl, ul, 0, 0, pos, CFG, noise_variance_w=-1.0)


def test_fixes_from_crb_distributed_channel_errors_have_covariance_r() -> None:
    """Monte Carlo through the real fix: channel errors drawn from the per-link bounds
    (1/J_DL for tau_DL, J_UL^-1 for (tau_UL, az, el)) give fixes whose horizontal sample
    covariance is R_k (first order; 4000 draws, sampling error ~ 2 %, tolerance 8 %)."""
    from v2x_tracker.core.fix import position_fix

    pos = np.array([1.6, -30.0, 1.5])
    dl, ul = syn.path_sets(pos, CFG, clock_bias_s=1e-7)
    res = E.eeclb_detail(dl, ul, 0, 0, pos, CFG)
    cov_eta = np.linalg.inv(res.channel_fim)  # of [L_DL, L_UL, az, el], L = c tau [m]
    rng = np.random.default_rng(11)
    draws = rng.multivariate_normal(np.zeros(4), cov_eta, size=4000)
    draws[:, :2] /= SPEED_OF_LIGHT_MPS
    fixes = np.array([position_fix(dl.delay_s[0] + e[0], ul.delay_s[0] + e[1], ul.azimuth_rad[0] + e[2],
                                   ul.elevation_rad[0] + e[3], CFG) for e in draws])
    sample = np.cov((fixes[:, :2] - pos[:2]).T)
    r = res.covariance_m2
    # compare in the whitened frame: R^-1/2 C R^-1/2 ~ I
    l_inv = np.linalg.inv(np.linalg.cholesky(r))
    np.testing.assert_allclose(l_inv @ sample @ l_inv.T, np.eye(2), atol=0.08)


def _at_u(ul: PathSet, u_x: list[float]) -> PathSet:
    """The UL paths with their direction cosines u_x replaced (elevations kept)."""
    el = np.asarray(ul.elevation_rad)
    az = np.arcsin(np.asarray(u_x) / np.cos(el))
    return PathSet(Link.UL, ul.stamp_ns, ul.delay_s, az, el, ul.gain)


def test_resolution_cell_compares_direction_cosines_modulo_their_period() -> None:
    """A mirror component at -u_x of an endfire LoS (u_x = 0.98) is 0.04 away modulo the period 2,
    inside the Rayleigh cell 2 / N_x = 0.5: it is in the cell (it was not without the period)."""
    pos = np.array([1.6, -60.0, 1.5])
    _, ul = syn.path_sets(pos, CFG, extra=[syn.ExtraPath(tuple(pos), 0.7)])  # a second path, same delay
    el0 = float(ul.elevation_rad[0])
    ul = _at_u(ul, [0.98 * np.cos(el0), -0.98 * np.cos(el0)])
    assert N.resolution_cell(ul, 0, CFG).tolist() == [0, 1]
    ul_far = _at_u(ul, [0.98 * np.cos(el0), 0.2])  # 0.78 away: resolvable
    assert N.resolution_cell(ul_far, 0, CFG).tolist() == [0]


def test_joint_dl_paths_add_the_paths_the_dl_merged() -> None:
    """The UL resolves the ground bounce, the DL estimate has one path: the joint DL set gets the
    bounce at tau_DL,LoS + (tau_UL,b - tau_UL,LoS) with the UL gain times the LoS gain ratio; a DL
    that resolved it gets nothing; a UL component at the LoS delay (an alias of the LoS) adds
    nothing; two UL paths near one DL path add the weaker one."""
    pos = np.array([1.6, -30.0, 1.5])
    bias = 1.3e-7
    dl, ul = syn.path_sets(pos, CFG, clock_bias_s=bias, extra=[syn.ExtraPath(syn.ground_image(pos), -0.5)])
    dl_one = PathSet(Link.DL, 0, dl.delay_s[:1], [0.0], [0.0], dl.gain[:1] * 1.1)  # merged: one path
    cell = N.resolution_cell(ul, 0, CFG)
    joint, n = N.joint_dl_paths(dl_one, 0, ul, 0, CFG, cell)
    assert n == 1 and len(joint) == 2
    assert joint.delay_s[1] == pytest.approx(dl_one.delay_s[0] + ul.delay_s[1] - ul.delay_s[0], rel=1e-15)
    assert joint.gain[1] == pytest.approx(ul.gain[1] * dl_one.gain[0] / ul.gain[0], rel=1e-14)
    assert N.joint_dl_paths(dl, 0, ul, 0, CFG, cell)[1] == 0  # the DL resolved the bounce
    alias = PathSet(Link.UL, 0, np.r_[ul.delay_s, ul.delay_s[0]], np.r_[ul.azimuth_rad, -ul.azimuth_rad[0]],
                    np.r_[ul.elevation_rad, ul.elevation_rad[0]], np.r_[ul.gain, 0.5 * ul.gain[0]])
    j2, n2 = N.joint_dl_paths(dl_one, 0, alias, 0, CFG, N.resolution_cell(alias, 0, CFG))
    assert n2 == 1 and np.array_equal(j2.delay_s, joint.delay_s)
    # two UL echoes 9.6 and 9.9 m longer (one strong, one weak), one DL echo 9.7 m longer: the DL
    # path stands for the strong one, the weak one is appended
    c = SPEED_OF_LIGHT_MPS
    t_ul = ul.delay_s[0] + np.array([0.0, 9.6, 9.9]) / c
    ul3 = PathSet(Link.UL, 0, t_ul, [ul.azimuth_rad[0]] * 3, [ul.elevation_rad[0], 0.2, -0.3],
                  ul.gain[0] * np.array([1.0, 2.0, 0.3]))
    dl2 = PathSet(Link.DL, 0, dl.delay_s[0] + np.array([0.0, 9.7]) / c, [0.0, 0.0], [0.0, 0.0],
                  dl.gain[0] * np.array([1.0, 2.0]))
    j3, n3 = N.joint_dl_paths(dl2, 0, ul3, 0, CFG, np.arange(3))
    assert n3 == 1 and (j3.delay_s[2] - dl2.delay_s[0]) * c == pytest.approx(9.9, rel=1e-9)
    # the joint EECLB is the NLOS EECLB of the completed DL set, looser than the DL's own
    nlos = E.eeclb_detail(dl_one, ul, 0, 0, pos, CFG, mode="nlos")
    res = E.eeclb_detail(dl_one, ul, 0, 0, pos, CFG, mode="joint")
    assert res.n_dl_in_cell == 2 and nlos.n_dl_in_cell == 1
    np.testing.assert_allclose(res.covariance_m2, E.eeclb(joint, ul, 0, 0, pos, CFG, mode="nlos"), rtol=1e-12)
    np.testing.assert_allclose(res.covariance_m2, eeclb_reference(dl_one, ul, 0, 0, pos, CFG, mode="joint"),
                               rtol=1e-8)
    assert np.linalg.eigvalsh(res.covariance_m2 - nlos.covariance_m2)[0] >= -1e-12 * np.max(nlos.covariance_m2)
