"""QoS profiles of the graph (explicit, so that recorder and player can reproduce them)."""

from __future__ import annotations

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import topics

#: Publisher event callbacks for the graph's publishers: none (no default handlers). Each QoS
#: event handler is one more entity in every wait of the executor (docs/pipeline.md,
#: Performance); the subscribing side still reports incompatible QoS and types by default.
NO_PUBLISHER_EVENTS = PublisherEventCallbacks(use_default_callbacks=False)
#: The same for subscriptions that check their publishers themselves (the recorder).
NO_SUBSCRIPTION_EVENTS = SubscriptionEventCallbacks(use_default_callbacks=False)

#: Data topics: reliable, deep enough that a burst at 10x the nominal rate is not dropped.
DATA = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=200,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: Latched scene: late joiners (the recorder, a viewer) get it once.
LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: Simulated clock, as rclpy's time source subscribes it (best effort, depth 1 there).
CLOCK = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def profile_for(topic: str) -> QoSProfile:
    """The profile a publisher of ``topic`` uses."""
    if topic == topics.SCENE:
        return LATCHED
    if topic == topics.CLOCK:
        return CLOCK
    return DATA
