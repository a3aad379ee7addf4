"""Times as integer nanoseconds, the way rclpy keeps them, to and from messages."""
from __future__ import annotations

from builtin_interfaces.msg import Time

NS_PER_S = 1_000_000_000


def time_msg(nanoseconds: int) -> Time:
    return Time(sec=nanoseconds // NS_PER_S, nanosec=nanoseconds % NS_PER_S)


def nanoseconds(stamp: Time) -> int:
    return stamp.sec * NS_PER_S + stamp.nanosec


def time_msg_from_seconds(seconds: float) -> Time:
    return time_msg(round(seconds * NS_PER_S))
