# ROS parameters of the default scenario: the paper's intersection (docs/conventions.md, "Frames and geometry"), one
# section per node of the graph (v2x-pipeline names them channel_sim, estimator_ul,
# estimator_dl, tracker, recorder). Start a node by hand with
#   <exe> --ros-args --params-file config/intersection.yaml -r __node:=<section>
# A node-specific section beats an earlier `-p`; floats need a decimal point (20.0, not 20).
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
    wait_for_subscribers: 0        # >0: hold exchange 0 until each CSI topic has this many matched readers
    start_stamp_ns: 0              # 0 = 1_000_000_000 (t = 1 s)
    clock_bias_std_s: 1.0e-7
    clock_bias_walk_std_s: 1.0e-9
    reply_time_s: 1.0e-3
    clock_drift_ppm: 0.0

estimator_ul:                      # estimator_node -r csi:=/v2x/rsu/csi -r paths:=/v2x/rsu/paths
  ros__parameters:
    link: ul
    mode: ml                       # ml (default, at the CRB) | sa-cpd (the paper) | periodogram
    max_paths: 6
    glrt_threshold: 25.0           # cost drop per added path [sigma^2] (docs/conventions.md, "Measured facts")
    warm_start: true
    rsu_height_m: 10.0             # heights above the ground plane, for the bounce seed [m]
    cru_height_m: 1.5
    ground_z_m: 0.0

estimator_dl:                      # estimator_node -r csi:=/v2x/cru/csi -r paths:=/v2x/cru/paths -r ul_paths:=/v2x/rsu/paths
  ros__parameters:
    link: dl
    mode: ml
    max_paths: 6
    glrt_threshold: 25.0
    warm_start: true
    # Joint UL/DL paths: fit the DL with the same exchange's UL paths (their delays shifted by one
    # clock offset, their gains times one factor, plus DL-only paths by the GLRT), the DL-alone
    # estimate the fallback. The range test keeps the joint fit only where it predicts the better
    # round-trip range: near the RSU, where the UL resolves the ground bounce the single DL antenna
    # merges (LoS range 0.1-0.9 m -> 1-4 cm RMS), not at the endfire lane ends, where the UL's
    # LoS + bounce split is degenerate (docs/estimator.md, "The range test"). Needs the remap
    # ul_paths:=/v2x/rsu/paths (v2x-pipeline does it).
    joint_dl: true
    joint_dl_range_test: true
    ul_paths_timeout_s: 0.5        # longest wait for the UL paths (steady wall clock), then the DL alone [s]
    rsu_height_m: 10.0
    cru_height_m: 1.5
    ground_z_m: 0.0

tracker:
  ros__parameters:
    identification: gated          # earliest | gated: (q - q_pred)^T U^-1 (q - q_pred) <= beta
    # earliest (LoS first: the shortest pair in the gate) | nearest-range (the paper). With the
    # paper's rule a prior 2.7 m short took a DL wall echo with the UL LoS and lost lock
    # (docs/tracker.md, "Lock").
    gate_selection: earliest
    # Fold the UL directions modulo their grating period toward the prediction: a mirror
    # estimate of the LoS near endfire (u_x of the wrong sign, 0.03 away modulo 2) is used for
    # its range, without lateral information (docs/tracker.md, "Lock").
    gate_aliases: true
    # eeclb-los | eeclb-nlos | eeclb-joint | eeclb-joint-cell | fixed | snapshot | dead-reckoning.
    # eeclb-joint is EECLB-NLOS whose DL resolution cell also holds the UL's in-cell paths the DL
    # estimate merged (the same physical paths, shifted by twice the clock bias): where the DL
    # saw one path and the UL two the NLOS fix NEES was 36, with the joint cell 1.9; for a DL
    # tied to the UL (joint_dl above) it takes the joint model's two-step covariance, which
    # eeclb-joint-cell replaces by the completed cell (docs/tracker.md).
    covariance_mode: eeclb-joint
    # estimate (the paper's plug-in) | position: the EECLB's angular derivatives at the angles of
    # the position it is evaluated at. With the plug-in, near the array's endfire the lateral
    # information scales with cos^2 of the ESTIMATED azimuth, so the fixes nearer the axis
    # count less and the track averaged a biased sample (lane start: a lateral bias of +1.7 m,
    # NEES 5.7); with position the study's RMSE fell 0.74 -> 0.49 m, NEES 3.35 -> 1.99
    # (docs/tracker.md, "Linearisation point").
    eeclb_angles: position
    relinearise_updates: 1         # iterated update: the EECLB again at the posterior, once
    sigma_a_mps2: 0.1              # acceleration noise std [m/s^2]
    predict_step_s: 0.01           # T [s]
    gate_probability: 0.99         # beta = chi2.ppf(p, 3)
    antenna_height_m: 1.5          # known CRU antenna height [m]
    # first-fix | parameters. v2x-pipeline --study-prior sets parameters to the paper's prior
    # (the true start plus a draw from P_0) instead. A blind first-fix start at the lane end
    # (array endfire: lateral position unobservable, mirrored fixes) diverges in ~1 run in 5;
    # the start below waits for 3 observable fixes consistent with constant velocity
    # (docs/tracker.md, "Track initiation": 50 runs, RMSE 0.75 m, no run off by > 10 m).
    prior: first-fix
    init_max_std_m: 5.0            # a starting fix needs R_k in covariance form, largest std <= this [m] (0 = off)
    init_confirm_fixes: 3          # fixes consistent with constant velocity (chi-square at gate_probability) [1]
    reinit_after_misses: 10        # drop the track after 10 exchanges (1 s) without a pair in the gate; 0 = never
    pairing_timeout_s: 0.5
    publish_predictions: false

recorder:
  ros__parameters:
    bag_path: ""                   # "" = bags/<run_name or UTC timestamp>/ (v2x-pipeline sets it)
