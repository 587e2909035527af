"""LoS fix, EECLB covariance, gating, Kalman filter and tracker_node (issue 5).

docs/conventions.md, "Position fix, EECLB and gating", "Tracking filter" and "ROS 2 contract".

Core (numpy/scipy only): :mod:`v2x_tracker.core.fix` (``position_fix``),
:mod:`v2x_tracker.core.eeclb` (``eeclb``, ``eeclb_detail``), :mod:`v2x_tracker.core.identify`
(``identify_los``), :mod:`v2x_tracker.core.kalman` (``predict``, ``update``),
:mod:`v2x_tracker.core.tracker` (``TrackerParams``, ``Tracker``, ``TrackStep``). ROS shell:
:mod:`v2x_tracker.node` (``TrackerNode``, executable ``tracker_node``). See docs/tracker.md.
"""
