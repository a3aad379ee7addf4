"""A node driven through its own subscription callbacks, its publications captured: the
executor's view of a node, without DDS in between (thousands of messages in a second)."""
from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

from rclpy.node import Node
from rclpy.serialization import deserialize_message


class Harness:
    """`feed(topic, msg)` calls the node's callback for the topic as the executor would;
    `published[topic]` holds every message the node published there (deserialized)."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self._subscriptions = {s.topic_name.lstrip("/"): s for s in node.subscriptions}
        self.published: dict[str, list[Any]] = defaultdict(list)
        for publisher in node.publishers:
            publisher.publish = self._recorder(publisher)

    def _recorder(self, publisher: Any) -> Any:
        topic, msg_type = publisher.topic_name.lstrip("/"), publisher.msg_type

        def publish(msg: Any) -> None:
            self.published[topic].append(
                deserialize_message(msg, msg_type) if isinstance(msg, bytes) else msg)
        return publish

    @property
    def topics(self) -> list[str]:
        return sorted(self._subscriptions)

    def feed(self, topic: str, msg: Any) -> None:
        self._subscriptions[topic].callback(msg)


def floats(value: Any) -> list[float]:
    """Every float of a message, nested fields and arrays included."""
    if hasattr(value, "get_fields_and_field_types"):
        return [f for name in value.get_fields_and_field_types() for f in floats(getattr(value, name))]
    if isinstance(value, float):
        return [value]
    if isinstance(value, str | bytes):
        return []
    try:
        return [f for v in value for f in floats(v)]
    except TypeError:
        return []


def non_finite(messages: list[Any]) -> list[Any]:
    """The messages holding a number that is not finite."""
    return [m for m in messages if not all(math.isfinite(f) for f in floats(m))]
