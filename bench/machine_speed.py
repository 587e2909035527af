"""A fixed reference workload, to put the benchmarks' times in context (imported by the other
benchmarks; also runnable alone: ``python bench/machine_speed.py``).

This machine is a virtual machine whose speed varies by a factor of 2-3 over a day (other
guests on the host): the same estimator benchmark measured 2.1 ms and 4.8 ms median CPU time
per UL call an hour apart. Every benchmark therefore records, next to its own numbers, the
time of this workload measured at its start and end. Compare benchmark numbers across runs
only together with it.

The workload is FROZEN: standalone numpy code that imports nothing of the project, so that it
does not get faster when the project does (until issue 11 it timed the project's own
``separable.polish``, whose speed-ups then hid in the ratios). It is one Levenberg-Marquardt
iteration of a 4-path uplink model of the estimator as it was written before the speed work
(2 x 4 array x 288 subcarriers; Kronecker-structured atoms, least-squares gains, the
variable-projection normal equations from 12 x 12 spatial and 8 x 8 delay Gram matrices, one
damped step and the evaluation of its candidate): many small numpy operations, the profile of
the whole chain. Do not edit it: a change makes every recorded ratio incomparable. On an
unloaded moment of this machine it takes about 0.2 ms.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import math
import time

import numpy as np

_N_Z, _N_X, _S = 2, 4, 288
_DF_HZ = 60e3
_KD = math.pi  # lambda / 2 spacing on both axes


def _atoms(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spatial atoms s [P, N_z N_x] and delay atoms d [P, S] of theta = (tau, u_x, u_z)."""
    zz, xx = np.meshgrid(np.arange(_N_Z, dtype=np.float64), np.arange(_N_X, dtype=np.float64), indexing="ij")
    phase = (_KD * theta[:, 2])[:, None] * zz.reshape(-1) + (_KD * theta[:, 1])[:, None] * xx.reshape(-1)
    s0 = np.exp(1j * phase)
    d0 = np.exp(-2j * math.pi * _DF_HZ * theta[:, 0][:, None] * np.arange(_S, dtype=np.float64))
    return s0, d0


def _evaluate(ymat: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    s0, d0 = _atoms(theta)
    p = theta.shape[0]
    gram = (s0.conj() @ s0.T) * (d0.conj() @ d0.T)
    gram.flat[:: p + 1] += 1e-15 * float(gram.diagonal().real.sum()) / p
    rhs = ((s0.conj() @ ymat) * d0.conj()).sum(axis=1)
    gains = np.linalg.solve(gram, rhs)
    resid = ymat - (s0.T * gains) @ d0
    return s0, d0, gains, resid, float(np.vdot(resid, resid).real)


def _iteration(ymat: np.ndarray, theta: np.ndarray, lam: float) -> float:
    """One LM iteration (normal equations, one damped step, the candidate's cost)."""
    p = theta.shape[0]
    s0, d0, gains, resid, _ = _evaluate(ymat, theta)
    w_tau = -2j * math.pi * _DF_HZ * np.arange(_S, dtype=np.float64)
    zz, xx = np.meshgrid(np.arange(_N_Z, dtype=np.float64), np.arange(_N_X, dtype=np.float64), indexing="ij")
    sv = np.concatenate([s0, s0 * (1j * _KD * xx.reshape(-1)), s0 * (1j * _KD * zz.reshape(-1))], axis=0)
    dv = np.concatenate([d0, d0 * w_tau], axis=0)
    gs = sv.conj() @ sv.T
    gd = dv.conj() @ dv.T
    paths = np.arange(p)
    path_t = np.repeat(paths, 3)
    si = np.stack([paths, p + paths, 2 * p + paths], axis=1).reshape(-1)
    di = np.stack([p + paths, paths, paths], axis=1).reshape(-1)
    w = gains[path_t]
    g_tt = (w.conj()[:, None] * w[None, :]) * gs[np.ix_(si, si)] * gd[np.ix_(di, di)]
    g_ta = w.conj()[:, None] * gs[np.ix_(si, paths)] * gd[np.ix_(di, paths)]
    g_aa = gs[:p, :p] * gd[:p, :p]
    tmat = sv.conj() @ (resid @ dv.conj().T)
    grad = np.real(w.conj() * tmat[si, di])
    schur = np.real(g_tt - g_ta @ np.linalg.solve(g_aa, g_ta.conj().T))
    schur = 0.5 * (schur + schur.T)
    scale = np.sqrt(np.maximum(np.diag(schur), 1e-300))
    sn = schur / np.outer(scale, scale)
    z = np.linalg.solve(sn + lam * np.eye(sn.shape[0]), grad / scale)
    return _evaluate(ymat, theta + (z / scale).reshape(theta.shape))[4]


def reference_ms(repeats: int = 5, number: int = 300) -> float:
    """Thread CPU time [ms] of one frozen LM iteration (best of ``repeats`` blocks of ``number``)."""
    rng = np.random.default_rng(0)
    theta = np.stack([rng.uniform(1e-7, 3e-7, 4), rng.uniform(-1, 1, 4), rng.uniform(-0.5, 0.5, 4)], axis=1)
    ymat = rng.normal(size=(_N_Z * _N_X, _S)) + 1j * rng.normal(size=(_N_Z * _N_X, _S))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(number):
            _iteration(ymat, theta, 1e-5)
        best = min(best, (time.thread_time() - t0) / number)
    return 1e3 * best


if __name__ == "__main__":
    print(f"reference workload (one frozen LM iteration, 4 UL paths, numpy only): {reference_ms():.3f} ms CPU")
