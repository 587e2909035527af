# v2x-sweep config/sweeps/rsu_yaw.yaml: the RSU yaw from -90 deg (the default: boresight along
# the lane's normal, the array's axis along the lane) to 0 deg (boresight along the lane), in
# 15 deg steps, with the default scene, estimator and tracker (docs/sweeps.md, worked example).
name: rsu_yaw
params: ../intersection.yaml      # the graph's settings (estimator_ul, tracker sections)
runs: 100
seed: 1
grid:
  scene.rsu.rpy_deg[2]: [-90.0, -75.0, -60.0, -45.0, -30.0, -15.0, 0.0]
