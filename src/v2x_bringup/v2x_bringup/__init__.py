"""Bring-up of the v2x graph, by role (each a subpackage with its own API in its ``__init__``).

- ``recording``: recorder and player nodes, ``v2x-bag``, bag I/O (docs/bags.md);
- ``evaluation``: ``v2x-score``, the metrics, the posterior CRB (docs/bags.md, "Scoring");
- ``study``: ``v2x-study``, ``v2x-sweep``, ``v2x-map`` on Dask distributed (docs/sweeps.md);
- ``pipeline``: the ``v2x-pipeline`` harness and its ordered executor (docs/pipeline.md).

Shared by the roles: ``errors`` (one error class per role), ``paramfile`` (parameter files,
docs/parameters.md), ``outputs`` (the JSON the tools write), ``lazy`` (the roles' lazy APIs).
Each role uses only the roles listed before it; each numerical core (``<role>/core/``)
imports no ROS (test/test_architecture.py, test/bringup/test_layout.py).
"""
