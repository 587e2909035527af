# The worked example of docs/sweeps.md: the RSU yaw from -90 deg (the default: boresight
# across the lane, the array's axis along it) to 0 deg (boresight along the lane) in 15 deg
# steps with the 2 x 4 array, and the array from 2 x 4 to 4 x 8 at the yaw -90 deg; the rest
# as the graph runs it (config/intersection.yaml). The cell 2 x 4 at -90 deg appears twice and
# runs once (same settings, same cache key).
#   v2x-sweep config/sweeps/worked_example.yaml --runs 100 --out sweep/worked_example
name: worked_example
params: ../intersection.yaml
runs: 100
seed: 1
cells:
  - scene.rsu.rpy_deg[2]: -90.0
  - scene.rsu.rpy_deg[2]: -75.0
  - scene.rsu.rpy_deg[2]: -60.0
  - scene.rsu.rpy_deg[2]: -45.0
  - scene.rsu.rpy_deg[2]: -30.0
  - scene.rsu.rpy_deg[2]: -15.0
  - scene.rsu.rpy_deg[2]: 0.0
  - {scene.rsu.array.n_z: 2, scene.rsu.array.n_x: 4}
  - {scene.rsu.array.n_z: 2, scene.rsu.array.n_x: 8}
  - {scene.rsu.array.n_z: 4, scene.rsu.array.n_x: 4}
  - {scene.rsu.array.n_z: 4, scene.rsu.array.n_x: 8}
# (A key with [i] needs the block form `- scene.rsu.rpy_deg[2]: -90.0` or quotes inside
# {...}: YAML's flow mappings read a bare [ as the start of a list.)
