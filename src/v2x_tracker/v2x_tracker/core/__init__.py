"""Functional core of the tracker (numpy/scipy only, no ROS): one module per role.

- :mod:`.fix`: position fix from a (DL path, UL path) pair (docs/conventions.md, "Position fix,
  EECLB and gating").
- :mod:`.eeclb`: EECLB-LOS / EECLB-NLOS measurement covariance (paper Sec. III-B).
- :mod:`.identify`: LoS identification, earliest or the tracking-aided gate
  (q - q_pred)^T U_k^-1 (q - q_pred) <= beta.
- :mod:`.kalman`: 2-D constant-velocity Kalman filter (m = F m, P = F P F^T + Q; the update in
  Joseph form).
- :mod:`.tracker`: the composition, one ``step`` per exchange.
"""
