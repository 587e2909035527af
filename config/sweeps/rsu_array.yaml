# v2x-sweep config/sweeps/rsu_array.yaml: the RSU array from 2 x 4 (the default) to 4 x 8 elements
# (n_z x n_x, lambda/2 spacing), every combination, default scene otherwise (docs/sweeps.md).
name: rsu_array
params: ../intersection.yaml
runs: 100
seed: 1
grid:
  scene.rsu.array.n_z: [2, 4]
  scene.rsu.array.n_x: [4, 8]
