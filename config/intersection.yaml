# Parameters of the default scenario (SPEC section 8). channel_sim section only: the lead merges
# the other nodes' sections into this file.
channel_sim:
  ros__parameters:
    scene_file: ""                 # "" = built-in intersection (= config/scenes/intersection.yaml)
    seed: 0
    rate_hz: 10.0                  # exchanges per second on the wall clock
    use_sim_clock: false           # true: publish /clock, run rate_factor times faster
    rate_factor: 1.0
    loop: false
    max_order: 2
    start_delay_s: 1.0             # wait for subscribers before exchange 0 [s]
    max_exchanges: 0               # 0 = the whole trajectory
    start_stamp_ns: 0              # 0 = 1_000_000_000 (t = 1 s)
    clock_bias_std_s: 1.0e-7
    clock_bias_walk_std_s: 1.0e-9
    reply_time_s: 1.0e-3
    clock_drift_ppm: 0.0
