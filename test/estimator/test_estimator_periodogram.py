"""Helpers of the GLRT proposals: the small zero-padded DFT and the vectorised cell distances."""

from __future__ import annotations

import numpy as np
import pytest
from v2x_estimator.core import periodogram
from v2x_estimator.core import separable as sp
from v2x_estimator.core.glrt import cell_distance, cell_distances
from v2x_msgs_py.types import Link, SystemConfig

CFG = SystemConfig()


@pytest.mark.parametrize(("n_out", "n_in"), [(16, 2), (32, 4), (7, 3)])
def test_dft_matrix_is_the_zero_padded_fft(n_out: int, n_in: int) -> None:
    x = np.random.default_rng(n_out).standard_normal((n_in, 3)) + 1j
    f = periodogram._dft_matrix(n_out, n_in)
    assert np.max(np.abs(f @ x - np.fft.fft(x, n=n_out, axis=0))) <= 1e-12 * np.max(np.abs(x)) * n_in


@pytest.mark.parametrize("link", list(Link))
def test_cell_distances_is_cell_distance_of_every_pair(link: Link) -> None:
    geom = sp.Geometry.from_config(CFG, link)
    rng = np.random.default_rng(3)
    a = np.stack([rng.uniform(0, 3e-7, 4), rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4)], axis=1)[:, : geom.n_theta]
    b = np.stack([rng.uniform(0, 3e-7, 5), rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 5)], axis=1)[:, : geom.n_theta]
    d = cell_distances(a, b, geom)
    ref = np.array([[cell_distance(x, y, geom) for y in b] for x in a])
    assert np.max(np.abs(d - ref)) <= 1e-12 * np.max(ref)
