"""A fixed reference workload, to put the benchmarks' times in context (imported by the other
benchmarks; also runnable alone: ``python bench/machine_speed.py``).

This machine is a virtual machine whose speed varies by a factor of 2-3 over a day (other
guests on the host): the same estimator benchmark measured 2.1 ms and 4.8 ms median CPU time
per UL call an hour apart. Every benchmark therefore records, next to its own numbers, the
time of this workload measured at its start and end: the ML polish of the estimator, one
Levenberg-Marquardt iteration of a 4-path UL model (many small numpy operations, the
profile of the whole chain). Compare benchmark numbers across runs only together with it
(on an unloaded moment of this machine it takes about 0.18 ms).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time

import numpy as np


def reference_ms(repeats: int = 5, number: int = 300) -> float:
    """Thread CPU time [ms] of one polish iteration (best of ``repeats`` blocks of ``number``)."""
    from v2x_estimator.core import separable as sp
    from v2x_msgs_py.types import Link, SystemConfig

    geom = sp.Geometry.from_config(SystemConfig(), Link.UL)
    rng = np.random.default_rng(0)
    theta = np.stack([rng.uniform(1e-7, 3e-7, 4), rng.uniform(-1, 1, 4), rng.uniform(-0.5, 0.5, 4)], axis=1)
    ymat = rng.normal(size=(8, 288)) + 1j * rng.normal(size=(8, 288))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(number):
            sp.polish(ymat, theta, geom, 1.0, max_iterations=1, tolerance=1e-3)
        best = min(best, (time.thread_time() - t0) / number)
    return 1e3 * best


if __name__ == "__main__":
    print(f"reference workload (one ML polish iteration, 4 UL paths): {reference_ms():.3f} ms CPU")
