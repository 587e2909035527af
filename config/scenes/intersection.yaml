# The paper's urban intersection (docs/conventions.md, "Frames and geometry"). Read by v2x_channel_sim.core.scene.load_scene;
# v2x_channel_sim.core.scene.default_scene() builds the same scene in code (a test checks equality).
name: intersection
source: 'docs/conventions.md, "Frames and geometry"; materials ITU-R P.2040-2 Table 3'
radio:                        # docs/conventions.md, "Propagation and signals"
  carrier_hz: 5.9e+9          # [Hz]
  subcarrier_spacing_hz: 60.0e+3
  n_subcarriers: 288
  n_symbols: 12
  tx_power_dbm: 10.0          # total over the S subcarriers
  noise_psd_dbm_hz: -174.0
  noise_figure_db: 8.0
ground:
  z_m: 0.0
  material: concrete
buildings:                    # footprints x, y in [20, 70] or [-70, -20], 30 m tall
  - {centre_m: [45.0, 45.0, 15.0], size_m: [50.0, 50.0, 30.0], material: brick}
  - {centre_m: [-45.0, 45.0, 15.0], size_m: [50.0, 50.0, 30.0], material: brick}
  - {centre_m: [-45.0, -45.0, 15.0], size_m: [50.0, 50.0, 30.0], material: brick}
  - {centre_m: [45.0, -45.0, 15.0], size_m: [50.0, 50.0, 30.0], material: brick}
rsu:
  position_m: [0.0, 0.0, 10.0]  # array reference element (0, 0)
  rpy_deg: [0.0, 0.0, -90.0]    # boresight (local +y) faces the lane (+x)
  array: {n_z: 2, n_x: 4}       # lambda/2 spacing
  pattern: tr38901
cru:
  pattern: iso
trajectory:
  kind: lane_pass
  x_m: 1.6
  height_m: 1.5
  y_start_m: -70.0
  y_end_m: 70.0
  speed_mps: 14.0               # 101 exchanges, 100 ms and 1.4 m apart
