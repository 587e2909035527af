# One tall, thin wall beside the RSU: the test scene of the bound map (docs/sweeps.md, "Bound
# maps"). The wall (x 29.5..30.5 m, y 0..20 m, 20 m tall, above the RSU) shadows a wedge
# behind it; everything else sees the RSU. Read by v2x_channel_sim.core.scene.load_scene.
name: one_wall
source: "docs/sweeps.md: bound-map test scene; materials ITU-R P.2040-2 Table 3"
ground:
  z_m: 0.0
  material: concrete
buildings:
  - {centre_m: [30.0, 10.0, 10.0], size_m: [1.0, 20.0, 20.0], material: brick}
rsu:
  position_m: [0.0, 0.0, 10.0]
  rpy_deg: [0.0, 0.0, -90.0]    # boresight (local +y) along +x, as in the intersection
  array: {n_z: 2, n_x: 4}
  pattern: tr38901
cru:
  pattern: iso
trajectory:
  kind: lane_pass
  x_m: 1.6
  height_m: 1.5
  y_start_m: -28.0
  y_end_m: 28.0
  speed_mps: 14.0
