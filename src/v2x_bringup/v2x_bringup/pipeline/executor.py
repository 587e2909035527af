"""A SingleThreadedExecutor that serves its nodes in a fixed order (v2x-pipeline, one process).

rclpy's executors keep their nodes in a set, so the order in which the ready callbacks of one
wait are run is the set's (memory-address) order: it changes from run to run. In the graph,
the recorder has five ready messages in the same wait as the two estimators, and four in
the same wait as the tracker; served first, they delay the track by about a millisecond.
:class:`OrderedExecutor` runs the ready callbacks node by node in the order given (the chain
before the recorder), then the remaining nodes in the order they were added. Nothing else
differs from :class:`rclpy.executors.SingleThreadedExecutor`: one thread, the same wait set,
every ready callback of a wait is still run before the next wait.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

if TYPE_CHECKING:
    from rclpy.node import Node


class OrderedExecutor(SingleThreadedExecutor):
    """SingleThreadedExecutor whose nodes are served in ``order`` (node names), then in the
    order they were added."""

    def __init__(self, order: Sequence[str] = (), *, context: Context | None = None) -> None:
        super().__init__(context=context)
        self._rank = {name: i for i, name in enumerate(order)}
        self._added: dict[Node, int] = {}

    def add_node(self, node: Node) -> bool:
        added = super().add_node(node)
        if added:
            self._added[node] = len(self._added)
        return added

    def remove_node(self, node: Node) -> None:
        super().remove_node(node)
        self._added.pop(node, None)

    def get_nodes(self) -> list[Node]:
        """The nodes in serving order (rclpy calls this before every wait)."""
        unranked, unknown = len(self._rank), len(self._added)

        def key(node: Node) -> tuple[int, int]:
            return self._rank.get(node.get_name(), unranked), self._added.get(node, unknown)

        return sorted(super().get_nodes(), key=key)
