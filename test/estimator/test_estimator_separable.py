"""The structured (Kronecker) model of v2x_estimator.core.separable against the shared model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import scenarios
from v2x_estimator.core import separable as sp
from v2x_msgs_py.core import model
from v2x_msgs_py.types import Link, SystemConfig

CFG = SystemConfig()
SIGMA2 = CFG.noise_variance_w


def _paths(link: Link) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    s = scenarios.scene(CFG, 30.0, ("los", "ground", "wall"))
    ps = s.ul if link is Link.UL else s.dl
    return ps.delay_s.copy(), ps.azimuth_rad.copy(), ps.elevation_rad.copy(), ps.gain.copy()


def _theta(link: Link, tau: np.ndarray, az: np.ndarray, el: np.ndarray) -> np.ndarray:
    return np.stack([tau, az, el], axis=1) if link is Link.UL else tau[:, None]


@pytest.mark.parametrize("link", list(Link))
def test_structured_model_equals_the_shared_one(link: Link) -> None:
    tau, az, el, g = _paths(link)
    geom = sp.Geometry.from_config(CFG, link)
    ref = model.mu(tau, az, el, g, CFG, link)
    got = sp.synthesize(sp.from_azel(tau, az, el, geom), g, geom).reshape(ref.shape)
    assert np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref))


@pytest.mark.parametrize("link", list(Link))
def test_shared_fisher_information_equals_finite_differences(link: Link) -> None:
    """The estimator's bound (bench/estimator.py) is the shared model's Fisher information:
    checked here against central differences of the shared mu, column by column, on the
    estimator's three-path scene, relative to sqrt(Xi_ii Xi_jj)."""
    tau, az, el, g = _paths(link)
    fim_ref = model.fisher_information(tau, az, el, g, CFG, link, SIGMA2)
    # Independent reference: central differences of the shared mu, column by column.
    n = 5 if link is Link.UL else 3
    cols = []
    for i in range(tau.shape[0]):
        for c in range(n):
            name = (model.PARAMS_UL if link is Link.UL else model.PARAMS_DL)[c]
            h = {"delay_s": 1e-12, "azimuth_rad": 1e-6, "elevation_rad": 1e-6}.get(name, 1e-6 * abs(g[i]))
            args_p = [tau.copy(), az.copy(), el.copy(), g.copy()]
            args_m = [tau.copy(), az.copy(), el.copy(), g.copy()]
            k = {"delay_s": 0, "azimuth_rad": 1, "elevation_rad": 2}.get(name, 3)
            step: complex = h if name != "gain_im" else 1j * h
            args_p[k][i] += step  # type: ignore[call-overload]
            args_m[k][i] -= step  # type: ignore[call-overload]
            diff = (model.mu(*args_p, CFG, link) - model.mu(*args_m, CFG, link)).reshape(-1) / (2 * h)
            cols.append(diff)
    j_fd = np.stack(cols, axis=1)
    fim_fd = (2.0 / SIGMA2) * np.real(j_fd.conj().T @ j_fd)
    scale = np.sqrt(np.outer(np.diag(fim_ref), np.diag(fim_ref)))
    assert np.max(np.abs(fim_fd - fim_ref) / scale) < 1e-5  # measured 3e-9: step truncation


@pytest.mark.parametrize("link", list(Link))
def test_reduced_normal_matrix_is_the_schur_complement_of_the_fim(link: Link) -> None:
    """2 S / sigma^2 of the VarPro step equals the FIM of (delay, direction cosines) with the
    gains as nuisance: T^T (2 S / sigma^2) T is the Schur complement of the shared FIM in
    (delay, az, el), T = d(tau, u_x, u_z) / d(tau, az, el) per path."""
    tau, az, el, g = _paths(link)
    geom = sp.Geometry.from_config(CFG, link)
    th = sp.from_azel(tau, az, el, geom)
    ymat = sp.synthesize(th, g, geom)
    ev = sp.evaluate(ymat, th, geom, SIGMA2)
    schur, _ = sp.normal_equations(ev, geom)
    fim = model.fisher_information(tau, az, el, g, CFG, link, SIGMA2)
    n = 5 if link is Link.UL else 3
    nt = n - 2
    idx_t = np.array([i * n + c for i in range(tau.shape[0]) for c in range(nt)])
    idx_g = np.array([i * n + c for i in range(tau.shape[0]) for c in range(nt, n)])
    ref = fim[np.ix_(idx_t, idx_t)] - fim[np.ix_(idx_t, idx_g)] @ np.linalg.solve(
        fim[np.ix_(idx_g, idx_g)], fim[np.ix_(idx_g, idx_t)]
    )
    blocks = []
    for i in range(tau.shape[0]):
        if link is Link.UL:
            ce, se, ca, sa = np.cos(el[i]), np.sin(el[i]), np.cos(az[i]), np.sin(az[i])
            blocks.append(np.array([[1.0, 0.0, 0.0], [0.0, ce * ca, -se * sa], [0.0, 0.0, ce]]))
        else:
            blocks.append(np.eye(1))
    t = np.zeros((nt * len(blocks), nt * len(blocks)))
    for i, b in enumerate(blocks):
        t[i * nt : (i + 1) * nt, i * nt : (i + 1) * nt] = b
    got = t.T @ (2.0 * schur / SIGMA2) @ t
    scale = np.sqrt(np.outer(np.diag(ref), np.diag(ref)))
    assert np.max(np.abs(got - ref) / scale) < 1e-8
    # Noise-free data at the true parameters: gains exact, cost zero.
    assert np.max(np.abs(ev.gains - g)) <= 1e-9 * np.max(np.abs(g))
    assert ev.cost < 1e-12


