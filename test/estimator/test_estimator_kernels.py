"""The compiled kernels (core.kernels) equal their numpy oracles (core.separable, core.glrt).

Tolerance 1e-10, relative to the scale of each quantity: the kernels do the same arithmetic
in another order (loops instead of BLAS, fused real/imaginary sums), so they differ by
rounding, about 1e-16 times the condition number of the small solves involved (the gain
normal matrix and the reduced normal matrix). The test models have well separated paths
(delays 0.5-1.5 resolution cells apart), where those condition numbers are below about 1e3,
so 1e-10 leaves a margin of 1e3 or more and still catches any real difference (a wrong
index or sign changes these numbers at order 1). The polish is compared iterate for
iterate: same number of iterations, same final parameters; its decisions (accept a step or
not) only differ on exact ties of the cost, which these random problems do not produce.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
from v2x_estimator.core import glrt, kernels
from v2x_estimator.core import separable as sp
from v2x_msgs_py.types import Link, SystemConfig

CFG = SystemConfig()
TOL = 1e-10

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba not importable or NUMBA_DISABLE_JIT set")


def _problem(link: Link, p: int, seed: int) -> tuple[sp.Geometry, np.ndarray, np.ndarray, np.ndarray]:
    """Well-separated paths, their noisy observation at SNR ~ 20 dB per entry, and a start
    perturbed by a few tenths of a cell."""
    geom = sp.Geometry.from_config(CFG, link)
    rng = np.random.default_rng(seed)
    cell = 1.0 / CFG.bandwidth_hz
    tau = 50e-9 + np.cumsum(rng.uniform(0.5, 1.5, p)) * cell
    if link is Link.UL:
        theta = np.stack([tau, rng.uniform(-0.9, 0.9, p), rng.uniform(-0.6, 0.3, p)], axis=1)
    else:
        theta = tau[:, None]
    gains = (rng.uniform(0.5, 1.0, p) * np.exp(2j * np.pi * rng.uniform(size=p))).astype(np.complex128)
    mu = sp.synthesize(theta, gains, geom)
    ymat = mu + 0.1 * (rng.standard_normal(mu.shape) + 1j * rng.standard_normal(mu.shape)) / math.sqrt(2)
    start = theta.copy()
    start[:, 0] += rng.uniform(-0.2, 0.2, p) * cell
    if link is Link.UL:
        start[:, 1:] += rng.uniform(-0.05, 0.05, (p, 2))
    return geom, ymat, theta, start


CASES = [(link, p, seed) for link in Link for p in (1, 2, 4, 6) for seed in (1, 2)]


@pytest.mark.parametrize(("link", "p", "seed"), CASES)
def test_evaluate_equals_the_numpy_oracle(link: Link, p: int, seed: int) -> None:
    geom, ymat, _, start = _problem(link, p, seed)
    fast = sp.evaluate(ymat, start, geom, 0.01)
    ref = sp.evaluate_numpy(ymat, start, geom, 0.01)
    assert abs(fast.cost - ref.cost) <= TOL * ref.cost
    assert np.max(np.abs(fast.gains - ref.gains)) <= TOL * np.max(np.abs(ref.gains))
    assert np.max(np.abs(fast.residual - ref.residual)) <= TOL * np.max(np.abs(ymat))
    assert np.max(np.abs(fast.d0 - ref.d0)) <= TOL and np.max(np.abs(fast.s0 - ref.s0)) <= TOL


@pytest.mark.parametrize(("link", "p", "seed"), CASES)
def test_normal_equations_equal_the_numpy_oracle(link: Link, p: int, seed: int) -> None:
    geom, ymat, _, start = _problem(link, p, seed)
    ev = sp.evaluate_numpy(ymat, start, geom, 0.01)
    schur_ref, grad_ref = sp.normal_equations(ev, geom)
    geo = sp.kernel_geometry(geom)
    yr, yi = np.ascontiguousarray(ymat.real), np.ascontiguousarray(ymat.imag)
    y_norm2 = float(np.vdot(ymat, ymat).real)
    gains, _, s0, dr, di, yd, gd = kernels._eval_proj(yr, yi, y_norm2, np.ascontiguousarray(start), *geo)
    schur, grad = kernels._normal_equations_proj(start, gains, yr, yi, s0, dr, di, yd, gd, *geo)
    assert np.max(np.abs(schur - schur_ref)) <= TOL * np.max(np.abs(schur_ref))
    assert np.max(np.abs(grad - grad_ref)) <= TOL * np.max(np.abs(grad_ref))


@pytest.mark.parametrize(("link", "p", "seed"), CASES)
def test_polish_equals_the_numpy_oracle_iterate_for_iterate(link: Link, p: int, seed: int) -> None:
    geom, ymat, _, start = _problem(link, p, seed)
    for kwargs in ({}, {"abort_above": 0.0}, {"stall_tolerance": 0.5}):
        fast = sp.polish(ymat, start, geom, 0.01, max_iterations=30, tolerance=1e-3, **kwargs)
        ref = sp.polish_numpy(ymat, start, geom, 0.01, max_iterations=30, tolerance=1e-3, **kwargs)
        assert fast.n_iterations == ref.n_iterations and fast.converged == ref.converged, kwargs
        scale = np.array([1.0 / CFG.bandwidth_hz, 1.0, 1.0])[: geom.n_theta]
        assert np.max(np.abs(fast.theta - ref.theta) / scale) <= TOL, kwargs
        assert abs(fast.cost - ref.cost) <= TOL * ref.cost, kwargs
        assert np.max(np.abs(fast.gains - ref.gains)) <= TOL * np.max(np.abs(ref.gains)), kwargs


@pytest.mark.parametrize(("link", "p", "seed"), CASES)
def test_removal_rises_equal_the_numpy_oracle(link: Link, p: int, seed: int) -> None:
    geom, ymat, _, start = _problem(link, p, seed)
    fit = sp.polish_numpy(ymat, start, geom, 0.01, max_iterations=30, tolerance=1e-3)
    fast = glrt.removal_rises(fit, geom, 0.01)
    ref = glrt.removal_rises_numpy(fit, geom, 0.01)
    assert np.max(np.abs(fast - ref)) <= TOL * np.max(np.abs(ref))


def test_disabled_jit_dispatches_to_numpy() -> None:
    """With NUMBA_DISABLE_JIT=1 the kernels are not used at all (numba would run them as
    interpreted Python, far slower than numpy): AVAILABLE is False and evaluate / polish run
    the numpy code."""
    code = (
        "from v2x_estimator.core import kernels, separable as sp; "
        "assert not kernels.AVAILABLE; "
        "assert sp.polish.__module__ == 'v2x_estimator.core.separable'; print('ok')"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


@pytest.mark.parametrize("link", list(Link))
def test_normalise_equals_the_numpy_oracle(link: Link) -> None:
    """Delays wrapped modulo 1/df and cosines modulo 2, far outside the canonical ranges."""
    geom = sp.Geometry.from_config(CFG, link)
    rng = np.random.default_rng(7)
    theta = np.stack(
        [rng.uniform(-3, 3, 50) / CFG.subcarrier_spacing_hz, rng.uniform(-5, 5, 50), rng.uniform(-5, 5, 50)], axis=1
    )[:, : geom.n_theta]
    fast, ref = sp.normalise_theta(theta, geom), sp.normalise_theta_numpy(theta, geom)
    scale = np.array([1.0 / CFG.subcarrier_spacing_hz, 1.0, 1.0])[: geom.n_theta]
    assert np.max(np.abs(fast - ref) / scale) <= TOL
