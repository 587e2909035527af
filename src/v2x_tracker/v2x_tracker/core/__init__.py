"""Functional core of the tracker (numpy/scipy only, no ROS): one module per role.

- :mod:`.fix`: position fix from a (DL path, UL path) pair (SPEC section 5).
- :mod:`.eeclb`: EECLB-LOS / EECLB-NLOS measurement covariance (paper Sec. III-B).
- :mod:`.identify`: LoS identification, earliest or tracking-aided gate (paper eq. gate).
- :mod:`.kalman`: 2-D constant-velocity Kalman filter (paper eqs. pred/update, Joseph form).
- :mod:`.tracker`: the composition, one ``step`` per exchange.
"""
