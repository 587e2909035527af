"""LoS fix, EECLB covariance, gating, Kalman filter and tracker_node."""
