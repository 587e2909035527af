"""Shared pieces of the fault-injection suite (docs/reliability.md, "Fault matrix").

One running node per module (a module-scoped graph in its own rclpy Context); the bad inputs of
a matrix are injected one after another through real topics, and after each the test checks
that the node named the field and the value on /diagnostics and that the next good input is
processed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest


def _bag_helpers() -> Any:
    """test/support/bags.py (shared test helpers)."""
    from support import bags

    return bags


@dataclass
class Probe:
    """A test node with an executor that spins the node under test too."""

    context: Any
    node: Any
    executor: Any
    diags: list[Any] = field(default_factory=list)
    received: dict[str, list[Any]] = field(default_factory=dict)

    def spin_until(self, cond: Callable[[], bool], timeout_s: float = 20.0) -> bool:
        return bool(_bag_helpers().spin_until(self.executor, cond, timeout_s))

    def listen(self, msg_type: Any, topic: str) -> list[Any]:
        from v2x_msgs_py import qos

        got: list[Any] = []
        self.received[topic] = got
        self.node.create_subscription(msg_type, topic, got.append, qos.DATA)
        return got

    def reports(self, name_prefix: str) -> list[Any]:
        from v2x_msgs_py.conversions import diagnostics_from_ros

        return [r for m in self.diags for r in diagnostics_from_ros(m)[1] if r.name.startswith(name_prefix)]


@pytest.fixture(scope="module")
def probe() -> Iterator[Probe]:
    """A fresh Context with a probe node subscribed to /diagnostics (module-scoped)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from v2x_msgs_py import qos

    context = Context()
    rclpy.init(context=context)
    node = Node("fault_probe", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    p = Probe(context, node, executor)
    node.create_subscription(DiagnosticArray, "/diagnostics", p.diags.append, qos.DATA)
    try:
        yield p
    finally:
        for n in list(executor.get_nodes()):
            executor.remove_node(n)
            n.destroy_node()
        executor.shutdown()
        if context.ok():
            rclpy.shutdown(context=context)


@pytest.fixture
def one_line() -> Callable[..., str]:
    """``one_line(stderr, *needles)``: :func:`assert_one_line` for test modules."""
    return assert_one_line


def assert_one_line(stderr: str, *needles: str) -> str:
    """stderr is exactly one line, holds every needle and no traceback; returns the line."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr, stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]
