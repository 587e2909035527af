"""v2x_bringup.evaluation.core.bounds: the bound's paths are the tracer's and the simulator's."""

from __future__ import annotations

import numpy as np


def test_bound_paths_reproduce_the_ray_tracer_and_the_simulator() -> None:
    """The image maps built from the tracer's faces give its path lengths and RSU directions
    (1e-12 m, 1e-14), and the gains equal the simulator's true path gains bit for bit; the
    per-position information of the lane is that of v2x_tracker.core.pcrb (one code path)."""
    from v2x_bringup.evaluation.core.bounds import bound_paths, position_bound_information
    from v2x_channel_sim.core.scene import default_scene
    from v2x_channel_sim.core.simulate import RunSimulator, trace_trajectory
    from v2x_tracker.core.pcrb import path_parameters, position_information

    scene = default_scene()
    traced = trace_trajectory(scene)
    sim = RunSimulator(scene, seed=1, traced=traced)
    for k in (0, 14, 50, 95):
        paths = traced[k]
        geometry, rho = bound_paths(scene, paths)
        x = scene.build_trajectory().position_m(k)
        length, u, _, _ = path_parameters(x, geometry, scene.system)
        np.testing.assert_allclose(length, [p.length_m for p in paths], rtol=0, atol=1e-12)
        np.testing.assert_allclose(u, np.array([p.departure_dir for p in paths]) @ scene.rotation, atol=1e-14)
        _, ul = sim.true_paths(k)
        np.testing.assert_array_equal(rho, ul.gain)
        for variant in ("los", "scene", "free"):
            np.testing.assert_array_equal(position_bound_information(scene, x, variant=variant, ray_paths=paths),
                                          position_information(x, geometry, rho, rho, scene.system, variant=variant))
