"""Properties of every traced path at random receivers in the streets (hypothesis):
Snell's law of reflection at each interaction point, points on their faces, lengths and powers
bounded by the LoS / free-space values, delays = L / c, unit directions."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from v2x_channel_sim.core.raytrace import scene_faces, trace
from v2x_channel_sim.core.scene import default_scene

SCENE = default_scene()
FACES = scene_faces(SCENE)
TX = SCENE.rsu_position
LAM = 299_792_458.0 / 5.9e9

# the cross-shaped street |x| < 20 or |y| < 20, below and above the roofs
street = st.one_of(
    st.tuples(st.floats(-19.5, 19.5), st.floats(-75.0, 75.0), st.floats(0.5, 40.0)),
    st.tuples(st.floats(-75.0, 75.0), st.floats(-19.5, 19.5), st.floats(0.5, 40.0)),
)


@settings(max_examples=60, deadline=None)
@given(street)
def test_every_path_is_specular_and_bounded(rx_t: tuple[float, float, float]) -> None:
    rx = np.array(rx_t)
    paths = trace(SCENE, TX, rx)
    d_los = float(np.linalg.norm(rx - TX))
    for p in paths:
        pts = np.vstack([TX, p.points, rx])
        seg = np.diff(pts, axis=0)
        assert math.isclose(p.length_m, float(np.linalg.norm(seg, axis=1).sum()), rel_tol=1e-12)
        assert p.length_m >= d_los - 1e-9
        assert abs(p.gain) <= LAM / (4 * math.pi * p.length_m) * (1 + 1e-12)  # |Gamma| <= 1 per bounce
        assert math.isclose(p.delay_s, p.length_m / 299_792_458.0, rel_tol=1e-15)
        assert math.isclose(float(np.linalg.norm(p.departure_dir)), 1.0, rel_tol=1e-12)
        assert math.isclose(float(np.linalg.norm(p.arrival_dir)), 1.0, rel_tol=1e-12)
        for j, f in enumerate(p.faces):
            n = FACES.normal[f]
            q = p.points[j]
            assert abs(q @ n - FACES.offset[f]) < 1e-9  # on the face's plane
            k_in = seg[j] / np.linalg.norm(seg[j])
            k_out = seg[j + 1] / np.linalg.norm(seg[j + 1])
            np.testing.assert_allclose(k_out, k_in - 2 * (k_in @ n) * n, atol=1e-9)  # mirror law
    types = [p.type for p in paths]
    assert len(types) == len(set(zip(types, [round(p.length_m, 6) for p in paths], strict=True)))
