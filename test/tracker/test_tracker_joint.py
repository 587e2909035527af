"""The EECLB of the joint UL/DL model (v2x_tracker.core.nuisance.joint_los_covariance, eeclb mode
``joint`` with a DL tied to the UL): the joint model's bound and the two-step estimator's
covariance against the same quantities built from a central-finite-difference Jacobian of the
stacked observation model of both links, the single-path case against the per-link bound, and
the EECLB chain."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import synthetic as syn
from v2x_msgs_py.core import model
from v2x_msgs_py.core.reciprocity import find_tie, tied_paths
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core import eeclb as E
from v2x_tracker.core import nuisance as N

CFG = SystemConfig()
SIGMA2 = CFG.noise_variance_w
PERIOD = 1.0 / CFG.subcarrier_spacing_hz
OFFSET_S = 2.6e-7  # s = 2 b


def _scene(position: tuple[float, float, float], extras: int = 0) -> tuple[PathSet, PathSet]:
    """UL paths (LoS, ground bounce, a wall echo 6 m longer) and the tied DL (c = 0.8 + 0.3j)
    with ``extras`` DL-only paths."""
    pos = np.array(position)
    _, ul = syn.path_sets(pos, CFG, clock_bias_s=-0.5 * OFFSET_S, extra=[
        syn.ExtraPath(syn.ground_image(pos), amplitude=-0.6),
        syn.ExtraPath((40.0 - pos[0], pos[1], pos[2]), amplitude=0.5, extra_length_m=0.0)])
    dl = tied_paths(ul, OFFSET_S, 0.8 + 0.3j, [float(ul.delay_s[0]) + OFFSET_S + 9e-8][:extras],
                    [2e-6 + 1e-6j][:extras], PERIOD)
    return dl, ul


def _fd_covariance(dl: PathSet, ul: PathSet, dl_index: int, *, two_step: bool) -> np.ndarray:
    """Sigma_eta from central differences of model.mu of both links with respect to
    psi = (per UL path: tau, az, el, Re rho, Im rho; s, Re c, Im c; per extra: t, Re g, Im g),
    eta = (tau_DL of DL path ``dl_index``, tau_UL, az, el of UL path 0): the joint ML's bound
    M F^-1 M^T, or the covariance of the linearised two-step estimator (UL least squares, then the
    DL's phi with theta fixed) as explicit matrices A with Cov = A Cov(noise) A^T."""
    tie = find_tie(dl, ul, PERIOD, CFG.bandwidth_hz)
    assert tie is not None
    n_ul = len(ul)
    extras = list(tie.extras)
    psi0 = []
    for i in range(n_ul):
        psi0 += [ul.delay_s[i], ul.azimuth_rad[i], ul.elevation_rad[i], ul.gain[i].real, ul.gain[i].imag]
    psi0 += [tie.offset_s, tie.scale.real, tie.scale.imag]
    for k in extras:
        psi0 += [dl.delay_s[k], dl.gain[k].real, dl.gain[k].imag]
    psi0 = np.array(psi0)
    n_t = 5 * n_ul

    def observe(psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th = psi[:n_t].reshape(n_ul, 5)
        rho = th[:, 3] + 1j * th[:, 4]
        y_ul = model.mu(th[:, 0], th[:, 1], th[:, 2], rho, CFG, Link.UL).ravel()
        s, c = psi[n_t], psi[n_t + 1] + 1j * psi[n_t + 2]
        ex = psi[n_t + 3:].reshape(-1, 3)
        d_tau = np.concatenate([th[:, 0] + s, ex[:, 0]])
        d_g = np.concatenate([c * rho, ex[:, 1] + 1j * ex[:, 2]])
        y_dl = model.mu(d_tau, np.zeros(d_tau.size), np.zeros(d_tau.size), d_g, CFG, Link.DL).ravel()
        return y_ul, y_dl

    scale = np.abs(psi0) * 1e-6
    scale[0::5][:n_ul] = 1e-13  # delays
    scale[1:n_t:5] = scale[2:n_t:5] = 1e-7
    scale[n_t] = 1e-13
    for e in range(len(extras)):
        scale[n_t + 3 + 3 * e] = 1e-13
    cols_ul, cols_dl = [], []
    for j, h in enumerate(scale):
        step = np.zeros_like(psi0)
        step[j] = h
        (au, ad), (bu, bd) = observe(psi0 + step), observe(psi0 - step)
        cols_ul.append((au - bu) / (2 * h))
        cols_dl.append((ad - bd) / (2 * h))
    w = math.sqrt(2.0 / SIGMA2)
    ju = w * np.concatenate([np.real(cols_ul), np.imag(cols_ul)], axis=1).T  # whitened, real
    jd = w * np.concatenate([np.real(cols_dl), np.imag(cols_dl)], axis=1).T
    m = np.zeros((4, psi0.size))
    j_tied = int(np.flatnonzero(tie.dl_of_ul == dl_index)[0]) if dl_index in tie.dl_of_ul else -1
    if j_tied >= 0:
        m[0, 5 * j_tied] = m[0, n_t] = 1.0
    else:
        m[0, n_t + 3 + 3 * extras.index(dl_index)] = 1.0
    m[1:, :3] = np.eye(3)
    if not two_step:
        fim = ju.T @ ju + jd.T @ jd
        return m @ np.linalg.inv(fim) @ m.T
    # two-step, linearised: theta_hat = P_U y_U (the UL alone: UL rows see theta only), then
    # phi_hat = P_D (y_D - J_Dt theta_hat); whitened noise has identity covariance.
    ju_t = ju[:, :n_t]
    a_t = np.linalg.solve(ju_t.T @ ju_t, ju_t.T)  # theta_hat = a_t y_U
    jd_t, jd_p = jd[:, :n_t], jd[:, n_t:]
    a_p = np.linalg.solve(jd_p.T @ jd_p, jd_p.T)  # phi_hat = a_p (y_D - jd_t theta_hat)
    lin = np.zeros((psi0.size, ju.shape[0] + jd.shape[0]))
    lin[:n_t, :ju.shape[0]] = a_t
    lin[n_t:, :ju.shape[0]] = -a_p @ jd_t @ a_t
    lin[n_t:, ju.shape[0]:] = a_p
    cov = lin @ lin.T
    return m @ cov @ m.T


@pytest.mark.parametrize("position,extras", [((1.6, -30.0, 1.5), 0), ((8.0, 12.0, 1.5), 1), ((1.6, 62.0, 1.5), 0)])
@pytest.mark.parametrize("two_step", [True, False])
def test_joint_covariance_equals_the_finite_difference_model(position: tuple[float, float, float], extras: int,
                                                             two_step: bool) -> None:
    dl, ul = _scene(position, extras)
    tie = find_tie(dl, ul, PERIOD, CFG.bandwidth_hz)
    assert tie is not None and tie.extras.size == extras
    dl_index = int(tie.dl_of_ul[0])
    got = N.joint_los_covariance(dl, dl_index, ul, 0, tie, CFG, SIGMA2, two_step=two_step)
    ref = _fd_covariance(dl, ul, dl_index, two_step=two_step)
    sd = np.sqrt(np.diag(ref))
    np.testing.assert_allclose(got / np.outer(sd, sd), ref / np.outer(sd, sd), rtol=0, atol=1e-5)


def test_two_step_is_no_better_than_the_joint_bound_and_the_range_pays_for_the_ul() -> None:
    """Cov_two_step - Cov_joint is PSD (the joint ML also refines the UL paths with the DL); with
    the bounce in the template, the two-step RTT range variance exceeds the joint bound's."""
    dl, ul = _scene((1.6, 62.0, 1.5))
    tie = find_tie(dl, ul, PERIOD, CFG.bandwidth_hz)
    assert tie is not None
    j0 = int(tie.dl_of_ul[0])
    two = N.joint_los_covariance(dl, j0, ul, 0, tie, CFG, SIGMA2, two_step=True)
    joint = N.joint_los_covariance(dl, j0, ul, 0, tie, CFG, SIGMA2, two_step=False)
    sd = np.sqrt(np.diag(two))
    assert np.linalg.eigvalsh((two - joint) / np.outer(sd, sd))[0] > -1e-9
    r = np.array([0.5, 0.5, 0.0, 0.0])
    assert r @ two @ r > 1.01 * (r @ joint @ r)


def test_single_path_joint_model_equals_the_per_link_bound() -> None:
    """One UL path and its tied DL path: the DL offset and factor are a free DL delay and gain, so
    both covariances are diag(J_DL^-1, J_UL^-1) of the per-link single-path information."""
    pos = np.array([1.6, -20.0, 1.5])
    _, ul = syn.path_sets(pos, CFG, clock_bias_s=1e-7)
    dl = tied_paths(ul, OFFSET_S, 0.9 - 0.2j, [], [], PERIOD)
    tie = find_tie(dl, ul, PERIOD, CFG.bandwidth_hz)
    assert tie is not None
    j_dl = model.single_path_information(0.0, 0.0, 0.0, complex(dl.gain[0]), CFG, Link.DL, SIGMA2)
    j_ul = model.single_path_information(float(ul.delay_s[0]), float(ul.azimuth_rad[0]), float(ul.elevation_rad[0]),
                                         complex(ul.gain[0]), CFG, Link.UL, SIGMA2)
    ref = np.zeros((4, 4))
    ref[0, 0] = 1.0 / j_dl[0, 0]
    ref[1:, 1:] = np.linalg.inv(j_ul)
    sd = np.sqrt(np.diag(ref))
    for two_step in (True, False):
        got = N.joint_los_covariance(dl, 0, ul, 0, tie, CFG, SIGMA2, two_step=two_step)
        np.testing.assert_allclose(got / np.outer(sd, sd), ref / np.outer(sd, sd), rtol=0, atol=1e-9)


def test_eeclb_joint_mode_takes_the_two_step_covariance_of_a_tied_dl() -> None:
    """R_k of eeclb mode joint with a tied DL = [D L Sigma_eta L^T D^T]_xy (L = d[r, az, el] /
    d eta, D = fix_jacobian); a DL that is not tied falls back to the completed resolution cell."""
    pos = np.array([1.6, -30.0, 1.5])
    dl, ul = _scene(tuple(pos))
    tie = find_tie(dl, ul, PERIOD, CFG.bandwidth_hz)
    assert tie is not None
    j0 = int(tie.dl_of_ul[0])
    res = E.eeclb_detail(dl, ul, j0, 0, pos, CFG, mode="joint")
    assert res.well_posed and not res.information_form and res.n_dl_in_cell == len(dl) == res.n_ul_in_cell
    cov = N.joint_los_covariance(dl, j0, ul, 0, tie, CFG, SIGMA2)
    c = 299792458.0
    lmat = np.array([[c / 2, c / 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    d = E.fix_jacobian(pos, CFG)
    ref = (d @ lmat @ cov @ lmat.T @ d.T)[:2, :2]
    np.testing.assert_allclose(res.covariance_m2, ref, rtol=1e-8)
    # the DL alone (no tie): the first round's completed cell
    plain = PathSet(Link.DL, dl.stamp_ns, dl.delay_s[:1] + 1e-12, np.zeros(1), np.zeros(1), dl.gain[:1])
    res_plain = E.eeclb_detail(plain, ul, 0, 0, pos, CFG, mode="joint")
    assert res_plain.n_ul_in_cell < len(ul)


def test_joint_cell_mode_ignores_the_tie() -> None:
    """eeclb mode joint-cell with a tied DL = mode joint on the same paths with the tie broken (one
    DL delay moved by 1e-6 of a delay cell, 1e3 x find_tie's tolerance, so that the completed cell is
    the same to first order): the completed resolution cell, not the two-step covariance."""
    pos = np.array([1.6, -30.0, 1.5])
    dl, ul = _scene(tuple(pos))
    tie = find_tie(dl, ul, PERIOD, CFG.bandwidth_hz)
    assert tie is not None
    j0 = int(tie.dl_of_ul[0])
    delay = np.array(dl.delay_s)
    other = (j0 + 1) % len(dl)
    delay[other] += 1e-6 / CFG.bandwidth_hz
    untied = PathSet(Link.DL, dl.stamp_ns, delay, dl.azimuth_rad, dl.elevation_rad, dl.gain)
    assert find_tie(untied, ul, PERIOD, CFG.bandwidth_hz) is None
    cell = E.eeclb_detail(dl, ul, j0, 0, pos, CFG, mode="joint-cell")
    ref = E.eeclb_detail(untied, ul, j0, 0, pos, CFG, mode="joint")
    assert cell.well_posed and ref.well_posed
    scale = np.sqrt(np.outer(np.diag(ref.covariance_m2), np.diag(ref.covariance_m2)))
    np.testing.assert_allclose(cell.covariance_m2 / scale, ref.covariance_m2 / scale, rtol=0, atol=1e-4)
    two_step = E.eeclb_detail(dl, ul, j0, 0, pos, CFG, mode="joint")
    assert not np.allclose(two_step.covariance_m2, cell.covariance_m2, rtol=1e-2, atol=0)
