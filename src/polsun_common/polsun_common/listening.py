"""Whether anybody subscribes to a topic, kept up to date by the publisher's matched event.

The estimators build and publish some outputs only while a subscriber is matched (the
polarization, the markers). Asking rmw (`get_subscription_count`) every cycle took two graph
queries a cycle, a thousand times a second at 1 kHz. The matched event
says it once, when the count changes; the node's executor takes it, as it takes the node's
other events, so a new subscriber gets these outputs from the executor's next turn on, a few
ms after DDS matched it. That suits outputs for people looking on, not data another node waits
for from its first cycle: the driver asks rmw for `voltages`, the attitude and the truth. An
rmw without the event is asked every time.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from rclpy.event_handler import PublisherEventCallbacks, QoSPublisherMatchedInfo, UnsupportedEventTypeError


class _Counted(Protocol):
    def get_subscription_count(self) -> int: ...


P = TypeVar("P", bound=_Counted)


class Listeners:
    """`bool(listeners)`: whether the publisher has a matched subscriber (see `listened`)."""

    __slots__ = ("_asked", "count")

    def __init__(self) -> None:
        self.count = 0
        """Matched subscribers, as the last matched event gave them."""
        self._asked: _Counted | None = None
        """The publisher, when its rmw has no matched event."""

    def __bool__(self) -> bool:
        if self._asked is not None:
            return self._asked.get_subscription_count() > 0
        return self.count > 0

    def _matched(self, info: QoSPublisherMatchedInfo) -> None:
        self.count = info.current_count


def listened(create: Callable[..., P], *args: Any) -> tuple[P, Listeners]:
    """A publisher made by `create(*args)` (a node's create_publisher or
    create_lifecycle_publisher), and its `Listeners`."""
    listeners = Listeners()
    try:
        publisher = create(*args, event_callbacks=PublisherEventCallbacks(matched=listeners._matched))
    except UnsupportedEventTypeError:
        publisher = create(*args)
        listeners._asked = publisher
    return publisher, listeners
