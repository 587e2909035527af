"""Test-wide environment: DDS on the loopback, a random domain, BLAS on one thread.

This module is imported before any test module, so the variables are in place before
numpy or rclpy read them.
"""

from __future__ import annotations

import os
import random
import sys
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ["ROS_DOMAIN_ID"] = os.environ.get("V2X_TEST_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402

# Shared fixtures and oracles (test/support/): importable as ``support.<module>``.
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture
def ros_context() -> Iterator[object]:
    """A fresh rclpy Context, initialised for one test and shut down after it."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        if context.ok():
            rclpy.shutdown(context=context)
