"""Times as integer nanoseconds, the way rclpy keeps them, to and from messages; and a buffer
of recent values by stamp, for matching one topic's messages to another's by time."""
from __future__ import annotations

import bisect
from collections import deque
from typing import Generic, TypeVar

from builtin_interfaces.msg import Time

NS_PER_S = 1_000_000_000
T = TypeVar("T")


def time_msg(nanoseconds: int) -> Time:
    return Time(sec=nanoseconds // NS_PER_S, nanosec=nanoseconds % NS_PER_S)


def nanoseconds(stamp: Time) -> int:
    return stamp.sec * NS_PER_S + stamp.nanosec


def time_msg_from_seconds(seconds: float) -> Time:
    return time_msg(round(seconds * NS_PER_S))


class StampBuffer(Generic[T]):
    """The last `size` values by stamp (ns), in arrival order, which is stamp order.

    A stamp older than the newest one means time went backwards (a replay restarted): the old
    values no longer apply and are forgotten.
    """

    def __init__(self, size: int) -> None:
        self._stamps: deque[int] = deque(maxlen=size)
        self._values: deque[T] = deque(maxlen=size)

    def add(self, stamp: int, value: T) -> None:
        if self._stamps and stamp < self._stamps[-1]:
            self._stamps.clear()
            self._values.clear()
        self._stamps.append(stamp)
        self._values.append(value)

    def at(self, stamp: int) -> T | None:
        """The latest value stamped at or before `stamp`; None without any."""
        index = bisect.bisect_right(self._stamps, stamp) - 1
        return self._values[index] if index >= 0 else None

    def nearest(self, stamp: int, max_age_ns: int) -> T | None:
        """The value nearest in stamp, if within `max_age_ns` of it; else None."""
        index = bisect.bisect_left(self._stamps, stamp)
        best = min((i for i in (index - 1, index) if 0 <= i < len(self._stamps)),
                   key=lambda i: abs(self._stamps[i] - stamp), default=None)
        if best is None or abs(self._stamps[best] - stamp) > max_age_ns:
            return None
        return self._values[best]

    def reached(self, stamp: int) -> bool:
        """True once a value stamped at or after `stamp` has arrived."""
        return bool(self._stamps) and self._stamps[-1] >= stamp

    def __bool__(self) -> bool:
        return bool(self._stamps)