def test_gradient_matches_finite_differences_of_the_projected_cost() -> None:
    rng = np.random.default_rng(3)
    link = Link.UL
    tau, az, el, _ = _paths(link)
    geom = sp.Geometry.from_config(CFG, link)
    th = sp.from_azel(tau, az, el, geom)
    data = scenarios.observe(CFG, scenarios.scene(CFG, 30.0, ("los", "ground", "wall")).ul, rng).data
    ymat = data.reshape(geom.n_spatial, -1)
    th = th + np.array([[3e-11, 2e-3, -1e-3]] * th.shape[0])
    ev = sp.evaluate(ymat, th, geom, SIGMA2)
    _, grad = sp.normal_equations(ev, geom)
    steps = np.array([1e-13, 1e-7, 1e-7])
    for j in range(th.size):
        e = np.zeros(th.size)
        e[j] = steps[j % 3]
        cp = sp.evaluate(ymat, th + e.reshape(th.shape), geom, SIGMA2).cost
        cm = sp.evaluate(ymat, th - e.reshape(th.shape), geom, SIGMA2).cost
        # d cost / d theta = -2 Re{J^H r} / sigma^2 at the LS gains (variable projection).
        fd = (cp - cm) / (2 * steps[j % 3])
        assert fd == pytest.approx(-2.0 * grad[j] / SIGMA2, rel=1e-4, abs=1e-3)


def test_normalise_theta_keeps_the_model_and_angles_round_trip() -> None:
    geom = sp.Geometry.from_config(CFG, Link.UL)
    th = np.array([[1e-7 + 3 / CFG.subcarrier_spacing_hz, 0.9 + 2.0, -0.3], [2e-7, -0.2, 0.25 - 4.0]])
    g = np.array([1.0 + 0.5j, -0.3j])
    norm = sp.normalise_theta(th, geom)
    assert np.all(np.abs(norm[:, 1:]) <= 1.0)
    assert np.all(np.abs(norm[:, 0]) <= 0.5 / CFG.subcarrier_spacing_hz)
    assert np.max(np.abs(sp.synthesize(th, g, geom) - sp.synthesize(norm, g, geom))) < 1e-9
    tau, az, el = np.array([1e-7, 2e-7]), np.array([1.5, -0.4]), np.array([-0.3, 0.7])
    back = sp.to_azel(sp.from_azel(tau, az, el, geom), geom)
    assert np.allclose(back[1], az, atol=1e-12) and np.allclose(back[2], el, atol=1e-12)
    # Outside the visible region (noise near endfire) the azimuth saturates at +-90 deg.
    assert sp.to_azel(np.array([[0.0, 0.99, -0.3]]), geom)[1][0] == pytest.approx(math.pi / 2)


def test_stall_rule_stays_within_a_fraction_of_a_crb_sd_of_the_converged_ml() -> None:
    """The optional stall rule (``lm_stall_tolerance`` = 0.2 sigma^2: stop when three accepted
    steps together lower the cost by less than that) on top of the default ``lm_tolerance``. At
    the endfire lane end (70 m, LoS + ground bounce in one resolution cell, the slowest case)
    the LoS delay and angles must stay within 0.5 CRB sd of the fully converged ML fit in every
    draw and within 0.15 sd rms (an MSE inflation below 2.3 %), in no more iterations.
    Noise-free data are still fitted to rounding (both rules scale with cost / N below the noise
    floor)."""
    from v2x_estimator.core.estimator import EstimatorParams

    defaults = EstimatorParams()
    link = Link.UL
    geom = sp.Geometry.from_config(CFG, link)
    truth = scenarios.scene(CFG, 70.0, ("los", "ground")).ul
    th = sp.from_azel(truth.delay_s, truth.azimuth_rad, truth.elevation_rad, geom)
    crb = model.crb(truth.delay_s, truth.azimuth_rad, truth.elevation_rad, truth.gain, CFG, link, SIGMA2)
    crb_sd = np.sqrt(np.diag(crb))[:3]
    start = th + np.array([[2e-10, 3e-3, -2e-3], [-2e-10, -3e-3, 2e-3]])
    assert defaults.lm_stall_tolerance == 0.0  # off by default (docs/estimator.md)
    rules = {"tolerance": defaults.lm_tolerance, "stall_tolerance": 0.2}
    rng = np.random.default_rng(5)
    diffs = []
    for _ in range(20):
        ymat = scenarios.observe(CFG, truth, rng).data.reshape(geom.n_spatial, -1)
        full = sp.polish(ymat, start, geom, SIGMA2, max_iterations=500, tolerance=1e-6)
        fast = sp.polish(ymat, start, geom, SIGMA2, max_iterations=500, **rules)
        assert fast.n_iterations <= full.n_iterations
        assert fast.cost >= full.cost - 1e-6
        a, b = np.array(sp.to_azel(full.theta, geom)), np.array(sp.to_azel(fast.theta, geom))
        diffs.append(np.abs(a[:, np.argmin(a[0])] - b[:, np.argmin(b[0])]) / crb_sd)
    d = np.array(diffs)
    assert d.max() < 0.5
    assert np.sqrt(np.mean(d**2, axis=0)).max() < 0.15
    clean = sp.synthesize(th, truth.gain, geom)
    exact = sp.polish(clean, start, geom, SIGMA2, max_iterations=500, **rules)
    assert np.max(np.abs(exact.theta - th) / np.array([1e-9, 1e-3, 1e-3])) < 1e-6
